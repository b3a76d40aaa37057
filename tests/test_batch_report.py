"""labpipe batch's report.md: the error-against-horizon figures drawn from the sessions' evaluate.json.

Runs are inline (in the test process) on two short synthetic sessions and
the real mouse one, with the constant-velocity bundle of batch_helpers.
"""

from __future__ import annotations

import json
import math
import re
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

from batch_helpers import write_batch
from labpipe.batch import load_batch, run_batch

SOURCES = '''
[[batch.sources]]
name = "syn"
glob = "data/*.txt"
format = "liex"
skeleton = "liex-mouse"
metadata = { condition = "saline" }

[[batch.sources]]
name = "mouse"
glob = "real/S*.txt"
format = "liex"
skeleton = "liex-mouse"
metadata = { condition = "drug" }
'''
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _links(report: str) -> list[str]:
    """Targets of every markdown link and image in the report."""
    return re.findall(r"\]\(([^)\s]+)\)", report)


def test_evaluated_batch_links_valid_figures_redrawn_only_when_needed(tmp_path: Path) -> None:
    path = write_batch(tmp_path, n_synthetic=2, frames=200, sources=SOURCES)
    first = run_batch(load_batch(path), inline=True)
    assert first.counts == {"ok": 3, "skipped": 0, "failed": 0}
    out = tmp_path / "out"
    fig = out / "figures"
    png, svg, data_file = (fig / f"error_vs_horizon.{x}" for x in ("png", "svg", "json"))

    assert png.read_bytes().startswith(PNG_SIGNATURE)
    root = ET.fromstring(svg.read_bytes())  # parses as XML
    assert root.tag.endswith("svg")
    assert not list(fig.glob(".*.tmp"))  # atomic writes left no temporaries

    report = (out / "report.md").read_text()
    assert "![error vs horizon](figures/error_vs_horizon.png)" in report
    assert "(figures/error_vs_horizon.svg)" in report
    links = _links(report)
    assert links and all((out / link).is_file() for link in links), links

    # The plotted numbers are the sessions' own: one line per condition (one model), mean and range.
    data = json.loads(data_file.read_text())
    assert data["units"] == "mm" and data["group_key"] == "condition"
    groups = data["groups"]
    assert sorted(groups) == ["cv, condition=drug", "cv, condition=saline"]
    saline = groups["cv, condition=saline"]
    assert saline["sessions"] == ["syn_syn_0000", "syn_syn_0001"]
    evals = [json.loads((out / "sessions" / s / "evaluate.json").read_text()) for s in saline["sessions"]]
    assert saline["horizons_ms"] == evals[0]["horizons_ms"] == [80, 160, 320, 400]
    for k in range(4):
        errs = [e["error"][k] for e in evals]
        assert math.isclose(saline["mean"][k], sum(errs) / 2)
        assert saline["min"][k] == min(errs) and saline["max"][k] == max(errs) and saline["n"][k] == 2
    drug = groups["cv, condition=drug"]
    assert drug["mean"] == json.loads((out / "sessions" / "mouse_S2" / "evaluate.json").read_text())["error"]

    # Nothing to do: the figure is not redrawn (same files, same mtimes) ...
    stamps = {p: p.stat().st_mtime_ns for p in (png, svg, data_file)}
    again = run_batch(load_batch(path), inline=True)
    assert again.counts["skipped"] == 3
    assert {p: p.stat().st_mtime_ns for p in stamps} == stamps
    assert "![error vs horizon](figures/error_vs_horizon.png)" in (out / "report.md").read_text()
    # ... and such a rerun, in a fresh process, imports neither matplotlib nor torch.
    code = ("import sys; from labpipe.batch import load_batch, run_batch; "
            f"s = run_batch(load_batch({str(path)!r}), inline=True); assert s.counts['skipped'] == 3, s.counts; "
            "assert 'matplotlib' not in sys.modules, 'matplotlib imported by a no-op rerun'; "
            "assert 'torch' not in sys.modules, 'torch imported by a no-op rerun'")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)

    # A figure that went missing is drawn again.
    png.unlink()
    run_batch(load_batch(path), inline=True)
    assert png.read_bytes().startswith(PNG_SIGNATURE)

    # A run without evaluate on this tree takes the figures away with their links.
    subset = run_batch(load_batch(path, stages=("ingest", "clean", "fit")), inline=True)
    assert "evaluate" not in subset.stages
    assert not fig.exists()
    report = (out / "report.md").read_text()
    assert "figures/" not in report and all((out / link).is_file() for link in _links(report))


def test_batch_without_evaluate_has_no_figures_nor_links(tmp_path: Path) -> None:
    path = write_batch(tmp_path, n_synthetic=2, frames=120, stages='["ingest", "clean", "fit"]')
    summary = run_batch(load_batch(path), inline=True)
    assert summary.counts["ok"] == 3
    out = tmp_path / "out"
    assert not (out / "figures").exists()
    report = (out / "report.md").read_text()
    assert "figures/" not in report and "![" not in report and not _links(report)


def test_failed_sessions_old_evaluations_are_not_plotted(tmp_path: Path) -> None:
    path = write_batch(tmp_path, n_synthetic=1, frames=200, sources=SOURCES)
    run_batch(load_batch(path), inline=True)
    out = tmp_path / "out"
    assert (out / "figures" / "error_vs_horizon.png").is_file()
    # Every recording replaced by junk: ingest fails, evaluate is blocked, the old evaluate.json files stay ...
    for p in [*(tmp_path / "data").glob("*.txt"), *(tmp_path / "real").glob("*.txt")]:
        p.write_text("not a recording\n")
    summary = run_batch(load_batch(path), inline=True)
    assert summary.counts["failed"] == 2
    assert all(r.outcomes["evaluate"] == "blocked" for r in summary.results.values())
    assert (out / "sessions" / "mouse_S2" / "evaluate.json").is_file()
    # ... but they no longer match the inputs: neither figure nor table shows them.
    assert not (out / "figures").exists()
    report = (out / "report.md").read_text()
    assert "figures/" not in report and " mm |" not in report
