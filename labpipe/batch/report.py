"""The end of a batch: counts per stage and session, a summary table, and ``report.md``.

Counts are of *this run*: a stage ``ran`` (and succeeded), was ``skipped``
(up to date), ``failed``, or was ``blocked`` by an earlier failure of its
session. A session is ``ok`` when it ran without failure, ``skipped`` when
it had nothing to do, ``failed`` when any of its stages failed (now, or
before with the same inputs and no ``--retry-failed``).

When the batch evaluates, the report also links ``figures/error_vs_horizon``
(PNG and SVG): the mean error over sessions against horizon, one line per
model (and per ``condition`` or ``group`` when the sessions' metadata split
them), with the range of the sessions shaded. It is drawn from the sessions'
``evaluate.json`` (nothing is recomputed) and only when what it shows changed:
``figures/error_vs_horizon.json`` holds the plotted numbers and their key, so
a rerun with nothing to do neither draws nor imports matplotlib.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from labpipe.batch.tasks import BLOCKED, FAILED, RAN, SKIPPED, SessionResult, one_line
from labpipe.session import atomic_write

REPORT = "report.md"
FIGURES = "figures"
#: Stem of the error-against-horizon figure under FIGURES (``.png``, ``.svg``, and ``.json``: its data and key).
HORIZON_FIGURE = "error_vs_horizon"
#: Metadata keys whose values, when they differ between the evaluated sessions, split the figure's lines.
GROUP_KEYS = ("condition", "group")
#: Part of the figure's key: bump when the drawing changes, so existing figures are redrawn.
FIGURE_VERSION = 1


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


def _evaluations(summary: BatchSummary, root: Path) -> dict[str, dict[str, Any] | None]:
    """``evaluate.json`` of each session whose evaluate stage is up to date (ran or skipped in this run).

    A session whose evaluate stage failed or was blocked may still hold an
    older ``evaluate.json``; it is not shown, as it no longer matches the
    session's inputs.
    """
    if "evaluate" not in summary.stages:
        return {}
    return {sid: _evaluation(root, sid) if r.outcomes.get("evaluate") in (RAN, SKIPPED) else None
            for sid, r in summary.results.items()}


def _session_models(root: Path) -> dict[str, str]:
    """Model name of each session, from the manifest (saved just before the report is written)."""
    from labpipe.batch.manifest import Manifest

    try:
        sessions = Manifest.load(root).sessions
    except Exception:  # noqa: BLE001 - the figure then names no model; the report still gets written
        return {}
    return {sid: str(d.get("model")) for sid, d in sessions.items() if isinstance(d, dict) and d.get("model")}


def horizon_figure_data(evals: dict[str, dict[str, Any] | None], models: dict[str, str],
                        metadata: dict[str, dict[str, str]]) -> dict[str, Any] | None:
    """What the error-against-horizon figure shows, from the sessions' evaluations; None when nothing was evaluated.

    Sessions are grouped by model, and by the first of :data:`GROUP_KEYS`
    whose metadata values differ between them. Per group and horizon:
    mean, min and max over the sessions with a finite error there, and
    their count. Sessions in other units than most are left out (listed).
    """
    usable = {sid: e for sid, e in evals.items() if e and e.get("horizons_ms") and e.get("error")}
    if not usable:
        return None
    unit_counts = Counter(str(e.get("units", "")) for e in usable.values())
    unit = min(unit_counts, key=lambda u: (-unit_counts[u], u))
    left_out = sorted(sid for sid, e in usable.items() if str(e.get("units", "")) != unit)
    usable = {sid: e for sid, e in usable.items() if str(e.get("units", "")) == unit}
    group_key = next((k for k in GROUP_KEYS if len({metadata.get(sid, {}).get(k, "") for sid in usable}) > 1), None)
    members: dict[str, list[str]] = {}
    for sid in sorted(usable):
        label = models.get(sid, "?")
        if group_key:
            label += f", {group_key}={metadata.get(sid, {}).get(group_key) or '(none)'}"
        members.setdefault(label, []).append(sid)
    groups = {}
    for label in sorted(members):
        by_ms: dict[float, list[float]] = {}
        for sid in members[label]:
            e = usable[sid]
            for ms, err in zip(e["horizons_ms"], e["error"]):
                if isinstance(err, (int, float)) and math.isfinite(err):
                    by_ms.setdefault(float(ms), []).append(float(err))
        if not by_ms:
            continue
        ms = sorted(by_ms)
        groups[label] = {"sessions": members[label], "horizons_ms": ms,
                         "mean": [sum(by_ms[m]) / len(by_ms[m]) for m in ms],
                         "min": [min(by_ms[m]) for m in ms], "max": [max(by_ms[m]) for m in ms],
                         "n": [len(by_ms[m]) for m in ms]}
    if not groups:
        return None
    metric = next(iter(usable.values())).get("metric", "mean joint position error")
    return {"metric": metric, "units": unit, "group_key": group_key, "groups": groups, "left_out": left_out}


def _figure_key(name: str, data: dict[str, Any]) -> str:
    from labpipe import __version__

    text = json.dumps({"version": FIGURE_VERSION, "labpipe": __version__, "name": name, "data": data},
                      sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()


def _figure_current(folder: Path, key: str) -> bool:
    """Are the figure's PNG and SVG there, drawn from data with this key?"""
    try:
        recorded = json.loads((folder / f"{HORIZON_FIGURE}.json").read_text()).get("key")
    except (OSError, ValueError, AttributeError):
        return False
    return recorded == key and all((folder / f"{HORIZON_FIGURE}.{x}").is_file() for x in ("png", "svg"))


def draw_horizon_figure(data: dict[str, Any], stem: Path, title: str = "") -> list[Path]:
    """Draw :func:`horizon_figure_data`'s result with :func:`labpipe.figures.error_vs_horizon`; write PNG and SVG.

    matplotlib is imported here, so a batch that draws nothing never loads it.
    """
    from labpipe.figures import error_vs_horizon, save_figure

    groups = data["groups"]
    lines = {f"{label} (n={len(g['sessions'])})": dict(zip(g["horizons_ms"], g["mean"])) for label, g in groups.items()}
    fig = error_vs_horizon(lines, data["units"], title=title)
    ax = fig.axes[0]
    # error_vs_horizon draws one line per entry, in order: shade each line's session range in its colour.
    for line, g in zip(ax.get_lines(), groups.values()):
        if max(g["n"]) > 1:
            ax.fill_between(g["horizons_ms"], g["min"], g["max"], color=line.get_color(), alpha=0.15, lw=0)
    top = max(max(g["max"]) for g in groups.values())
    ax.set_ylim(0, max(ax.get_ylim()[1], top * 1.05))
    ax.set_ylabel(f"{data['metric']} ({data['units']})")
    return save_figure(fig, stem)


def _remove_figures(folder: Path) -> None:
    """Take away this module's figure files (nothing was evaluated now: the report links none)."""
    for ext in ("png", "svg", "json"):
        (folder / f"{HORIZON_FIGURE}.{ext}").unlink(missing_ok=True)
    try:
        folder.rmdir()  # only if empty: files someone else put there stay
    except OSError:
        pass


def _figures_section(root: Path, name: str, evals: dict[str, dict[str, Any] | None],
                     metadata: dict[str, dict[str, str]]) -> list[str]:
    """Bring ``figures/`` up to date with the evaluations; the report's lines that link it (none when nothing was evaluated)."""
    folder = root / FIGURES
    data = horizon_figure_data(evals, _session_models(root), metadata) if any(evals.values()) else None
    if data is None:
        _remove_figures(folder)
        return []
    key = _figure_key(name, data)
    out = ["", "## Error against horizon", ""]
    if not _figure_current(folder, key):
        try:
            folder.mkdir(exist_ok=True)
            draw_horizon_figure(data, folder / HORIZON_FIGURE, title=f"{name}: mean over sessions, shaded: their range")
            text = json.dumps({"key": key, **data}, indent=1, sort_keys=True) + "\n"
            atomic_write(folder / f"{HORIZON_FIGURE}.json", lambda tmp: tmp.write_text(text, encoding="utf-8"))
        except Exception as exc:  # noqa: BLE001 - a figure must not cost the batch its report
            (folder / f"{HORIZON_FIGURE}.json").unlink(missing_ok=True)  # redraw next time
            for ext in ("png", "svg"):
                (folder / f"{HORIZON_FIGURE}.{ext}").unlink(missing_ok=True)
            return out + [f"Figure not drawn: {_cell(one_line(exc) or type(exc).__name__)}"]
    png, svg = f"{FIGURES}/{HORIZON_FIGURE}.png", f"{FIGURES}/{HORIZON_FIGURE}.svg"
    by = "model" + (f" and {data['group_key']}" if data["group_key"] else "")
    out += [f"![error vs horizon]({png})", "",
            (f"{data['metric'].capitalize()} ({data['units']}) at each horizon: the mean over the sessions of each "
             f"{by} (line; n sessions in the legend) and their range (shaded). SVG: [{svg}]({svg}); "
             f"numbers: [{FIGURES}/{HORIZON_FIGURE}.json]({FIGURES}/{HORIZON_FIGURE}.json).")]
    if data["left_out"]:
        out += ["", f"Left out (errors not in {data['units']}): {_cell(', '.join(data['left_out']))}."]
    return out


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
    evals = _evaluations(summary, root)
    horizons = next((e["horizons_ms"] for e in evals.values() if e), [])
    out += _figures_section(root, name, evals, metadata)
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
