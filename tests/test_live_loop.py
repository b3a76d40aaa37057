"""The live loop's timing rules: work ahead counts towards overruns, the writer goes first, replay clocks."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from labpipe.live.eventlog import EventLog, read_event_log
from labpipe.live.loop import run_loop
from labpipe.live.sources import ReplaySource
from labpipe.session import Session
from labpipe.skeleton import load_skeleton


class _Forecaster:
    """Forecasts the pose itself; ``prepare`` takes ``ahead_s`` (a stand-in for HMR's encoder)."""

    name = "stub"
    horizon_s = np.array([0.04])

    def __init__(self, ahead_s: float) -> None:
        self.ahead_s = ahead_s
        self.calls: list[str] = []
        self.last = None

    def push(self, pose):
        self.calls.append("push")
        self.last = pose

    def forecast(self):
        self.calls.append("forecast")
        return self.last[None]

    def prepare(self):
        self.calls.append("prepare")
        time.sleep(self.ahead_s)

    def reset(self):
        pass


class _Rules:
    def __init__(self) -> None:
        self.times: list[float] = []

    def step(self, frame, t_s, observed, forecast, horizon_s):
        self.times.append(t_s)
        return []


class _Link:
    """Records the order of sends and waits."""

    def __init__(self, log: list[str]) -> None:
        self.log = log

    def send_trigger(self, **kwargs):
        return 0

    def send_pose(self, positions, frame=-1):
        self.log.append("send")
        return 0

    def wait_sent(self, timeout_s):
        self.log.append("wait")
        return True


def _session(n: int) -> Session:
    sk = load_skeleton("liex-mouse")
    kp = np.random.default_rng(0).normal(size=(n, 1, sk.n_joints, 3))
    return Session(keypoints=kp, skeleton=sk, fps=25.0, units="mm")


def _run(tmp_path: Path, ahead_s: float, rate_hz: float, name: str, **kw):
    fc, rules = _Forecaster(ahead_s), _Rules()
    log = EventLog(tmp_path / f"{name}.h5")
    order: list[str] = []
    link = _Link(order)
    stats = run_loop(ReplaySource(_session(20), rate_hz), fc, rules, link, log,
                     period_ns=int(1e9 / rate_hz), pose_lead_s=0.04, **kw)
    log.close()
    return stats, read_event_log(tmp_path / f"{name}.h5")["frames"], fc, rules, order


def test_work_ahead_runs_after_the_writer_and_counts_towards_overruns(tmp_path):
    _, frames, fc, _, order = _run(tmp_path, 0.0, 200.0, "quick")
    assert (frames["t_ready_ns"] >= frames["t_done_ns"]).all()
    assert fc.calls[:3] == ["push", "forecast", "prepare"] and order[:2] == ["send", "wait"]
    # work ahead longer than the 5 ms period makes every frame an overrun, although the forecast itself is
    # instant (deterministic: the sleep alone outlasts the period)
    stats, frames, _, _, _ = _run(tmp_path, 0.008, 200.0, "slow")
    assert stats.overruns == 20 and frames["overrun"].all()
    assert ((frames["t_ready_ns"] - frames["t_done_ns"]) >= 8e6).all()


def test_replay_clock_is_the_recordings(tmp_path):
    _, _, _, rules, _ = _run(tmp_path, 0.0, 200.0, "clock", frame_clock_hz=25.0)
    np.testing.assert_allclose(rules.times, np.arange(20) / 25.0)  # 40 ms per frame although replayed at 5 ms
    _, _, _, rules, _ = _run(tmp_path, 0.0, 200.0, "wall")
    assert np.diff(rules.times).max() < 0.03  # receive times: 5 ms apart
