"""Figures of forecasting results (matplotlib, object API on the Agg backend; PNG and SVG).

Every function takes plain data (dicts of arrays, as the benchmark tables,
bundles and prediction files give them: see :mod:`labpipe.report` for the
readers) and returns a :class:`matplotlib.figure.Figure` that is not
registered with pyplot: nothing global is touched, figures are freed with
their last reference, and no display is needed. :func:`save_figure` writes
one as PNG and SVG, each atomically.

============================  ==============================================
function                      what it shows
============================  ==============================================
:func:`error_vs_horizon`      mean error against horizon (ms) per method,
                              the paper's numbers dashed: its tables' shape
:func:`per_joint_error`       mean error of each joint per method (bars)
:func:`filmstrip`             ground truth and each method's forecast from
                              one moment, side by side along the horizon
                              (the paper's Figure 3)
:func:`training_curves`       training and validation loss per epoch
:func:`trajectory_cone`       a joint's coordinate over time, forecasts from
                              chosen frames, and a cone of the measured
                              mean error around each
============================  ==============================================

Horizons are in milliseconds after the last observed frame; errors and
coordinates in the session's units (named in ``unit``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Mapping, Sequence

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import LineCollection
from matplotlib.figure import Figure
from matplotlib.patches import Rectangle
from numpy.typing import ArrayLike, NDArray

from labpipe.errors import LabpipeError
from labpipe.session import atomic_write

Array = NDArray[np.float64]
#: Colours for methods in order (matplotlib's tab10, colour-blind friendly enough); ground truth is black.
PALETTE = ("#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b", "#e377c2", "#17becf", "#bcbd22",
           "#7f7f7f")
TRUTH = "#000000"


def new_figure(width_in: float, height_in: float) -> Figure:
    """A figure on its own Agg canvas (never pyplot's global figure manager)."""
    fig = Figure(figsize=(width_in, height_in), dpi=100, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def save_figure(fig: Figure, stem: str | Path, formats: Sequence[str] = ("png", "svg")) -> list[Path]:
    """Write ``fig`` as ``stem.png`` and ``stem.svg`` (each atomically); return the paths.

    SVG files carry no creation date, so the same figure gives the same bytes.
    """
    stem = Path(stem)
    out = []
    for fmt in formats:
        path = stem.with_suffix(f".{fmt}")
        atomic_write(path, lambda tmp, f=fmt: _savefig(fig, tmp, f))
        out.append(path)
    return out


def _savefig(fig: Figure, target, fmt: str) -> None:
    """``fig.savefig`` with reproducible SVG: no date, clip-path ids from a fixed salt.

    The salt is set with ``rc_context``, which restores matplotlib's settings
    afterwards: nothing global is left changed.
    """
    import matplotlib

    with matplotlib.rc_context({"svg.hashsalt": "labpipe"}):
        fig.savefig(target, format=fmt, metadata={"Date": None} if fmt == "svg" else {})


def figure_bytes(fig: Figure, fmt: str = "png") -> bytes:
    """The figure encoded in memory (for embedding in a report)."""
    import io

    buf = io.BytesIO()
    _savefig(fig, buf, fmt)
    return buf.getvalue()


def _colour(k: int) -> str:
    return PALETTE[k % len(PALETTE)]


def error_vs_horizon(methods: Mapping[str, Mapping[float, float]], unit: str, title: str = "",
                     paper: Mapping[str, Mapping[float, float]] | None = None) -> Figure:
    """Mean error against horizon, one line per method.

    Parameters
    ----------
    methods
        ``{method: {horizon_ms: error}}``, e.g. a row of each method of a
        benchmark table (80, 160, 320, 400, 560, 640, 720, 1000 ms).
    unit
        Unit of the errors (y label), e.g. ``"mm"`` or ``"rad"``.
    paper
        Published numbers ``{label: {horizon_ms: error}}``, drawn dashed
        with open markers next to ours.
    """
    if not methods and not paper:
        raise LabpipeError(f"no errors to plot{' for ' + title if title else ''}")
    fig = new_figure(6.4, 3.8)
    ax = fig.add_subplot()
    for k, (name, by_ms) in enumerate(methods.items()):
        ms = np.array(sorted(by_ms), dtype=float)
        ax.plot(ms, [by_ms[m] for m in sorted(by_ms)], "-o", ms=4, color=_colour(k), label=name)
    for k, (name, by_ms) in enumerate((paper or {}).items()):
        ms = np.array(sorted(by_ms), dtype=float)
        ax.plot(ms, [by_ms[m] for m in sorted(by_ms)], "--o", ms=5, mfc="none", color="#555555",
                label=f"{name} (paper)")
    ax.set_xlabel("horizon (ms)")
    ax.set_ylabel(f"mean error ({unit})")
    ax.set_xlim(left=0)
    ax.set_ylim(bottom=0)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, frameon=False)
    if title:
        ax.set_title(title, fontsize=10)
    return fig


def per_joint_error(methods: Mapping[str, ArrayLike], joint_names: Sequence[str], unit: str,
                    title: str = "") -> Figure:
    """Grouped bars: mean error of every joint (x) for each method (colour)."""
    if not methods:
        raise LabpipeError("no per-joint errors to plot")
    n_j = len(joint_names)
    fig = new_figure(max(6.0, 0.45 * n_j * max(1, len(methods)) ** 0.5 + 2.0), 3.6)
    ax = fig.add_subplot()
    width = 0.8 / len(methods)
    x = np.arange(n_j)
    for k, (name, err) in enumerate(methods.items()):
        e = np.asarray(err, dtype=float)
        if e.shape != (n_j,):
            raise LabpipeError(f"{name}: {e.shape[0]} per-joint errors for {n_j} joints")
        ax.bar(x + (k - (len(methods) - 1) / 2) * width, e, width, color=_colour(k), label=name)
    ax.set_xticks(x, joint_names, rotation=60 if n_j > 8 else 0, ha="right" if n_j > 8 else "center", fontsize=8)
    ax.set_ylabel(f"mean error ({unit})")
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=8, frameon=False)
    if title:
        ax.set_title(title, fontsize=10)
    return fig


def filmstrip(rows: Mapping[str, Array], times_ms: Sequence[float], bones: Sequence[tuple[int, int]],
              axes: tuple[int, int] = (0, 2), title: str = "", axis_names: str = "xyz") -> Figure:
    """Ground truth and each method from the same moment, along the horizon (the paper's Figure 3).

    Parameters
    ----------
    rows
        ``{label: poses (C, J, D)}``, first the ground truth, then each
        method; column ``c`` is the pose ``times_ms[c]`` after the last
        observed frame. NaN joints are left out.
    times_ms
        Column times.
    bones
        ``(parent, child)`` joint indices.
    axes
        The two session axes drawn (default x and z: a side view).

    All panels share one scale (equal aspect), set by the ground truth, and
    one centre: the truth's mean position over the horizon. A forecast that
    drifts or blows up therefore shows as such, cut off at its panel's edge
    rather than shrinking every other panel.
    """
    labels = list(rows)
    if not labels:
        raise LabpipeError("no poses for a filmstrip")
    poses = {k: np.asarray(v, dtype=float)[..., list(axes)] for k, v in rows.items()}
    n_c = len(times_ms)
    for k, p in poses.items():
        if p.shape[0] != n_c:
            raise LabpipeError(f"{k}: {p.shape[0]} poses for {n_c} columns")
    truth = poses[labels[0]]
    centre = np.nanmean(truth, axis=(0, 1))
    if not np.isfinite(centre).all():
        raise LabpipeError(f"{labels[0]}: no finite joint to centre the filmstrip on")
    half = float(np.nanmax(np.abs(truth - centre))) * 1.25 or 1.0
    # One axes holding every panel (row r, column c centred at (2 half c, -2 half r)), each panel's
    # lines clipped to its own square: a grid of subplots would cost a layout pass per panel.
    fig = new_figure(1.3 * n_c + 1.4, 1.3 * len(labels) + 0.7)
    ax = fig.add_subplot()
    seg_index = np.array(bones, dtype=int).reshape(-1, 2)
    step = 2.0 * half
    for r, label in enumerate(labels):
        colour = TRUTH if r == 0 else _colour(r - 1)
        for c in range(n_c):
            offset = np.array([c * step, -r * step])
            p = poses[label][c] - centre + offset                                    # (J, 2)
            box = Rectangle(offset - 0.48 * step, 0.96 * step, 0.96 * step, facecolor="none",
                            edgecolor="#cccccc", linewidth=0.8)
            ax.add_patch(box)
            segs = p[seg_index]
            lines = LineCollection(segs[np.isfinite(segs).all(axis=(1, 2))], colors=colour, linewidths=1.6)
            ax.add_collection(lines)
            (dots,) = ax.plot(p[:, 0], p[:, 1], "o", ms=2.2, color=colour, ls="none")
            lines.set_clip_path(box)
            dots.set_clip_path(box)
        ax.text(-0.55 * step, -r * step, label, rotation=90, ha="right", va="center", fontsize=8)
    for c in range(n_c):
        ax.text(c * step, 0.55 * step, f"{times_ms[c]:.0f} ms", ha="center", va="bottom", fontsize=8)
    ax.set_xlim(-0.6 * step, (n_c - 0.4) * step)
    ax.set_ylim((-len(labels) + 0.4) * step, 0.75 * step)
    ax.set_aspect("equal")
    ax.set_axis_off()
    ax.set_title(f"{axis_names[axes[0]]} (right), {axis_names[axes[1]]} (up); centred on the truth's mean",
                 fontsize=8, y=-0.02, va="top")
    if title:
        fig.suptitle(title, fontsize=10)
    return fig


def training_curves(curves: Mapping[str, Sequence[Mapping[str, float]]], title: str = "") -> Figure:
    """Training (solid) and validation (dashed) loss per epoch of each bundle; the best epoch marked.

    ``curves`` maps a name to a bundle's ``curve``: entries ``{"epoch",
    "train", "validation"}`` (``model.json``).
    """
    curves = {k: v for k, v in curves.items() if v}
    if not curves:
        raise LabpipeError("no training curves to plot (the bundles hold no 'curve')")
    fig = new_figure(6.4, 3.6)
    ax = fig.add_subplot()
    for k, (name, curve) in enumerate(curves.items()):
        ep = np.array([c["epoch"] for c in curve], dtype=float) + 1
        tr = np.array([c.get("train", np.nan) for c in curve], dtype=float)
        va = np.array([c.get("validation", np.nan) for c in curve], dtype=float)
        ax.plot(ep, tr, "-", color=_colour(k), label=f"{name} train")
        ax.plot(ep, va, "--", color=_colour(k), label=f"{name} validation")
        if np.isfinite(va).any():
            best = int(np.nanargmin(va))
            ax.plot(ep[best], va[best], "*", ms=10, color=_colour(k))
    ax.set_xlabel("epoch")
    ax.set_ylabel("loss")
    if all(np.nanmin([c.get("train", np.nan) for c in v] + [c.get("validation", np.nan) for c in v]) > 0
           for v in curves.values()):
        ax.set_yscale("log")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, frameon=False, ncol=2)
    ax.set_title(title or "training curves (star: best validation epoch)", fontsize=10)
    return fig


def trajectory_cone(times_s: Array, observed: Array, starts: Sequence[int], horizon_s: Array,
                    forecasts: Array, spread: Array, labels: Sequence[str], unit: str,
                    title: str = "") -> Figure:
    """Chosen coordinates over time, with forecasts from chosen frames and their error cones.

    Parameters
    ----------
    times_s : (T,)
        Session time of each frame.
    observed : (T, K)
        The ``K`` chosen coordinates (e.g. ``head x``, ``head y``) per frame.
    starts
        Frames after which the forecasts below were made.
    horizon_s : (H,)
        Seconds ahead of each forecast step.
    forecasts : (S, H, K)
        The forecasts, one per start.
    spread : (H,) or (H, K)
        Half-width of the cone at each step: the mean error measured at
        that horizon over the whole session, so the cone shows how far off
        a forecast typically is that far ahead.
    labels
        ``K`` panel labels.
    """
    obs = np.asarray(observed, dtype=float)
    fc = np.asarray(forecasts, dtype=float)
    k_n = obs.shape[1]
    sp = np.asarray(spread, dtype=float)
    sp = np.repeat(sp[:, None], k_n, axis=1) if sp.ndim == 1 else sp
    fig = new_figure(7.0, 1.9 * k_n + 0.6)
    panels = fig.subplots(k_n, 1, squeeze=False, sharex=True)[:, 0]
    for k, ax in enumerate(panels):
        ax.plot(times_s, obs[:, k], "-", color=TRUTH, lw=1.0, label="observed")
        for s, start in enumerate(starts):
            t0 = times_s[start]
            t = np.concatenate([[t0], t0 + horizon_s])
            y = np.concatenate([[obs[start, k]], fc[s, :, k]])
            w = np.concatenate([[0.0], sp[:, k]])
            ax.fill_between(t, y - w, y + w, color=_colour(0), alpha=0.18, lw=0,
                            label="mean error cone" if s == 0 else None)
            ax.plot(t, y, "-", color=_colour(0), lw=1.4, label="forecast" if s == 0 else None)
        ax.set_ylabel(f"{labels[k]} ({unit})", fontsize=8)
        ax.grid(alpha=0.3)
    panels[0].legend(fontsize=7, frameon=False, ncol=3)
    panels[-1].set_xlabel("time (s)")
    if title:
        fig.suptitle(title, fontsize=10)
    return fig
