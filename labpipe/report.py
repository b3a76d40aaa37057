"""One self-contained HTML report of an experiment or a batch (``labpipe report``).

Inputs are files and folders, sorted by what they are
(:func:`collect_inputs`): a folder with ``model.json`` is a model bundle;
an HDF5 file whose ``format`` is ``labpipe-prediction`` is a prediction
file (``labpipe predict``), one whose ``format`` is ``labpipe-session`` a
session; any other folder (a batch's output, say) is searched for all
three, passing over other HDF5 files (a tracker's own output). A rig file and
``docs/benchmarks.md`` may be added.

Sections, each present when its inputs are:

1. **Data**: every session's summary (``labpipe info``'s text).
2. **Cleaning**: the cleaning steps in each session's provenance and what
   they changed (points removed, filled, changed).
3. **Fit residuals**: per session and joint, mean / 95th percentile / max
   distance of the fitted skeleton to the data.
4. **Forecast errors**: each bundle's test errors by horizon, with the
   paper's numbers beside them where ``docs/benchmarks.md`` has them (its
   ``(paper)`` rows); the benchmark tables that name the given bundles.
5. **Forecasts of the sessions**: for each prediction file, its errors on
   its session against the zero- and constant-velocity baselines on the
   same rows, by horizon and by joint; a filmstrip of the truth and each
   method; trajectories of chosen joints with forecast cones.
6. **Training**: the bundles' training curves.
7. **Triggers**: with a rig, :func:`labpipe.live.app.evaluate_replay` on
   each session (with the prediction's bundle when there is one).

The file is one HTML document: CSS inline, figures as base64 PNG data URIs,
no script, no font or any other resource fetched from anywhere, so it
opens offline (``docs/report.md`` gives the headless-Chromium check).
"""

from __future__ import annotations

import base64
import datetime as _dt
import html
import json
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import h5py
import numpy as np

from labpipe import __version__
from labpipe.errors import InputError, LabpipeError
from labpipe.prediction import PREDICTION_FORMAT, Prediction
from labpipe.session import FORMAT_NAME as SESSION_FORMAT
from labpipe.session import Session, atomic_write

MS_HEADER = re.compile(r"^\s*(\d+(?:\.\d+)?)\s*ms\s*$")


# ------------------------------------------------------------------ inputs
@dataclass
class ReportInputs:
    """What a report is made of (paths), sorted by kind.

    Attributes
    ----------
    sessions, predictions, bundles
        Session files, prediction files, bundle folders.
    rig
        A rig file: its rules are scored on every session.
    benchmarks
        ``docs/benchmarks.md``, for the paper's numbers and benchmark tables.
    title
        The report's heading.
    joints
        Joint names whose trajectories are plotted (default: the joint that
        moves most in each session).
    """

    sessions: list[Path] = field(default_factory=list)
    predictions: list[Path] = field(default_factory=list)
    bundles: list[Path] = field(default_factory=list)
    rig: Path | None = None
    benchmarks: Path | None = None
    title: str = "labpipe report"
    joints: tuple[str, ...] = ()


def _h5_format(path: Path) -> str | None:
    try:
        with h5py.File(path, "r") as f:
            value = f.attrs.get("format")
    except OSError:
        raise InputError(path, "cannot be read as HDF5") from None
    return value.decode() if isinstance(value, bytes) else value


def collect_inputs(paths: Iterable[str | Path], **options: Any) -> ReportInputs:
    """Sort files and folders into sessions, predictions and bundles (module docstring).

    Raises
    ------
    InputError
        A path that does not exist, or a file that is neither HDF5 nor a bundle.
    """
    found = ReportInputs(**options)

    def add(path: Path, searched: bool) -> None:
        if path.is_dir():
            if (path / "model.json").is_file():
                found.bundles.append(path)
                return
            for child in sorted(path.iterdir()):
                if child.is_dir() or child.suffix.lower() in (".h5", ".hdf5"):
                    add(child, True)
            return
        if not path.exists():
            raise InputError(path, "no such file or folder")
        if path.suffix.lower() not in (".h5", ".hdf5") and not searched:
            raise InputError(path, "not a session, prediction (.h5) or bundle folder (with model.json)")
        kind = _h5_format(path)
        if kind == PREDICTION_FORMAT:
            found.predictions.append(path)
        elif kind == SESSION_FORMAT:
            found.sessions.append(path)
        elif not searched:  # a tracker's own HDF5 (DeepLabCut ...) found in a folder is passed over
            raise InputError(path, f"is HDF5 but neither a labpipe session nor a prediction file (format {kind!r}); "
                                   "ingest it first (labpipe ingest)")

    for p in paths:
        add(Path(p), False)
    if not (found.sessions or found.predictions or found.bundles):
        raise LabpipeError("nothing to report: give session files, prediction files or bundle folders")
    return found


# --------------------------------------------------------------- markdown
@dataclass
class MarkdownTable:
    """A pipe table of a markdown file, with where it sits.

    Attributes
    ----------
    section
        Name of the enclosing ``<!-- begin:NAME -->`` block ("" outside any).
    heading
        The last ``##``/``###`` heading above it.
    caption
        The last bold line (``**...**``) above it, "" if none since the heading.
    header, rows
        Cells as text.
    notes
        The text lines between the heading and the table (commands, bundle paths).
    """

    section: str
    heading: str
    caption: str
    header: list[str]
    rows: list[list[str]]
    notes: str = ""


def _cells(line: str) -> list[str]:
    return [c.strip() for c in line.strip().strip("|").split("|")]


def parse_markdown_tables(text: str) -> list[MarkdownTable]:
    """Every pipe table of a markdown text, with its section, heading and caption."""
    tables: list[MarkdownTable] = []
    section = heading = caption = ""
    notes: list[str] = []
    lines = text.splitlines()
    k = 0
    while k < len(lines):
        line = lines[k].strip()
        if m := re.match(r"<!-- begin:(\S+) -->", line):
            section = m.group(1)
        elif re.match(r"<!-- end:\S+ -->", line):
            section = ""
        elif line.startswith("#"):
            heading, caption, notes = line.lstrip("#").strip(), "", []
        elif line.startswith("**") and line.endswith("**"):
            caption = line.strip("*").strip()
        elif line.startswith("|") and k + 1 < len(lines) and re.match(r"^\|[\s:|-]+\|$", lines[k + 1].strip()):
            header = _cells(line)
            rows = []
            k += 2
            while k < len(lines) and lines[k].strip().startswith("|"):
                rows.append(_cells(lines[k]))
                k += 1
            tables.append(MarkdownTable(section, heading, caption, header, rows, "\n".join(notes)))
            continue
        elif line:
            notes.append(line)
        k += 1
    return tables


def _number(cell: str) -> float | None:
    try:
        return float(cell.split()[0])
    except (ValueError, IndexError):
        return None


def horizon_rows(table: MarkdownTable) -> tuple[dict[str, dict[float, float]], dict[str, dict[float, float]]]:
    """``(ours, paper)``: each row of a horizon table as ``{label: {ms: value}}``.

    Columns whose header is ``"<n> ms"`` are horizons; the others (``mean``)
    are skipped, and so are cells that are not numbers (``–``). Rows
    labelled ``... (paper)`` go to ``paper`` without the suffix.
    """
    cols = [(i, float(m.group(1))) for i, h in enumerate(table.header) if (m := MS_HEADER.match(h))]
    ours: dict[str, dict[float, float]] = {}
    paper: dict[str, dict[float, float]] = {}
    for row in table.rows:
        values = {ms: v for i, ms in cols if i < len(row) and (v := _number(row[i])) is not None}
        if not values:
            continue
        label = row[0]
        if label.endswith("(paper)"):
            paper[label[: -len("(paper)")].strip()] = values
        else:
            ours[label] = values
    return ours, paper


def paper_numbers(tables: Sequence[MarkdownTable], group: str, metric: str) -> dict[float, float] | None:
    """The paper's figures for a bundle's test ``group`` and ``metric``, from ``docs/benchmarks.md``.

    ``reference`` (the Lie-X Table 2 metric) is looked up in section
    ``hmr-animals`` under the heading ``<group>: ...``; ``euler`` (Human3.6M
    Table 1) in section ``hmr-h36m`` as the row ``<group> <model> (paper)``.
    """
    for t in tables:
        if metric == "reference" and t.section == "hmr-animals" and t.heading.startswith(f"{group}:") \
                and "reference" in t.caption:
            _, paper = horizon_rows(t)
            if paper:
                return next(iter(paper.values()))
        if metric == "euler" and t.section == "hmr-h36m" and "Euler" in t.caption:
            _, paper = horizon_rows(t)
            for label, values in paper.items():
                if label.startswith(f"{group} "):  # "walking " is not "walkingdog ..."
                    return values
    return None


# ------------------------------------------------------------------ html
CSS = """
body{font-family:system-ui,-apple-system,"Segoe UI",Helvetica,Arial,sans-serif;margin:2em auto;max-width:70em;
padding:0 1em;color:#222;line-height:1.4}
h1{font-size:1.6em;border-bottom:2px solid #444}h2{font-size:1.3em;margin-top:2em;border-bottom:1px solid #bbb}
h3{font-size:1.05em}table{border-collapse:collapse;margin:.6em 0 1.2em;font-size:.85em}
th,td{border:1px solid #ccc;padding:.2em .5em;text-align:right}th:first-child,td:first-child{text-align:left}
th{background:#f0f0f0}tr.paper td{color:#666;font-style:italic}pre{background:#f7f7f7;padding:.6em;
overflow-x:auto;font-size:.8em}figure{margin:1em 0}figcaption{font-size:.85em;color:#555}
img{max-width:100%;height:auto}.note{color:#666;font-size:.85em}
"""


def _esc(value: Any) -> str:
    return html.escape(str(value), quote=True)


def html_table(header: Sequence[str], rows: Sequence[Sequence[Any]], paper_rows: Iterable[int] = ()) -> str:
    """An HTML table (text escaped); rows whose index is in ``paper_rows`` are styled as published figures."""
    marked = set(paper_rows)
    head = "".join(f"<th>{_esc(h)}</th>" for h in header)
    paper = ' class="paper"'
    body = "".join(
        f"<tr{paper if k in marked else ''}>" + "".join(f"<td>{_esc(c)}</td>" for c in row) + "</tr>"
        for k, row in enumerate(rows))
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


def markdown_to_html(text: str) -> str:
    """Pipe tables to HTML tables, other non-empty lines to paragraphs (escaped)."""
    out: list[str] = []
    tables = {id(t): t for t in parse_markdown_tables(text)}
    lines = text.splitlines()
    k = 0
    remaining = list(tables.values())
    while k < len(lines):
        line = lines[k].strip()
        if remaining and line.startswith("|") and _cells(line) == remaining[0].header:
            t = remaining.pop(0)
            out.append(html_table(t.header, t.rows, [i for i, r in enumerate(t.rows) if r[0].endswith("(paper)")]))
            k += 2 + len(t.rows)
            continue
        if line and not line.startswith("<!--"):
            out.append(f"<p>{_esc(line.lstrip('#').strip('*'))}</p>")
        k += 1
    return "\n".join(out)


def figure_html(fig: Any, caption: str) -> str:
    """A figure as an ``<img>`` with a base64 PNG data URI (no file beside the report)."""
    from labpipe.figures import figure_bytes

    data = base64.b64encode(figure_bytes(fig, "png")).decode("ascii")
    return (f'<figure><img alt="{_esc(caption)}" src="data:image/png;base64,{data}">'
            f"<figcaption>{_esc(caption)}</figcaption></figure>")


def _fmt(v: Any, digits: int = 3) -> str:
    if isinstance(v, (float, np.floating)):
        return "–" if not np.isfinite(v) else f"{float(v):.{digits}g}"
    return str(v)


# --------------------------------------------------------------- sections
def data_section(sessions: Mapping[str, Session]) -> str:
    """Section 1: ``labpipe info``'s summary of every session."""
    from labpipe.summary import describe_session

    parts = ["<h2>Data</h2>"]
    rows = [[name, s.n_frames, f"{s.fps:g}", f"{s.duration:.1f}", s.n_individuals, s.skeleton.name,
             f"{s.n_dims}-D {s.units}", f"{100 * (1 - np.isfinite(s.keypoints).all(-1).mean()):.2f}"]
            for name, s in sessions.items()]
    parts.append(html_table(["session", "frames", "fps", "seconds", "individuals", "skeleton", "space",
                             "missing %"], rows))
    for name, s in sessions.items():
        parts.append(f"<h3>{_esc(name)}</h3><pre>{_esc(describe_session(s, name))}</pre>")
    return "\n".join(parts)


def cleaning_section(sessions: Mapping[str, Session]) -> str:
    """Section 2: the cleaning steps recorded in each session's provenance."""
    from labpipe.clean import STEPS

    names = {v[0] for v in STEPS.values()}
    rows = []
    for name, s in sessions.items():
        for p in s.provenance:
            if p.get("step") in names:
                detail = ", ".join(f"{k} {_fmt(v)}" for k, v in p.items()
                                   if k not in ("step", "time", "labpipe_version") and not isinstance(v, (dict, list)))
                rows.append([name, p["step"], detail])
    body = html_table(["session", "step", "parameters and what changed"], rows) if rows else \
        '<p class="note">No cleaning step in these sessions\' provenance (<code>labpipe clean</code> was not run).</p>'
    return "<h2>Cleaning</h2>\n" + body


def fit_section(sessions: Mapping[str, Session]) -> str:
    """Section 3: residuals of the skeleton fit, per session and joint."""
    parts = ["<h2>Fit residuals</h2>"]
    fitted = {n: s for n, s in sessions.items() if s.fit is not None}
    if not fitted:
        return parts[0] + '\n<p class="note">No session has been fitted (<code>labpipe fit</code>).</p>'
    for name, s in fitted.items():
        r = s.fit.residual  # (T, I, J)
        rows = []
        for j, joint in enumerate(s.skeleton.joint_names):
            v = r[:, :, j][np.isfinite(r[:, :, j])]
            rows.append([joint, v.size, *(["–"] * 3 if v.size == 0 else
                                           [_fmt(v.mean()), _fmt(np.percentile(v, 95)), _fmt(v.max())])])
        parts.append(f"<h3>{_esc(name)} ({_esc(s.fit.frames)} frames, {_esc(s.units)})</h3>")
        parts.append(html_table(["joint", "points", "mean", "p95", "max"], rows))
    return "\n".join(parts)


@dataclass
class BundleInfo:
    """The parts of a bundle's ``model.json`` a report shows (weights are never loaded)."""

    name: str
    path: Path
    manifest: dict[str, Any]

    @property
    def curve(self) -> list[dict[str, Any]]:
        return list(self.manifest.get("curve", []))

    @property
    def test(self) -> dict[str, dict[str, dict[str, float]]]:
        return dict(self.manifest.get("metrics", {}).get("test", {}))


def read_bundle_info(path: Path) -> BundleInfo:
    """Read ``model.json`` of a bundle folder (its metrics and curve; not the weights)."""
    manifest = Path(path) / "model.json"
    try:
        data = json.loads(manifest.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise InputError(manifest, f"cannot be read as JSON ({exc})") from None
    if not isinstance(data, dict):
        raise InputError(manifest, "is not a JSON object")
    return BundleInfo(Path(path).name, Path(path), data)


_METRIC_UNITS = {"mpjpe": "session units", "mpjpe_mm": "mm", "euler": "rad", "reference": "rad"}


def bundle_error_section(bundles: Sequence[BundleInfo], tables: Sequence[MarkdownTable]) -> str:
    """Section 4: each bundle's test errors by horizon, the paper's beside them; matching benchmark tables."""
    from labpipe.figures import error_vs_horizon

    parts = ["<h2>Forecast errors of the models (test split)</h2>"]
    for b in bundles:
        for group, metrics in b.test.items():
            for metric, by_ms in metrics.items():
                ours = {float(ms): float(v) for ms, v in by_ms.items()}
                ms = sorted(ours)
                rows = [[f"{b.name}", *(_fmt(ours[m], 3) for m in ms)]]
                paper = paper_numbers(tables, group, metric) if metric in ("reference", "euler") else None
                if paper:
                    rows.append(["published (docs/benchmarks.md)", *(_fmt(paper.get(m, float("nan")), 3) for m in ms)])
                parts.append(f"<h3>{_esc(b.name)}: {_esc(group)}, {_esc(metric)} "
                             f"({_esc(_METRIC_UNITS.get(metric, ''))})</h3>")
                parts.append(html_table(["", *(f"{m:g} ms" for m in ms)], rows, [1] if paper else []))
    names = {b.name for b in bundles}
    groups = {g for b in bundles for g in b.test}
    for t in tables:
        named = any(r and r[0].split(" (")[0] in names for r in t.rows) or \
            any(f"runs/{n}" in t.notes for n in names) or any(t.heading.startswith(f"{g}:") for g in groups)
        if not named:
            continue
        ours, paper = horizon_rows(t)
        if not ours:
            continue
        parts.append(f"<h3>docs/benchmarks.md: {_esc(t.heading)}{' — ' + _esc(t.caption) if t.caption else ''}"
                     "</h3>")
        parts.append(html_table(t.header, t.rows, [i for i, r in enumerate(t.rows) if r[0].endswith("(paper)")]))
        unit = "rad" if "rad" in t.caption else ("mm" if "mm" in t.caption else "units")
        fig = error_vs_horizon(ours, unit, f"{t.heading}: {t.caption}", _dedupe(paper))
        parts.append(figure_html(fig, f"Error against horizon per method ({t.heading}); dashed: the paper."))
    return "\n".join(parts)


def _dedupe(paper: Mapping[str, Mapping[float, float]]) -> dict[str, Mapping[float, float]]:
    """Paper rows that repeat one published row under each of our names are shown once, as "HMR"."""
    distinct = {tuple(sorted(v.items())) for v in paper.values()}
    if len(paper) > 1 and len(distinct) == 1:
        return {"HMR": next(iter(paper.values()))}
    return dict(paper)


def training_section(bundles: Sequence[BundleInfo]) -> str:
    """Section 6: training curves of the bundles."""
    from labpipe.figures import training_curves

    curves = {b.name: b.curve for b in bundles if b.curve}
    if not curves:
        return ""
    rows = []
    for b in bundles:
        if b.curve:
            best = min(b.curve, key=lambda c: c.get("validation", np.inf))
            m = b.manifest.get("metrics", {})
            rows.append([b.name, len(b.curve), best["epoch"] + 1, _fmt(best.get("validation", np.nan), 4),
                         _fmt(m.get("train_wall_s", np.nan) / 60.0, 3)])
    return "\n".join(["<h2>Training</h2>",
                      html_table(["bundle", "epochs", "best epoch", "best validation loss", "minutes"], rows),
                      figure_html(training_curves(curves), "Training (solid) and validation (dashed) loss.")])


def baseline_like(session: Session, pred: Prediction, kind: str) -> Prediction:
    """A zero- or constant-velocity forecast on exactly ``pred``'s rows and horizon steps.

    Constant velocity takes each joint's velocity over the last observed
    session frame; rows without a previous frame repeat the pose.
    """
    from labpipe.render.predictions import frame_step

    step = frame_step(session, pred)
    last = pred.frame_index * step
    kp = session.keypoints
    base = kp[last]
    h = np.arange(1, len(pred.horizon_s) + 1, dtype=np.float64) * step  # session frames ahead
    if kind == "zero_velocity":
        pos = np.broadcast_to(base[:, None], (len(last), len(h), *kp.shape[1:])).copy()
    elif kind == "constant_velocity":
        vel = base - kp[np.maximum(last - 1, 0)]
        pos = base[:, None] + h[None, :, None, None, None] * vel[:, None]
    else:
        raise LabpipeError(f"unknown baseline {kind!r}")
    return Prediction(pred.frame_index, pred.horizon_s, pos, np.zeros(pos.shape[:3] + (0,)), pred.fps)


def _busiest_joint(session: Session) -> int:
    """The joint that travels farthest over the session (the most telling trajectory)."""
    d = np.linalg.norm(np.diff(session.keypoints[:, 0], axis=0), axis=-1)
    return int(np.nanargmax(np.nansum(d, axis=0)))


def _joint_index(session: Session, name: str, source: str) -> int:
    try:
        return session.skeleton.index(name)
    except KeyError:
        raise InputError(source, f"has no joint {name!r} (joints: {', '.join(session.skeleton.joint_names)})") from None


def forecast_section(session_name: str, session: Session, pred_name: str, pred: Prediction,
                     joints: Sequence[str] = (), method: str | None = None) -> str:
    """Section 5 for one prediction: errors against baselines, filmstrip, trajectories with cones.

    ``method`` names the forecaster in tables and legends (default: the
    prediction file's stem). Filmstrip and trajectories show the first
    individual; the errors are over all of them.
    """
    from labpipe.render.predictions import frame_step, is_body_centred, placed_positions, prediction_errors, \
        summarise_errors

    chosen = [_joint_index(session, j, session_name) for j in joints] if joints else [_busiest_joint(session)]
    step = frame_step(session, pred, pred_name)
    method = method or Path(pred_name).stem
    methods = {method: pred}
    for kind in ("zero_velocity", "constant_velocity"):
        if kind != method:  # a baseline's own prediction file is not compared with itself
            methods[kind] = baseline_like(session, pred, kind)
    # A body-centred model is scored on posture alone: the baselines then are too (same rows, same terms).
    centred = is_body_centred(session, pred)
    summaries = {m: summarise_errors(prediction_errors(session, p, centred), p.horizon_s) for m, p in methods.items()}
    placed = {m: placed_positions(session, p, step) for m, p in methods.items()}
    ms = np.round(pred.horizon_s * 1000.0, 3)
    parts = [f"<h2>Forecasts of {_esc(session_name)} by {_esc(pred_name)}</h2>",
             f'<p class="note">{len(pred.frame_index)} forecasts, {len(ms)} steps of {1000 / pred.fps:.0f} ms; '
             f"errors are distances to the recorded joints ({_esc(session.units)}), mean over forecasts and joints"
             f"{', relative to the root joint (the model is body-centred)' if centred else ''}; "
             "baselines on the same rows.</p>",
             _error_parts(session_name, session, summaries, ms),
             _filmstrip_part(session_name, session, pred, placed, step, ms),
             _trajectory_part(session_name, session, pred, placed[method], summaries[method].by_horizon, chosen,
                              step)]
    return "\n".join(p for p in parts if p)


def _error_parts(session_name: str, session: Session, summaries: Mapping[str, Any], ms: np.ndarray) -> str:
    """The error table by horizon, its figure, and the per-joint figure."""
    from labpipe.figures import error_vs_horizon, per_joint_error

    pick = _table_horizons(ms)
    rows = [[m, *(_fmt(s.by_horizon[i], 4) for i in pick), _fmt(float(np.nanmean(s.by_horizon)), 4)]
            for m, s in summaries.items()]
    curves = {m: {float(ms[i]): float(s.by_horizon[i]) for i in range(len(ms))} for m, s in summaries.items()}
    return "\n".join([
        html_table(["", *(f"{ms[i]:g} ms" for i in pick), f"mean 0–{ms[-1]:g} ms"], rows),
        figure_html(error_vs_horizon(curves, session.units, f"{session_name}: error against horizon"),
                    "Mean per-joint position error against horizon."),
        figure_html(per_joint_error({m: s.by_joint for m, s in summaries.items()}, session.skeleton.joint_names,
                                    session.units, f"per-joint error, mean over 0–{ms[-1]:g} ms"),
                    "Mean error of each joint over the whole horizon.")])


def _filmstrip_part(session_name: str, session: Session, pred: Prediction, placed: Mapping[str, np.ndarray],
                    step: int, ms: np.ndarray) -> str:
    """The filmstrip of the forecast whose truth travels farthest over the horizon (where methods differ)."""
    from labpipe.figures import filmstrip

    target = (pred.frame_index[:, None] + np.arange(1, len(ms) + 1)[None]) * step
    inside = target[:, -1] < session.n_frames
    if not inside.any():
        return ""
    travel = np.full(len(target), -np.inf)
    ends = session.keypoints[target[inside, -1], 0] - session.keypoints[pred.frame_index[inside] * step, 0]
    travel[inside] = np.nan_to_num(np.linalg.norm(ends, axis=-1).mean(axis=-1), nan=-np.inf)
    row = int(np.argmax(travel))
    cols = _filmstrip_columns(len(ms))
    strip = {"ground truth": session.keypoints[target[row, cols], 0]}
    strip.update({m: p[row, cols, 0] for m, p in placed.items()})
    last = int(pred.frame_index[row] * step)
    fig = filmstrip(strip, ms[cols], session.skeleton.bones, _strip_axes(session),
                    f"{session_name}: forecast after frame {last} (t = {session.timestamps[last]:.2f} s)")
    return figure_html(fig, "Ground truth and each method along the horizon, from the same moment "
                            "(cf. the paper's Figure 3).")


def _trajectory_part(session_name: str, session: Session, pred: Prediction, model_pos: np.ndarray,
                     spread: np.ndarray, chosen: Sequence[int], step: int, n_starts: int = 6) -> str:
    """Coordinates of the chosen joints over time, forecasts from ``n_starts`` moments, error cones."""
    from labpipe.figures import trajectory_cone

    cols = [(j, a) for j in chosen for a in range(min(session.n_dims, 3))]
    labels = [f"{session.skeleton.joint_names[j]} {'xyz'[a]}" for j, a in cols]
    observed = np.stack([session.keypoints[:, 0, j, a] for j, a in cols], axis=-1)
    rows = np.linspace(0, len(pred.frame_index) - 1, n_starts + 2)[1:-1].astype(int)
    forecasts = np.stack([model_pos[rows, :, 0, j, a] for j, a in cols], axis=-1)
    fig = trajectory_cone(session.timestamps, observed, list(pred.frame_index[rows] * step), pred.horizon_s,
                          forecasts, spread, labels, session.units, f"{session_name}: trajectories and forecasts")
    return figure_html(fig, f"Observed coordinates of {', '.join(session.skeleton.joint_names[j] for j in chosen)} "
                            f"(black), forecasts from {n_starts} moments (blue) and a cone of the model's mean "
                            "error at each horizon.")


def _strip_axes(session: Session) -> tuple[int, int]:
    """The view of a filmstrip: the pose's largest extent drawn upwards, its second largest across.

    An upright person (Human3.6M, y up) is seen from the side; a mouse or a
    fish, longest along the floor, from above. Extents are per pose
    (max - min over joints), averaged over frames.
    """
    if session.n_dims == 2:
        return (0, 1)
    kp = session.keypoints[:, 0]
    with np.errstate(invalid="ignore"):
        extent = np.nanmean(np.nanmax(kp, axis=1) - np.nanmin(kp, axis=1), axis=0)
    order = np.argsort(-np.nan_to_num(extent, nan=0.0))
    return int(order[1]), int(order[0])


def _table_horizons(ms: np.ndarray) -> list[int]:
    """Columns for an error table: the paper's horizons where present (then whole seconds beyond,
    up to four of them, the last step included), else up to 8 evenly spread."""
    paper = [80, 160, 320, 400, 560, 640, 720, 1000]
    found = [int(np.flatnonzero(np.isclose(ms, p))[0]) for p in paper if np.isclose(ms, p).any()]
    if len(found) >= 3:
        beyond = [int(np.flatnonzero(np.isclose(ms, t))[0]) for t in np.arange(2000, ms[-1] + 1, 1000)
                  if np.isclose(ms, t).any()]
        if beyond or ms[-1] > 1000:
            beyond = sorted(set(np.array(beyond)[np.linspace(0, len(beyond) - 1, min(4, len(beyond))).astype(int)]
                                .tolist() + [len(ms) - 1])) if beyond else [len(ms) - 1]
        return found + [b for b in beyond if b not in found]
    return sorted(set(np.linspace(0, len(ms) - 1, min(8, len(ms))).round().astype(int).tolist()))


def _filmstrip_columns(h: int, n: int = 6) -> np.ndarray:
    return np.unique(np.linspace(0, h - 1, min(n, h)).round().astype(int))


def trigger_section(rig: Path, session_paths: Sequence[Path], models: Mapping[Path, Path | None]) -> str:
    """Section 7: the rig's rules scored on each session (:func:`labpipe.live.app.evaluate_replay`)."""
    from labpipe.live.app import evaluate_replay

    parts = [f"<h2>Triggers: {_esc(rig)}</h2>",
             '<p class="note">Each rule scored on the recorded session against what happened next '
             "(labpipe live --evaluate).</p>"]
    for s in session_paths:
        model = models.get(s)
        table, _ = evaluate_replay(rig, model, s)
        parts.append(f"<h3>{_esc(s)}{' with ' + _esc(model) if model else ''}</h3>")
        parts.append(markdown_to_html(table))
    return "\n".join(parts)


# ------------------------------------------------------------------ build
def _pair_predictions(inputs: ReportInputs) -> list[tuple[Path, Path, Path | None]]:
    """``(prediction, its session, its bundle)``, from the prediction file's attributes.

    A session named in the file is matched among the inputs by resolved
    path, then by file name; failing both, the named file is read if it
    exists. Its bundle likewise, among the input bundles or on disk.
    """
    pairs = []
    for p in inputs.predictions:
        with h5py.File(p, "r") as f:
            named = str(f.attrs.get("session", ""))
            bundle = str(f.attrs.get("bundle", ""))
        match = [s for s in inputs.sessions if named and s.resolve() == Path(named).resolve()] or \
                [s for s in inputs.sessions if named and s.name == Path(named).name]
        if match:
            session = match[0]
        elif named and Path(named).is_file():
            session = Path(named)
        elif len(inputs.sessions) == 1:
            session = inputs.sessions[0]
        else:
            raise InputError(p, f"its session {named or '(unnamed)'} is not among the inputs; add the session file")
        b = [x for x in inputs.bundles if bundle and (x.resolve() == Path(bundle).resolve() or x.name == Path(bundle).name)]
        pairs.append((p, session, b[0] if b else (Path(bundle) if bundle and (Path(bundle) / "model.json").is_file()
                                                  else None)))
    return pairs


def _method_name(pred_path: Path) -> str:
    """What made a prediction file: its bundle folder's name (or baseline's), else the file's stem."""
    with h5py.File(pred_path, "r") as f:
        bundle = str(f.attrs.get("bundle", "")).rstrip("/")
    return Path(bundle).name if bundle else Path(pred_path).stem


def build_report(inputs: ReportInputs) -> str:
    """The report's HTML text (module docstring)."""
    from labpipe.prediction import read_prediction
    from labpipe.session import read_session

    pairs = _pair_predictions(inputs)
    session_paths = list(dict.fromkeys([*inputs.sessions, *(s for _, s, _ in pairs)]))
    sessions = {str(p): read_session(p) for p in session_paths}
    bundles = [read_bundle_info(b) for b in inputs.bundles]
    tables = parse_markdown_tables(inputs.benchmarks.read_text()) if inputs.benchmarks is not None else []
    body = [f"<h1>{_esc(inputs.title)}</h1>",
            f'<p class="note">labpipe {__version__}, {_dt.datetime.now().strftime("%Y-%m-%d %H:%M")}; '
            f"{len(sessions)} session(s), {len(pairs)} prediction file(s), {len(bundles)} bundle(s)"
            f"{', rig ' + _esc(inputs.rig) if inputs.rig else ''}.</p>"]
    if sessions:
        body += [data_section(sessions), cleaning_section(sessions), fit_section(sessions)]
    if bundles:
        body.append(bundle_error_section(bundles, tables))
    for pred_path, session_path, _ in pairs:
        body.append(forecast_section(str(session_path), sessions[str(session_path)], str(pred_path),
                                     read_prediction(pred_path), inputs.joints, _method_name(pred_path)))
    if bundles:
        body.append(training_section(bundles))
    if inputs.rig is not None and session_paths:
        models = {s: b for _, s, b in pairs}
        body.append(trigger_section(inputs.rig, session_paths, models))
    return ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            f"<meta name=\"viewport\" content=\"width=device-width, initial-scale=1\"><title>{_esc(inputs.title)}"
            f"</title><style>{CSS}</style></head><body>\n" + "\n".join(b for b in body if b) + "\n</body></html>\n")


def write_report(inputs: ReportInputs, output: str | Path) -> Path:
    """Build the report and write it to ``output`` atomically."""
    text = build_report(inputs)
    return atomic_write(output, lambda tmp: tmp.write_text(text, encoding="utf-8"))
