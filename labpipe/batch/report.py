"""The end of a batch: counts per stage and session, a summary table, and ``report.md``.

Counts are of *this run*: a stage ``ran`` (and succeeded), was ``skipped``
(up to date), ``failed``, or was ``blocked`` by an earlier failure of its
session. A session is ``ok`` when it ran without failure, ``skipped`` when
it had nothing to do, ``failed`` when any of its stages failed (now, or
before with the same inputs and no ``--retry-failed``).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from labpipe.batch.tasks import BLOCKED, FAILED, RAN, SKIPPED, SessionResult
from labpipe.session import atomic_write

REPORT = "report.md"


@dataclass
class BatchSummary:
    """What a run did, for the summary table and the caller."""

    stages: tuple[str, ...]
    results: dict[str, SessionResult] = field(default_factory=dict)
    models: dict[str, SessionResult] = field(default_factory=dict)
    wall_s: float = 0.0
    executor: str = "none (nothing to run)"
    workers: int = 0

    def session_status(self, r: SessionResult) -> str:
        if r.failed:
            return "failed"
        return "ok" if r.did_work else "skipped"

    @property
    def counts(self) -> dict[str, int]:
        c = {"ok": 0, "skipped": 0, "failed": 0}
        for r in self.results.values():
            c[self.session_status(r)] += 1
        return c

    @property
    def failures(self) -> list[tuple[str, str]]:
        """(session or model, 'stage: error') of every failure, models first."""
        return [(k, r.error) for k, r in [*self.models.items(), *self.results.items()] if r.error]

    def stage_table(self) -> list[dict[str, Any]]:
        rows = []
        every = [*self.models.values(), *self.results.values()]
        for stage in self.stages:
            outcomes = [r.outcomes.get(stage) for r in every]
            times = [r.durations[stage] for r in every if stage in r.durations and r.outcomes.get(stage) == RAN]
            rows.append({"stage": stage, **{o: outcomes.count(o) for o in (RAN, SKIPPED, FAILED, BLOCKED)},
                         "total_s": sum(times), "mean_s": sum(times) / len(times) if times else math.nan})
        return rows


def format_summary(summary: BatchSummary) -> str:
    """The plain-text table printed at the end of ``labpipe batch``."""
    c = summary.counts
    lines = [f"sessions: {c['ok']} ok, {c['failed']} failed, {c['skipped']} skipped (up to date) "
             f"in {summary.wall_s:.1f} s ({summary.executor}, {summary.workers} workers)", ""]
    lines.append(f"{'stage':<10} {'ran':>5} {'skipped':>8} {'failed':>7} {'blocked':>8} {'total s':>9} {'mean s':>8}")
    for row in summary.stage_table():
        mean = f"{row['mean_s']:.3f}" if not math.isnan(row["mean_s"]) else "-"
        lines.append(f"{row['stage']:<10} {row[RAN]:>5} {row[SKIPPED]:>8} {row[FAILED]:>7} {row[BLOCKED]:>8} "
                     f"{row['total_s']:>9.2f} {mean:>8}")
    return "\n".join(lines)


def _cell(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ")


def _evaluation(root: Path, session: str) -> dict[str, Any] | None:
    p = root / "sessions" / session / "evaluate.json"
    try:
        return json.loads(p.read_text())
    except (OSError, ValueError):
        return None


def write_report(summary: BatchSummary, root: Path, name: str, metadata: dict[str, dict[str, str]]) -> Path:
    """Write ``report.md`` (atomically) in the output folder: summary, stage times, failures, per-session results."""
    c = summary.counts
    out = [f"# Batch report: {name}", "",
           f"{len(summary.results)} sessions: **{c['ok']} ok, {c['failed']} failed, {c['skipped']} skipped** "
           f"(up to date), {summary.wall_s:.1f} s on {summary.executor} ({summary.workers} workers).", "",
           "## Stages (this run)", "", "| stage | ran | skipped | failed | blocked | total s | mean s |",
           "|---|---:|---:|---:|---:|---:|---:|"]
    for row in summary.stage_table():
        mean = f"{row['mean_s']:.3f}" if not math.isnan(row["mean_s"]) else "–"
        out.append(f"| {row['stage']} | {row[RAN]} | {row[SKIPPED]} | {row[FAILED]} | {row[BLOCKED]} | "
                   f"{row['total_s']:.2f} | {mean} |")
    out += ["", "## Failures", ""]
    if summary.failures:
        out += ["| session | stage | error |", "|---|---|---|"]
        for sid, err in summary.failures:
            stage, _, msg = err.partition(": ")
            out.append(f"| {_cell(sid)} | {stage} | {_cell(msg)} |")
    else:
        out.append("None.")
    keys = sorted({k for m in metadata.values() for k in m})
    evals = {sid: _evaluation(root, sid) for sid in summary.results} if "evaluate" in summary.stages else {}
    horizons = next((e["horizons_ms"] for e in evals.values() if e), [])
    out += ["", "## Sessions", ""]
    head = ["session", "status", *keys, *[f"error {h:g} ms" for h in horizons]]
    out += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for sid in sorted(summary.results):
        r = summary.results[sid]
        cells = [sid, summary.session_status(r), *[metadata.get(sid, {}).get(k, "") for k in keys]]
        e = evals.get(sid)
        if horizons:
            vals = e["error"] if e and e.get("horizons_ms") == horizons else [math.nan] * len(horizons)
            cells += [f"{v:.3g} {e['units']}" if e and not math.isnan(v) else "–" for v in vals]
        out.append("| " + " | ".join(_cell(str(x)) for x in cells) + " |")
    text = "\n".join(out) + "\n"
    return atomic_write(root / REPORT, lambda tmp: tmp.write_text(text, encoding="utf-8"))
