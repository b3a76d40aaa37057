"""The live loop: pose in, forecast, rules, commands out, every step logged.

Per received pose (:class:`labpipe.live.sources.Frame`)::

    forecaster.push(pose)                    features of this frame, once
    forecast = forecaster.forecast()         (H, I, J, D) or None
    firings  = rules.step(frame, t, pose, forecast, horizon_s)
    link.send_trigger(...) per firing        queued: never blocks
    link.send_pose(...)                      optional: the pose at the lead
    link.wait_sent(...)                      the writer writes them now
    forecaster.prepare()                     work ahead for the next frame
    log.frame(...)                           list append: never blocks

The serial writer runs in its own thread (:mod:`labpipe.live.serial_link`)
and stamps the moment the bytes left; the latency a lab cares about, pose
received -> serial bytes written, is that stamp minus the frame's receive
stamp (both ``perf_counter_ns``), and :func:`labpipe.live.eventlog.serial_latency_ms`
computes it from the log.

Work ahead. Once a frame's messages are written (the loop waits for the
writer thread, at most a quarter of a frame period or 2.5 ms), the
forecaster may do now what the next forecast needs and the next pose does
not change (HMR's encoder: :meth:`labpipe.live.predictor.ModelForecaster.prepare`),
so that the next pose meets only the decoder. That time is off the
latency path but not free: it counts towards the overrun check below.

Frames are never skipped. If a frame's work, including the work ahead, is
not finished when the next frame is due (paced replay) the frame is marked
as an *overrun* and the
next one simply starts late; overruns are counted and logged. Frames that a
tracker never sent (a jump in its frame counter) are fed to the forecaster
as missing poses, so its window stays aligned in time, and logged as input
problems.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from typing import Any, Iterable, Protocol

import numpy as np
from numpy.typing import NDArray

from labpipe.live.eventlog import EventLog
from labpipe.live.predictor import LiveForecaster
from labpipe.live.sources import Frame

__all__ = ["LoopStats", "run_loop", "pose_at_lead"]


class _Rules(Protocol):
    def step(self, frame: int, t_s: float, observed: NDArray[np.float64], forecast: NDArray[np.float64] | None,
             horizon_s: NDArray[np.float64] | None) -> list[Any]: ...


class _Link(Protocol):
    def send_trigger(self, **kwargs: Any) -> int: ...

    def send_pose(self, positions: NDArray[np.float64], frame: int = -1) -> int: ...

    def wait_sent(self, timeout_s: float) -> bool: ...


@dataclass
class LoopStats:
    """What one run did (also written to the log's ``summary`` attribute)."""

    frames: int = 0
    forecasts: int = 0
    firings: int = 0
    overruns: int = 0
    dropped_input_frames: int = 0
    processing_ms: list[float] = field(default_factory=list)

    def summary(self) -> dict[str, Any]:
        p = np.asarray(self.processing_ms)
        return {
            "frames": self.frames,
            "forecasts": self.forecasts,
            "firings": self.firings,
            "overruns": self.overruns,
            "dropped_input_frames": self.dropped_input_frames,
            "processing_p50_ms": float(np.percentile(p, 50)) if len(p) else None,
            "processing_p99_ms": float(np.percentile(p, 99)) if len(p) else None,
        }


def pose_at_lead(forecast: NDArray[np.float64], horizon_s: NDArray[np.float64], lead_s: float) -> NDArray[np.float64]:
    """The forecast pose ``lead_s`` after the newest frame, linear between horizons, ``(I, J, D)``."""
    if lead_s <= horizon_s[0]:
        return forecast[0]
    k = int(np.searchsorted(horizon_s, lead_s))
    if k >= len(horizon_s):
        return forecast[-1]
    a = (lead_s - horizon_s[k - 1]) / (horizon_s[k] - horizon_s[k - 1])
    return (1.0 - a) * forecast[k - 1] + a * forecast[k]


def run_loop(
    frames: Iterable[Frame],
    forecaster: LiveForecaster,
    rules: _Rules,
    link: _Link | None,
    log: EventLog,
    period_ns: int = 0,
    pose_lead_s: float | None = None,
    pose_joints: list[int] | None = None,
    stop: threading.Event | None = None,
    max_frames: int | None = None,
    frame_clock_hz: float | None = None,
) -> LoopStats:
    """Run the loop over ``frames`` until the source ends, ``stop`` is set, or ``max_frames``.

    Parameters
    ----------
    frames
        A source (:mod:`labpipe.live.sources`).
    forecaster, rules, link, log
        The parts (module docstring); ``link`` None sends nothing.
    period_ns
        Frame period of a paced source (0: unpaced); a frame still being
        processed ``period_ns`` after it was due is an overrun.
    pose_lead_s
        If set, also send the forecast pose this far ahead every frame (a
        POSE message), for controllers that act on poses themselves.
    pose_joints
        Joints (indices) that POSE message carries, default all; a message
        holds at most 61 numbers (:mod:`labpipe.live.protocol`).
    frame_clock_hz
        The rules' clock (refractory periods): ``None`` takes each pose's
        receive time, right for a live stream; a rate takes frame
        ``index / frame_clock_hz`` seconds, the recording's own time, right
        for a replay at any speed (a fast rehearsal then fires as the real
        recording would).
    """
    stats = LoopStats()
    nan_pose: NDArray[np.float64] | None = None
    last_index: int | None = None
    horizon_s = forecaster.horizon_s
    for fr in frames:
        if stop is not None and stop.is_set():
            break
        if nan_pose is None:
            nan_pose = np.full_like(fr.pose, np.nan)
        gap = 0 if last_index is None else max(0, fr.index - last_index - 1)
        last_index = fr.index
        stats.dropped_input_frames += gap
        if gap > 256:  # longer than any model window: start afresh
            forecaster.reset()
        for _ in range(gap if gap <= 256 else 0):  # keep the forecaster's window aligned in time
            forecaster.push(nan_pose)
        forecaster.push(fr.pose)
        forecast = forecaster.forecast()
        t_forecast = time.perf_counter_ns()
        t_s = fr.t_recv_ns / 1e9 if frame_clock_hz is None else fr.index / frame_clock_hz
        firings = rules.step(fr.index, t_s, fr.pose, forecast, horizon_s if forecast is not None else None)
        for fi in firings:
            seq = -1
            if link is not None:
                seq = link.send_trigger(rule_id=fi.rule_id, channel=fi.channel, action=fi.action,
                                        pulse_ms=fi.pulse_ms, lead_ms=fi.lead_ms, frame=fr.index)
            log.firing(fr.index, time.perf_counter_ns(), fi.rule_id, fi.lead_ms, fi.channel, fi.action,
                       fi.pulse_ms, seq)
        sent = bool(firings)
        if link is not None and pose_lead_s is not None and forecast is not None:
            pose = pose_at_lead(forecast, horizon_s, pose_lead_s)[0]
            link.send_pose(pose if pose_joints is None else pose[pose_joints], frame=fr.index)
            sent = True
        t_done = time.perf_counter_ns()
        if link is not None and sent:
            link.wait_sent(min(period_ns / 4e9, 0.0025) if period_ns else 0.0025)
        forecaster.prepare()
        t_ready = time.perf_counter_ns()
        overrun = bool(period_ns) and t_ready > fr.due_ns + period_ns
        log.frame(fr.index, fr.t_recv_ns, t_forecast, t_done, t_ready, forecast is not None, overrun, len(firings))
        stats.frames += 1
        stats.forecasts += forecast is not None
        stats.firings += len(firings)
        stats.overruns += overrun
        stats.processing_ms.append((t_done - fr.t_recv_ns) / 1e6)
        if max_frames is not None and stats.frames >= max_frames:
            break
    return stats

