"""Offline scoring of trigger rules against what the animal really did.

Ground truth
------------
The true *events* of a rule are the onsets of its condition on the
**observed** poses: the rule evaluated at lead 0 with the same
``hysteresis`` and ``min_frames`` but no refractory period (the refractory
period is a limit of the stimulus, not of the animal). For a region rule
these are the frames at which the joint really entered the region.

Matching
--------
A firing at time ``f`` is a *hit* if a true event lies in
``[f - tolerance, f + window]``: at most ``tolerance`` before it (a late
firing) and at most ``window`` after it (an early one; a rule that looks
``lead_ms`` ahead should fire about ``lead_ms`` early). Firings are taken
in time order and each takes the earliest event in its interval that no
earlier firing took, so every event is matched to at most one firing
(the earliest that can have it); unmatched firings are false alarms.
(Because all intervals have the same length, this greedy order gives the
largest possible number of matches.)

- ``precision`` = hits / firings, ``recall`` = matched events / events
  (NaN when there is nothing to divide by);
- ``lead_ms`` = event time - firing time for every hit, in ms: positive
  when the command went out before the animal got there;
- ``false_per_min`` = false alarms per minute of recording.

:func:`compare_triggers` scores, for each rule, the rule run on a
forecaster's predictions against the same rule on the observed pose (lead
0: what closed-loop tools do today) and on a constant-acceleration Kalman
extrapolation (:func:`kalman_forecast`) at the same lead.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import torch
from numpy.typing import NDArray

from labpipe.errors import LabpipeError
from labpipe.live.rules import (
    BoundRule,
    RuleSpec,
    at_lead_zero,
    bind_rules,
    evaluate_offline,
    fire_frames,
    rule_flags,
)
from labpipe.models.baselines import KalmanCA
from labpipe.skeleton import Skeleton

Array = NDArray[np.float64]
_EPS_S = 1e-9   # seconds: frame times are ratios, compare them with a little slack
#: Defaults of :func:`kalman_forecast` (see there for where they come from).
KALMAN_WINDOW = 5
KALMAN_PROCESS_NOISE = 0.01
KALMAN_MEASUREMENT_NOISE = 100.0

__all__ = [
    "Score",
    "TriggerRow",
    "align_prediction",
    "compare_triggers",
    "format_table",
    "kalman_forecast",
    "rule_events",
    "score_firings",
]


@dataclass(frozen=True)
class Score:
    """How well one trigger's firings anticipate one rule's true events.

    Attributes
    ----------
    precision, recall
        Hits / firings and matched events / events (NaN if the denominator is 0).
    n_fires, n_events, n_hits, n_false
        Firings, true events, firings matched to an event, firings not matched.
    lead_ms : (n_hits,)
        Event time minus firing time (ms) of each hit, in firing order;
        positive means the firing came first.
    median_lead_ms, mean_lead_ms
        Of ``lead_ms`` (NaN with no hits).
    false_per_min
        False alarms per minute of recording (NaN if no duration was given).
    matches : (n_hits, 2) int64
        ``(firing frame, event frame)`` of each hit.
    """

    precision: float
    recall: float
    n_fires: int
    n_events: int
    n_hits: int
    n_false: int
    lead_ms: Array
    median_lead_ms: float
    mean_lead_ms: float
    false_per_min: float
    matches: NDArray[np.int64]


def score_firings(fire_frames: Sequence[int] | NDArray[np.int64], event_frames: Sequence[int] | NDArray[np.int64],
                  fps: float, window_ms: float, tolerance_ms: float, *, duration_s: float | None = None,
                  latency_ms: float = 0.0) -> Score:
    """Match firings to true events (see the module docstring).

    Parameters
    ----------
    fire_frames, event_frames
        Frame indices of the firings and of the true events.
    fps
        Frame rate (Hz) of those indices.
    window_ms
        How long after a firing an event still counts as the one it
        anticipated (ms, >= 0).
    tolerance_ms
        How long before a firing an event may have happened and still
        count (a late firing; ms, >= 0).
    duration_s
        Length of the recording, for ``false_per_min``.
    latency_ms
        Delay between a firing and its effect (camera, tracking, link); a
        firing is taken as happening this much later. Default 0.

    Returns
    -------
    Score
    """
    if not (window_ms >= 0 and tolerance_ms >= 0):
        raise ValueError(f"window_ms and tolerance_ms must be >= 0, found {window_ms!r}, {tolerance_ms!r}")
    fires = np.sort(np.asarray(fire_frames, dtype=np.int64))
    events = np.sort(np.asarray(event_frames, dtype=np.int64))
    fire_t = fires / fps + latency_ms / 1000.0
    event_t = events / fps
    window_s, tolerance_s = window_ms / 1000.0, tolerance_ms / 1000.0
    pairs: list[tuple[int, int]] = []
    p = 0
    for k, tf in enumerate(fire_t):       # a loop over firings, not frames
        # events before this firing's interval are out of reach of every later firing too
        while p < len(events) and event_t[p] < tf - tolerance_s - _EPS_S:
            p += 1
        if p < len(events) and event_t[p] <= tf + window_s + _EPS_S:
            pairs.append((k, p))
            p += 1
    fi = np.array([a for a, _ in pairs], dtype=np.int64)
    ei = np.array([b for _, b in pairs], dtype=np.int64)
    lead = (event_t[ei] - fire_t[fi]) * 1000.0
    n_hits, n_fires, n_events = len(pairs), len(fires), len(events)
    minutes = duration_s / 60.0 if duration_s is not None else math.nan
    return Score(
        precision=n_hits / n_fires if n_fires else math.nan,
        recall=n_hits / n_events if n_events else math.nan,
        n_fires=n_fires,
        n_events=n_events,
        n_hits=n_hits,
        n_false=n_fires - n_hits,
        lead_ms=lead,
        median_lead_ms=float(np.median(lead)) if n_hits else math.nan,
        mean_lead_ms=float(np.mean(lead)) if n_hits else math.nan,
        false_per_min=(n_fires - n_hits) / minutes if minutes > 0 else math.nan,
        matches=np.stack([fires[fi], events[ei]], axis=1) if n_hits else np.zeros((0, 2), dtype=np.int64),
    )


def rule_events(rules: Sequence[RuleSpec | BoundRule], skeleton: Skeleton, observed: Array, fps: float, *,
                individuals: Sequence[str] | None = None) -> dict[str, NDArray[np.int64]]:
    """The true events of each rule: onsets of its condition on the observed poses.

    Parameters
    ----------
    rules
        Rule specs or bound rules; their lead and refractory period are
        ignored, their hysteresis and ``min_frames`` kept.
    skeleton, fps, individuals
        As for :func:`labpipe.live.rules.evaluate_offline`.
    observed : (T, I, J, D)
        Observed poses, session units, NaN = missing.

    Returns
    -------
    dict
        ``{rule name: event frames}``.
    """
    bound = bind_rules([at_lead_zero(r) for r in rules], skeleton, individuals)
    obs = np.asarray(observed, dtype=np.float64)
    times = np.arange(obs.shape[0]) / fps
    out = {}
    for rule in bound:
        on, clear = rule_flags(rule, obs, None, None, fps)
        out[rule.name] = fire_frames(on, clear, rule.min_frames, 0.0, times)
    return out


def kalman_forecast(observed: Array, fps: float, lead_s: float, *, window: int = KALMAN_WINDOW,
                    process_noise: float = KALMAN_PROCESS_NOISE, measurement_noise: float = KALMAN_MEASUREMENT_NOISE,
                    batch: int = 4096) -> tuple[Array, Array]:
    """Constant-acceleration Kalman extrapolation of every coordinate, for every frame.

    For frame ``t`` the filter (:class:`labpipe.models.baselines.KalmanCA`,
    one independent filter per coordinate, time step one frame) reads the
    ``window`` observed frames ``t - window + 1 .. t`` and extrapolates
    ``H = ceil(lead_s * fps)`` frames.

    Parameters
    ----------
    observed : (T, I, J, D)
        Observed poses, session units.
    fps
        Frame rate (Hz).
    lead_s
        How far ahead the forecast must reach (s).
    window
        Observed frames per filter run (default 5: 0.2 s at 25 fps).
    process_noise, measurement_noise
        The filter's ``q`` ((units / frame^3)^2 * frame) and ``r`` (units^2),
        in session units. The defaults (window 5, q 0.01, r 100) were the
        best of a small grid (windows 5, 10, 20; q 1e-4 .. 0.1; r 10 .. 1000)
        on Lie-X mouse S1, a training subject, for the head 200 ms ahead;
        they suit mm-scale tracking at 25 fps. Retune for other data.
    batch
        Windows per filter call (bounds memory).

    Returns
    -------
    forecast : (T, H, I, J, D)
        NaN for the first ``window - 1`` frames and wherever the window
        holds a missing coordinate (the filter is a fixed linear map of
        the window, so a NaN reaches every output of its coordinate).
    horizon_s : (H,)
        ``(1 .. H) / fps``.
    """
    obs = np.asarray(observed, dtype=np.float64)
    if obs.ndim != 4:
        raise LabpipeError(f"observed poses must be (T, I, J, D), found shape {obs.shape}")
    if window < 1:
        raise ValueError(f"window must be >= 1, found {window}")
    n_frames = obs.shape[0]
    horizon = max(1, math.ceil(lead_s * fps - 1e-9))
    flat = obs.reshape(n_frames, -1)
    out = np.full((n_frames, horizon, flat.shape[1]), np.nan)
    if n_frames >= window:
        model = KalmanCA(flat.shape[1], process_noise=process_noise, measurement_noise=measurement_noise)
        view = np.lib.stride_tricks.sliding_window_view(flat, window, axis=0)   # (N, F, window), no copy
        with torch.no_grad():
            for lo in range(0, len(view), batch):
                x = torch.from_numpy(np.ascontiguousarray(view[lo:lo + batch].transpose(0, 2, 1)))
                out[window - 1 + lo: window - 1 + lo + len(x)] = model(x, horizon).numpy()
    return out.reshape(n_frames, horizon, *obs.shape[1:]), np.arange(1, horizon + 1) / fps


def align_prediction(positions: Array, frame_index: NDArray[np.int64], horizon_s: Array,
                     n_frames: int) -> tuple[Array, Array]:
    """Per-frame forecast array from :func:`labpipe.predict.predict_session`'s rows.

    Parameters
    ----------
    positions : (N, H, I, J, D)
        ``Prediction.positions``.
    frame_index : (N,)
        ``Prediction.frame_index``: the last observed frame of each row
        (must be frames of the session: the prediction's fps must be the
        session's).
    horizon_s : (H,)
        ``Prediction.horizon_s``.
    n_frames
        Frames of the session.

    Returns
    -------
    forecast : (T, H, I, J, D)
        Row ``t`` is the forecast made at frame ``t``; NaN where none was.
    horizon_s : (H,)
    """
    pos = np.asarray(positions, dtype=np.float64)
    idx = np.asarray(frame_index, dtype=np.int64)
    if pos.ndim != 5 or len(idx) != len(pos):
        raise LabpipeError(f"positions must be (N, H, I, J, D) with one frame index per row, found {pos.shape} "
                           f"and {idx.shape}")
    if len(idx) and (idx.min() < 0 or idx.max() >= n_frames):
        raise LabpipeError(f"prediction rows refer to frames {idx.min()}..{idx.max()}, the session has {n_frames}")
    out = np.full((n_frames, *pos.shape[1:]), np.nan)
    out[idx] = pos
    return out, np.asarray(horizon_s, dtype=np.float64)


@dataclass(frozen=True)
class TriggerRow:
    """One line of :func:`compare_triggers`: one rule, one way of triggering it.

    Attributes
    ----------
    rule
        The rule's name.
    trigger
        ``"observed"`` (lead 0, the pose just seen), ``"kalman"`` (the
        Kalman extrapolation at the rule's lead), or a forecaster's name.
    lead_ms
        How far ahead this trigger looked.
    window_ms, tolerance_ms
        The matching interval used (the same for every trigger of a rule).
    score
        The result.
    """

    rule: str
    trigger: str
    lead_ms: float
    window_ms: float
    tolerance_ms: float
    score: Score


def compare_triggers(rules: Sequence[RuleSpec | BoundRule], skeleton: Skeleton, observed: Array,
                     forecasts: Mapping[str, tuple[Array, Array]], fps: float, *,
                     individuals: Sequence[str] | None = None, window_ms: float | None = None,
                     tolerance_ms: float | None = None, latency_ms: float = 0.0, kalman: bool = True,
                     kalman_window: int = KALMAN_WINDOW, kalman_process_noise: float = KALMAN_PROCESS_NOISE,
                     kalman_measurement_noise: float = KALMAN_MEASUREMENT_NOISE) -> list[TriggerRow]:
    """Score each rule on each forecaster, on the observed pose and on a Kalman extrapolation.

    Parameters
    ----------
    rules
        The rules (their ``lead_ms`` is the lead of the forecast triggers).
    skeleton, fps, individuals
        As for :func:`labpipe.live.rules.evaluate_offline`.
    observed : (T, I, J, D)
        Observed poses: both the input of the lead-0 trigger and the ground truth.
    forecasts
        ``{name: (forecast (T, H, I, J, D), horizon_s (H,))}``, e.g. the
        HMR bundle's predictions through :func:`align_prediction`.
    window_ms, tolerance_ms
        Matching interval; defaults per rule: ``window = 2 lead + 1 frame``
        (a forecast trigger may be early by up to its lead again),
        ``tolerance = 1 frame``.
    latency_ms
        Delay added to every firing (see :func:`score_firings`).
    kalman
        Include the Kalman row (:func:`kalman_forecast` with
        ``kalman_window``, ``kalman_process_noise``, ``kalman_measurement_noise``).

    Returns
    -------
    list of TriggerRow
        Per rule: one row per forecaster, then ``kalman``, then
        ``observed``; a rule with ``lead_ms = 0`` gets only the
        ``observed`` row (the others would be the same rule).
    """
    obs = np.asarray(observed, dtype=np.float64)
    bound = bind_rules(rules, skeleton, individuals)
    events = rule_events(bound, skeleton, obs, fps, individuals=individuals)
    duration_s = obs.shape[0] / fps
    frame_ms = 1000.0 / fps
    max_lead = max((r.lead_s for r in bound), default=0.0)
    kf = kalman_forecast(obs, fps, max_lead, window=kalman_window, process_noise=kalman_process_noise,
                         measurement_noise=kalman_measurement_noise) if kalman and max_lead > 0 else None
    rows: list[TriggerRow] = []
    for rule in bound:
        lead = rule.spec.lead_ms
        win = window_ms if window_ms is not None else 2 * lead + frame_ms
        tol = tolerance_ms if tolerance_ms is not None else frame_ms
        triggers: list[tuple[str, float, dict]] = []
        if lead > 0:
            for name, (fc, h) in forecasts.items():
                triggers.append((name, lead, evaluate_offline([rule], skeleton, fps, obs, fc, h)))
            if kf is not None:
                triggers.append(("kalman", lead, evaluate_offline([rule], skeleton, fps, obs, *kf)))
        observed_rule = bind_rules([at_lead_zero(rule)], skeleton, individuals)
        triggers.append(("observed", 0.0, evaluate_offline(observed_rule, skeleton, fps, obs)))
        for name, trigger_lead, fires in triggers:
            score = score_firings(fires[rule.name], events[rule.name], fps, win, tol, duration_s=duration_s,
                                  latency_ms=latency_ms)
            rows.append(TriggerRow(rule.name, name, trigger_lead, win, tol, score))
    return rows


def _fmt(x: float, digits: int = 2) -> str:
    return "—" if not math.isfinite(x) else f"{x:.{digits}f}"


def format_table(rows: Sequence[TriggerRow]) -> str:
    """The rows as a markdown table (one line per row, a header and a rule line)."""
    header = ("| rule | trigger | looks ahead (ms) | firings | events | hits | precision | recall "
              "| median lead (ms) | false / min |")
    lines = [header, "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        s = r.score
        lines.append(f"| {r.rule} | {r.trigger} | {r.lead_ms:g} | {s.n_fires} | {s.n_events} | {s.n_hits} "
                     f"| {_fmt(s.precision)} | {_fmt(s.recall)} | {_fmt(s.median_lead_ms, 0)} "
                     f"| {_fmt(s.false_per_min)} |")
    return "\n".join(lines) + "\n"
