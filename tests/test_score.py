"""Scoring trigger rules: matching firings to true events, the Kalman helper, the comparison table."""

from __future__ import annotations

import math

import numpy as np
import pytest
from conftest import shared_file

from labpipe.errors import LabpipeError
from labpipe.live.rules import (
    PolygonRegion,
    RegionCondition,
    RuleSpec,
    SpeedCondition,
    evaluate_offline,
)
from labpipe.live.score import (
    align_prediction,
    compare_triggers,
    format_table,
    kalman_forecast,
    rule_events,
    score_firings,
)
from labpipe.skeleton import Joint, Skeleton

FPS = 25.0
SK = Skeleton(name="pair", joints=(Joint("a", None), Joint("b", "a")), units="mm", fps=FPS)


# ------------------------------------------------------------- matching
def test_precision_recall_and_lead_exact():
    # window 200 ms = 5 frames, tolerance 80 ms = 2 frames
    fires = [10, 30, 31, 50, 90]
    events = [14, 33, 49, 70]
    s = score_firings(fires, events, FPS, window_ms=200, tolerance_ms=80, duration_s=60.0)
    # 10 -> 14 (+4 frames); 30 -> 33 (+3); 31: 33 taken, nothing else in [29, 36]: false;
    # 50 -> 49 (-1, a late firing within tolerance); 90: false; event 70 missed
    assert s.matches.tolist() == [[10, 14], [30, 33], [50, 49]]
    assert (s.n_fires, s.n_events, s.n_hits, s.n_false) == (5, 4, 3, 2)
    assert s.precision == pytest.approx(3 / 5) and s.recall == pytest.approx(3 / 4)
    assert s.lead_ms.tolist() == pytest.approx([160.0, 120.0, -40.0])
    assert s.median_lead_ms == pytest.approx(120.0) and s.mean_lead_ms == pytest.approx(80.0)
    assert s.false_per_min == pytest.approx(2.0)


def test_each_event_is_matched_once_by_the_earliest_firing():
    s = score_firings([0, 1, 2], [3], FPS, window_ms=200, tolerance_ms=0)
    assert s.matches.tolist() == [[0, 3]] and s.n_false == 2
    # the earliest firing takes the earliest event it can reach, leaving the later one for the next firing
    s = score_firings([0, 2], [3, 6], FPS, window_ms=200, tolerance_ms=0)
    assert s.matches.tolist() == [[0, 3], [2, 6]]


def test_interval_edges_are_inclusive():
    s = score_firings([10, 20], [15, 18], FPS, window_ms=200, tolerance_ms=80)   # 15 = 10 + 5; 18 = 20 - 2
    assert s.n_hits == 2
    s = score_firings([10, 20], [16, 17], FPS, window_ms=200, tolerance_ms=80)   # 16 = 10 + 6; 17 = 20 - 3
    assert s.n_hits == 0


def test_latency_shifts_firings_later():
    s = score_firings([10], [12], FPS, window_ms=100, tolerance_ms=0, latency_ms=40)
    assert s.lead_ms.tolist() == pytest.approx([40.0])
    s = score_firings([10], [12], FPS, window_ms=100, tolerance_ms=0, latency_ms=120)
    assert s.n_hits == 0


def test_empty_inputs_give_nan_not_errors():
    s = score_firings([], [], FPS, 100, 40)
    assert math.isnan(s.precision) and math.isnan(s.recall) and math.isnan(s.median_lead_ms)
    assert math.isnan(s.false_per_min) and s.matches.shape == (0, 2)
    s = score_firings([], [3], FPS, 100, 40, duration_s=30)
    assert s.recall == 0 and math.isnan(s.precision) and s.false_per_min == 0
    with pytest.raises(ValueError):
        score_firings([1], [1], FPS, -1, 0)


# ------------------------------------------------------------ ground truth
STRIP = PolygonRegion("strip", [[10.0, -5.0], [20.0, -5.0], [20.0, 5.0], [10.0, 5.0]])   # x in (10, 20)


def oscillation(t: int = 500, period: int = 50) -> np.ndarray:
    """(T, 1, 2, 3): joint a swings along x between 0 and 30 mm; b trails 5 mm behind."""
    x = 15.0 - 15.0 * np.cos(2 * np.pi * np.arange(t) / period)
    obs = np.zeros((t, 1, 2, 3))
    obs[:, 0, 0, 0] = x
    obs[:, 0, 1, 0] = x - 5.0
    return obs


def test_rule_events_are_observed_onsets_without_refractory():
    obs = oscillation()
    r = RuleSpec("enter", RegionCondition(STRIP, "a", hysteresis=1.0), channel=1, pulse_ms=10, lead_ms=200,
                 refractory_ms=10_000)
    events = rule_events([r], SK, obs, FPS)["enter"]
    # the joint enters the strip twice per swing (on the way up and on the way down)
    assert len(events) == 2 * 500 // 50
    x = obs[:, 0, 0, 0]
    assert np.all((x[events] > 10) & (x[events] < 20))
    assert np.all((x[events - 1] <= 10) | (x[events - 1] >= 20))


# ----------------------------------------------------------------- Kalman
def test_kalman_forecast_shape_nan_rows_and_sanity():
    t = 60
    obs = np.zeros((t, 1, 2, 3))
    obs[:, 0, 0, 0] = 3.0                         # still
    obs[:, 0, 1, 0] = 2.0 * np.arange(t)          # 2 mm per frame
    obs[30, 0, 0, 1] = np.nan
    fc, h = kalman_forecast(obs, FPS, 0.2, window=8, process_noise=0.01, measurement_noise=1.0)
    assert fc.shape == (t, 5, 1, 2, 3) and h.tolist() == pytest.approx([0.04, 0.08, 0.12, 0.16, 0.2])
    assert np.isnan(fc[:7]).all() and np.isfinite(fc[7, :, 0, 0]).all()
    # a missing coordinate spoils only the windows that hold it, and only that coordinate
    assert np.isnan(fc[30:38, :, 0, 0, 1]).all() and np.isfinite(fc[38, :, 0, 0, 1]).all()
    assert np.isfinite(fc[30:38, :, 0, 0, 0]).all()
    np.testing.assert_allclose(fc[7:, :, 0, 0, 0], 3.0, atol=1e-9)            # still stays still
    # steady motion: a short window beats standing still; a long one has locked on
    future = obs[20:25, 0, 1, 0]
    error = np.abs(fc[19, :, 0, 1, 0] - future)
    assert np.all(error < 0.4 * np.abs(future - obs[19, 0, 1, 0]))
    long, _ = kalman_forecast(obs, FPS, 0.2, window=30, process_noise=0.01, measurement_noise=1.0)
    assert np.abs(long[40, :, 0, 1, 0] - obs[41:46, 0, 1, 0]).max() < 0.05


def test_align_prediction():
    pos = np.arange(2 * 3 * 1 * 2 * 3, dtype=float).reshape(2, 3, 1, 2, 3)
    fc, _ = align_prediction(pos, np.array([4, 5]), np.array([0.04, 0.08, 0.12]), 8)
    assert fc.shape == (8, 3, 1, 2, 3) and np.isnan(fc[:4]).all() and np.isnan(fc[6:]).all()
    np.testing.assert_array_equal(fc[4:6], pos)
    with pytest.raises(LabpipeError, match="the session has 5"):
        align_prediction(pos, np.array([4, 5]), np.array([0.04, 0.08, 0.12]), 5)


# ----------------------------------------------------------- comparison
def perfect_forecast(obs: np.ndarray, horizon: int) -> tuple[np.ndarray, np.ndarray]:
    """The true future as the forecast (NaN past the end)."""
    t = len(obs)
    fc = np.full((t, horizon, *obs.shape[1:]), np.nan)
    for k in range(1, horizon + 1):
        fc[: t - k, k - 1] = obs[k:]
    return fc, np.arange(1, horizon + 1) / FPS


def test_compare_triggers_perfect_forecaster_gains_its_lead():
    obs = oscillation()
    rules = [
        RuleSpec("enter", RegionCondition(STRIP, "a", hysteresis=1.0), channel=1, pulse_ms=10, lead_ms=200),
        # peak speed 47 mm/s
        RuleSpec("fast", SpeedCondition("b", above=30.0, hysteresis=10.0), channel=2, pulse_ms=10, lead_ms=120,
                 rule_id=1, min_frames=2),
        RuleSpec("now", SpeedCondition("b", above=30.0), channel=2, pulse_ms=10, rule_id=2),
    ]
    rows = compare_triggers(rules, SK, obs, {"oracle": perfect_forecast(obs, 10)}, FPS)
    got = {(r.rule, r.trigger): r for r in rows}
    assert [(r.rule, r.trigger) for r in rows] == [
        ("enter", "oracle"), ("enter", "kalman"), ("enter", "observed"),
        ("fast", "oracle"), ("fast", "kalman"), ("fast", "observed"),
        ("now", "observed"),
    ]
    oracle = got["enter", "oracle"].score
    # the future itself: every event anticipated by exactly the lead, no false alarm (the
    # last 200 ms have no forecast, so an event there can be missed)
    assert oracle.precision == 1.0 and oracle.n_hits >= oracle.n_events - 1
    assert np.all(oracle.lead_ms == pytest.approx(200.0))
    observed = got["enter", "observed"].score
    assert observed.precision == 1.0 and observed.recall == 1.0 and observed.median_lead_ms == 0.0
    # the forecast speed is a centred difference, the observed one a backward difference:
    # their onsets differ by up to a frame
    fast = got["fast", "oracle"].score
    assert fast.n_events > 10 and fast.precision == 1.0
    assert 80.0 <= fast.median_lead_ms <= 160.0
    assert got["enter", "kalman"].lead_ms == 200.0 and got["enter", "observed"].lead_ms == 0.0
    assert got["enter", "oracle"].window_ms == pytest.approx(440.0)     # 2 x 200 + one frame
    table = format_table(rows)
    lines = table.strip().splitlines()
    assert len(lines) == 2 + len(rows) and lines[0].startswith("| rule | trigger |")
    assert "| enter | oracle | 200 |" in table


def test_the_oracle_firings_are_the_observed_ones_shifted_by_the_lead():
    obs = oscillation()
    r = RuleSpec("enter", RegionCondition(STRIP, "a", hysteresis=1.0), channel=1, pulse_ms=10, lead_ms=200)
    fires = evaluate_offline([r], SK, FPS, obs, *perfect_forecast(obs, 5))["enter"]
    events = rule_events([r], SK, obs, FPS)["enter"]
    np.testing.assert_array_equal(fires, events[events >= 5] - 5)


def test_mouse_example_rig_on_s2_has_events():
    """The Lie-X mouse example's west-wall rule finds the 7 visits documented in docs/rigs.md."""
    from pathlib import Path

    from labpipe.io import liex
    from labpipe.rig import load_rig

    session = liex.read(shared_file("liex/mouse/S2.txt"))
    rig = load_rig(Path(__file__).resolve().parents[1] / "rigs" / "examples" / "mouse_region.toml")
    events = rule_events(rig.bind(session.skeleton, units=session.units), session.skeleton, session.keypoints,
                         session.fps)
    assert events["head_at_west_wall"].tolist() == [61, 210, 235, 487, 562, 754, 943]
    assert len(events["rearing"]) == 14
