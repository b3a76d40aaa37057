"""labpipe batch: discovery, stages, incremental reruns, failure isolation, manifest, CLI.

Most tests run the batch inline (in the test process) to stay fast; the
process pool, kill -9 and Dask paths are in test_batch_processes.py.
"""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time
from pathlib import Path

import h5py
import pytest
from click.testing import CliRunner

from batch_helpers import tree_hashes, write_batch
from labpipe.batch import load_batch, run_batch
from labpipe.session import provenance_time as stamped
from labpipe.batch.manifest import JOURNAL, SNAPSHOT, Manifest, StageRecord
from labpipe.cli.main import main
from labpipe.errors import InputError


def _ran(summary, stage: str) -> int:
    return sum(r.outcomes.get(stage) == "ran" for r in summary.results.values())


def test_discovery_from_globs_and_table(tmp_path: Path) -> None:
    path = write_batch(tmp_path, n_synthetic=3)
    spec = load_batch(path)
    assert [s.id for s in spec.sessions] == ["syn_syn_0000", "syn_syn_0001", "syn_syn_0002", "mouse_S2"]
    assert spec.stages == ("ingest", "clean", "fit", "predict", "evaluate")
    assert spec.sessions[0].metadata == {"kind": "synthetic"} and spec.sessions[0].model == "cv"
    (tmp_path / "sessions.csv").write_text(
        "session,input,format,skeleton,animal,date,condition\n"
        "m1,data/syn_0000.txt,liex,liex-mouse,M1,2026-01-05,saline\n"
        "m2,data/syn_0001.txt,liex,liex-mouse,M2,2026-01-05,drug\n")
    table = write_batch(tmp_path / "t", n_synthetic=1, sources='session_table = "../sessions.csv"')
    spec = load_batch(table)
    assert [s.id for s in spec.sessions] == ["m1", "m2"]
    assert spec.sessions[1].metadata == {"animal": "M2", "date": "2026-01-05", "condition": "drug"}
    assert spec.sessions[1].files["input"] == (tmp_path / "data" / "syn_0001.txt").resolve()


@pytest.mark.parametrize("change, message", [
    ('[batch.fit]\nframs = "reference"\n', "[batch.fit] has unknown keys: frams"),
    ('[batch.predict]\nhorizon_ms = 400\n', None),  # duplicate table: TOML error names the file
    ('workers = 0\n', "workers must be a whole number"),
])
def test_bad_batch_files_fail_at_load_with_one_line(tmp_path: Path, change: str, message: str | None) -> None:
    path = write_batch(tmp_path, n_synthetic=1)
    text = path.read_text()
    text = text.replace("[batch]\n", "[batch]\n" + change, 1) if change.startswith("workers") else text + change
    path.write_text(text)
    with pytest.raises(InputError) as exc:
        load_batch(path)
    assert str(path) in str(exc.value) and "\n" not in str(exc.value)
    if message:
        assert message in str(exc.value)


def test_glob_matching_nothing_and_unknown_model(tmp_path: Path) -> None:
    path = write_batch(tmp_path, n_synthetic=1)
    path.write_text(path.read_text().replace('glob = "real/S*.txt"', 'glob = "real/nothing*.txt"'))
    with pytest.raises(InputError, match="matches no file"):
        load_batch(path)
    path = write_batch(tmp_path / "b", n_synthetic=1)
    path.write_text(path.read_text().replace('name = "mouse"\n', 'name = "mouse"\nmodel = "nope"\n'))
    with pytest.raises(InputError, match="model 'nope' is not defined"):
        load_batch(path)


def test_full_run_then_noop_then_one_fit_parameter(tmp_path: Path) -> None:
    path = write_batch(tmp_path, n_synthetic=6)
    first = run_batch(load_batch(path), inline=True)
    assert first.counts == {"ok": 7, "skipped": 0, "failed": 0}
    out = tmp_path / "out"
    assert {p.name for p in (out / "sessions" / "mouse_S2").iterdir()} == \
        {"ingest.h5", "clean.h5", "fit.h5", "predict.h5", "evaluate.json"}
    ev = json.loads((out / "sessions" / "mouse_S2" / "evaluate.json").read_text())
    assert ev["horizons_ms"] == [80, 160, 320, 400] and ev["units"] == "mm" and 0 < ev["error"][0] < ev["error"][-1]
    before = tree_hashes(out)
    mtimes = {p: p.stat().st_mtime_ns for p in (out / "sessions").rglob("*.h5")}

    t0 = time.perf_counter()
    second = run_batch(load_batch(path), inline=True)
    assert time.perf_counter() - t0 < 5
    assert second.counts == {"ok": 0, "skipped": 7, "failed": 0}
    assert all(_ran(second, s) == 0 for s in second.stages)
    assert {p: p.stat().st_mtime_ns for p in (out / "sessions").rglob("*.h5")} == mtimes

    third = run_batch(load_batch(path, {"fit.frames": "reference"}), inline=True)
    assert [_ran(third, s) for s in third.stages] == [0, 0, 7, 7, 7]
    after = tree_hashes(out)
    for name, digest in after.items():
        if name.endswith(("ingest.h5", "clean.h5")):
            assert digest == before[name], name
        elif name.endswith("fit.h5"):
            assert digest != before[name], name
        # predict/evaluate ran again (above); on Lie-X features they need not differ

    # The manifest says, per session and stage, what ran on what.
    m = Manifest.load(out)
    r = m.get("mouse_S2", "fit")
    assert r.status == "ok" and r.params == {"frames": "reference"} and r.labpipe_version
    assert r.inputs["session"].path == "sessions/mouse_S2/clean.h5"
    assert r.outputs["session"].sha256 == after["sessions/mouse_S2/fit.h5"]
    assert m.sessions["mouse_S2"]["metadata"] == {"kind": "real"}
    assert (out / JOURNAL).read_text() == "" and (out / SNAPSHOT).exists()


def test_changed_input_redoes_that_session_only(tmp_path: Path) -> None:
    path = write_batch(tmp_path, n_synthetic=3)
    run_batch(load_batch(path), inline=True)
    src = tmp_path / "data" / "syn_0001.txt"
    lines = src.read_text().splitlines()
    src.write_text("\n".join(lines[:-10]) + "\n")  # a shorter recording
    again = run_batch(load_batch(path), inline=True)
    assert [sid for sid, r in again.results.items() if r.did_work] == ["syn_syn_0001"]
    assert again.results["syn_syn_0001"].outcomes["ingest"] == "ran"


def test_bad_sessions_fail_alone_with_clear_messages(tmp_path: Path) -> None:
    path = write_batch(tmp_path, n_synthetic=3)
    data = tmp_path / "data"
    good = (data / "syn_0000.txt").read_text().splitlines()
    (data / "syn_0001.txt").write_text("\n".join(good[:50]) + "\n" + good[50][: len(good[50]) // 2])  # truncated
    fish = Path("/work/shared/data/liex/fish/S2.txt")
    if not fish.exists():
        fish = Path(__file__).resolve().parents[1] / "labpipe" / "data" / "liex_fish_S6_first600.txt"
    (data / "syn_0002.txt").write_bytes(fish.read_bytes())  # a fish on the mouse skeleton
    (tmp_path / "sessions.csv").write_text("session,input\nghost,data/absent.txt\n")
    path.write_text(path.read_text().replace('output = "out"\n', 'output = "out"\nsession_table = "sessions.csv"\n'))
    spec = load_batch(path)
    ghost = next(s for s in spec.sessions if s.id == "ghost")
    assert ghost.reader == {"format": "auto"}
    summary = run_batch(spec, inline=True)
    assert summary.counts == {"ok": 2, "skipped": 0, "failed": 3}
    errors = dict(summary.failures)
    assert errors["syn_syn_0001"].startswith("ingest: ") and "syn_0001.txt" in errors["syn_syn_0001"]
    assert "syn_0002.txt" in errors["syn_syn_0002"] and "liex-mouse" in errors["syn_syn_0002"]
    assert "absent.txt" in errors["ghost"] and "does not exist" in errors["ghost"]
    assert all("\n" not in e for e in errors.values())
    assert summary.results["syn_syn_0001"].outcomes["fit"] == "blocked"
    report = (tmp_path / "out" / "report.md").read_text()
    assert "| syn_syn_0001 | ingest |" in report and "| ghost | ingest |" in report
    # A rerun does not redo a failure on unchanged inputs (still reported), --retry-failed does.
    again = run_batch(load_batch(path), inline=True)
    assert again.counts["failed"] == 3 and not again.results["syn_syn_0002"].records
    (data / "syn_0002.txt").write_text("\n".join(good) + "\n")  # fixed: a changed input reruns anyway
    fixed = run_batch(load_batch(path), inline=True)
    assert fixed.session_status(fixed.results["syn_syn_0002"]) == "ok"
    retried = run_batch(load_batch(path), retry_failed=True, inline=True)
    assert retried.results["syn_syn_0001"].records and retried.counts["failed"] == 2


def test_cli_batch_summary_exit_status_and_set(tmp_path: Path) -> None:
    path = write_batch(tmp_path, n_synthetic=2, stages='["ingest", "clean", "fit"]')  # no torch: quick workers
    runner = CliRunner()
    res = runner.invoke(main, ["batch", str(path), "--workers", "1", "--quiet"])
    assert res.exit_code == 0, res.output
    assert "sessions: 3 ok, 0 failed, 0 skipped" in res.output and "report.md: written" in res.output
    res = runner.invoke(main, ["batch", str(path), "--quiet", "--set", "fit.frames=reference", "--stages", "ingest,fit"])
    assert res.exit_code == 0, res.output
    assert "fit            3        0" in res.output
    (tmp_path / "data" / "syn_0000.txt").write_text("1 2 3\n")
    res = runner.invoke(main, ["batch", str(path), "--quiet"])
    assert res.exit_code == 1
    assert "error: 1 of 3 sessions or models failed" in res.output and "report.md" in res.output
    res = runner.invoke(main, ["batch", str(tmp_path / "absent.toml")])
    assert res.exit_code == 1 and "absent.toml: file does not exist" in res.output


def test_train_stage_trains_once_and_feeds_predict(tmp_path: Path) -> None:
    exp = tmp_path / "cv.toml"
    exp.write_text(
        '[experiment]\nname = "cv"\ndevice = "cpu"\n[data]\nprotocol = "sessions"\ntrain = ["out/sessions/*/ingest.h5"]\n'
        'test = ["out/sessions/*/ingest.h5"]\n[windows]\ninput = 10\noutput = 5\ntest_output = 10\n'
        '[model]\nkind = "zero_velocity"\n')
    path = write_batch(tmp_path, n_synthetic=2, stages='["ingest", "fit"]')
    run_batch(load_batch(path), inline=True)  # the sessions the model is trained on
    path.write_text(path.read_text().replace('stages = ["ingest", "fit"]', 'stages = ["ingest", "fit", "predict"]')
                    .replace(f'bundle = "{tmp_path / "bundle"}"', 'experiment = "cv.toml"'))
    spec = load_batch(path)
    assert spec.stages == ("ingest", "fit", "train", "predict")
    s = run_batch(spec, inline=True)
    assert s.models["@model:cv"].outcomes == {"train": "ran"} and s.counts["failed"] == 0
    assert (tmp_path / "out" / "models" / "cv" / "model.json").exists()
    with h5py.File(tmp_path / "out" / "sessions" / "mouse_S2" / "predict.h5") as f:
        assert f.attrs["bundle"] == "models/cv" and f.attrs["session"] == "sessions/mouse_S2/fit.h5"
    again = run_batch(load_batch(path), inline=True)
    assert again.models["@model:cv"].outcomes == {"train": "skipped"} and again.counts["skipped"] == 3


def test_provenance_times_are_the_stamp_and_per_thread(tmp_path: Path) -> None:
    from labpipe.batch.synthetic import make_sessions
    from labpipe.io.registry import read
    from labpipe.session import read_session, write_session

    src = make_sessions(tmp_path, 1, frames=30)[0]
    out = {}

    def work(stamp: str) -> None:
        with stamped(stamp):
            time.sleep(0.01)
            out[stamp] = write_session(read(src, "liex", skeleton="liex-mouse"), tmp_path / f"{stamp[:4]}.h5")

    threads = [threading.Thread(target=work, args=(f"{y}-01-01T00:00:00+00:00",)) for y in (2001, 2002)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for stamp, p in out.items():
        with h5py.File(p) as f:
            assert f.attrs["created"] == stamp
        assert read_session(p).provenance[0]["time"] == stamp
    write_session(read(src, "liex", skeleton="liex-mouse"), tmp_path / "now.h5")  # outside: the real clock
    assert read_session(tmp_path / "now.h5").provenance[0]["time"][:4] not in ("2001", "2002")


def test_journal_survives_a_cut_last_line(tmp_path: Path) -> None:
    m = Manifest(tmp_path)
    m.append([StageRecord("a", "ingest", "ok", "k1", {}), StageRecord("b", "ingest", "failed", "k2", {}, error="x")])
    with open(tmp_path / JOURNAL, "a") as f:
        f.write('{"session": "c", "stage": "ing')  # a crash in the middle of a line
    loaded = Manifest.load(tmp_path)
    assert sorted(loaded.records) == [("a", "ingest"), ("b", "ingest")]
    loaded.append([StageRecord("a", "ingest", "ok", "k3", {})])
    loaded.save()
    again = Manifest.load(tmp_path)
    assert again.get("a", "ingest").key == "k3" and (tmp_path / JOURNAL).read_text() == ""


def test_bundle_file_names_agree_with_labpipe_bundle() -> None:
    from labpipe import bundle
    from labpipe.batch.stages import BUNDLE_FILES

    assert BUNDLE_FILES == (bundle.MANIFEST, bundle.WEIGHTS)


def test_core_never_imports_dask(tmp_path: Path) -> None:
    path = write_batch(tmp_path, n_synthetic=1, stages='["ingest"]')
    code = ("import sys; from labpipe.batch import load_batch, run_batch; import labpipe.cli.main; "
            f"s = run_batch(load_batch({str(path)!r}), inline=True); assert s.counts['ok'] == 2; "
            "assert not [m for m in sys.modules if m.split('.')[0] in ('dask', 'distributed')], 'dask imported'; "
            # a rerun with nothing to do must not pay for importing torch either
            f"s = run_batch(load_batch({str(path)!r}), inline=True); assert s.counts['skipped'] == 2; "
            "assert 'torch' not in sys.modules, 'torch imported by a no-op rerun'")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)


def test_lift_stage_with_per_session_depth_and_rig(tmp_path: Path) -> None:
    import numpy as np

    from labpipe.camera import Camera, save_cameras
    from labpipe.session import Session, read_session, write_session
    from labpipe.skeleton import load_skeleton

    cam = Camera("top", (64, 48), np.array([[100.0, 0, 31.5], [0, 100.0, 23.5], [0, 0, 1]]))
    save_cameras([cam], tmp_path / "rig.toml")
    rng = np.random.default_rng(3)
    for name in ("a", "b"):
        px = np.stack([rng.uniform(10, 50, (12, 5)), rng.uniform(10, 38, (12, 5))], axis=-1)
        write_session(Session(px[:, None], load_skeleton("liex-mouse"), fps=25.0, units="px"), tmp_path / f"{name}.h5")
        np.save(tmp_path / f"{name}_depth.npy", np.full((12, 48, 64), 800, np.uint16))  # a wall 800 mm away
    path = tmp_path / "lift.toml"
    path.write_text('[batch]\noutput = "out"\nstages = ["ingest", "lift", "fit"]\n'
                    '[[batch.sources]]\nglob = "*.h5"\ndepth = "{stem}_depth.npy"\nrig = "rig.toml"\n')
    summary = run_batch(load_batch(path), inline=True)
    assert summary.counts == {"ok": 2, "skipped": 0, "failed": 0}
    lifted = read_session(tmp_path / "out" / "sessions" / "a" / "lift.h5")
    assert lifted.n_dims == 3 and lifted.units == "mm"
    assert np.allclose(lifted.keypoints[..., 2], 800.0, atol=1.0)
    assert read_session(tmp_path / "out" / "sessions" / "a" / "fit.h5").fit is not None
    r = Manifest.load(tmp_path / "out").get("b", "lift")
    assert set(r.inputs) == {"session", "depth", "rig"} and r.inputs["depth"].path == str(tmp_path / "b_depth.npy")
    (tmp_path / "b_depth.npy").unlink()
    again = run_batch(load_batch(path), inline=True)
    assert "b_depth.npy" in dict(again.failures)["b"] and again.results["a"].outcomes["lift"] == "skipped"


def test_stages_using_torch_keep_to_the_workers_share() -> None:
    import torch

    from labpipe.batch.stages import limit_torch_threads

    before = torch.get_num_threads()
    try:
        limit_torch_threads(1)
        assert torch.get_num_threads() == 1
        limit_torch_threads(None)  # Dask: the worker's own setting is left alone
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(before)
