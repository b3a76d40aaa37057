"""Trigger rules: conditions, lead interpolation, the state machine, streaming == offline."""

from __future__ import annotations

import math

import numpy as np
import pytest

from labpipe.errors import InputError, LabpipeError
from labpipe.live.rules import (
    AllOf,
    AngleCondition,
    AnyOf,
    BoxRegion,
    CircleRegion,
    PolygonRegion,
    RegionCondition,
    RuleEngine,
    RuleSpec,
    SpeedCondition,
    SphereRegion,
    bind_rules,
    evaluate_offline,
    fire_frames,
    onset_frames,
    rule_flags,
)
from labpipe.skeleton import Joint, Skeleton

FPS = 25.0


def chain(n: int = 4, name: str = "chain4") -> Skeleton:
    joints = [Joint("j0", None)] + [Joint(f"j{k}", f"j{k - 1}") for k in range(1, n)]
    return Skeleton(name=name, joints=tuple(joints), units="mm", fps=FPS)


SK = chain()
SQUARE = PolygonRegion("square", [[0.0, 0.0], [10.0, 0.0], [10.0, 10.0], [0.0, 10.0]])


def rule(cond, name="r", **kw) -> RuleSpec:
    kw.setdefault("channel", 1)
    kw.setdefault("pulse_ms", 10)
    return RuleSpec(name, cond, **kw)


def poses_at(points: np.ndarray, joint: int = 0, n_joints: int = 4) -> np.ndarray:
    """(T, 1, J, 3) with ``joint`` at ``points`` (T, 3) and the others at 1000 (far away)."""
    t = len(points)
    out = np.full((t, 1, n_joints, 3), 1000.0)
    out[:, 0, joint] = points
    return out


def flags(r: RuleSpec, observed, forecast=None, horizon_s=None, skeleton=SK):
    (bound,) = bind_rules([r], skeleton)
    on, clear = rule_flags(bound, np.asarray(observed, float), forecast, horizon_s, FPS)
    return on.tolist(), clear.tolist()


# ------------------------------------------------------------- regions
def test_polygon_inside_concave_and_distance():
    # an L shape: the notch (7, 7) is outside although it is inside the bounding box
    ell = PolygonRegion("L", [[0, 0], [10, 0], [10, 5], [5, 5], [5, 10], [0, 10]])
    pts = np.array([[2.0, 2.0], [7.0, 7.0], [7.0, 2.0], [2.0, 8.0], [11.0, 2.0], [np.nan, 1.0]])
    assert ell.inside(pts).tolist() == [True, False, True, True, False, False]
    d = ell.distance(pts)
    assert d[:5] == pytest.approx([2.0, 2.0, 2.0, 2.0, 1.0])
    assert np.isnan(d[5])
    # one point at a time gives the same answers (the live path)
    assert [bool(ell.inside(p)) for p in pts] == ell.inside(pts).tolist()


def test_circle_sphere_box():
    c = CircleRegion("c", [0.0, 0.0], 5.0, axes="xz")
    assert c.inside(np.array([[3.0, 3.9], [3.0, 4.1]])).tolist() == [True, False]
    s = SphereRegion("s", [0.0, 0.0, 0.0], 2.0)
    assert s.inside(np.array([[1.0, 1.0, 1.0], [1.5, 1.5, 0.0]])).tolist() == [True, False]
    assert s.distance(np.array([[3.0, 0.0, 0.0]])) == pytest.approx([1.0])
    b = BoxRegion("b", [0, 0, 0], [1, 2, 3])
    pts = np.array([[0.5, 1.0, 1.0], [0.5, 1.0, 4.0], [2.0, 3.0, 3.0], [0.9, 1.0, 1.5]])
    assert b.inside(pts).tolist() == [True, False, False, True]
    assert b.distance(pts) == pytest.approx([0.5, 1.0, math.sqrt(2), 0.1])


@pytest.mark.parametrize("make, message", [
    (lambda: PolygonRegion("p", [[0, 0], [1, 1]]), "at least 3 points"),
    (lambda: PolygonRegion("p", [[0, 0], [1, 1], [2, 2]]), "no area"),
    (lambda: PolygonRegion("p", [[0, 0], [1, 0], [0, 1]], axes="xx"), "axes"),
    (lambda: CircleRegion("c", [0, 0], -1.0), "radius"),
    (lambda: CircleRegion("c", [0, 0, 0], 1.0), "centre"),
    (lambda: BoxRegion("b", [0, 0, 0], [1, 0, 1]), "below max"),
])
def test_bad_regions(make, message):
    with pytest.raises(ValueError, match=message):
        make()


def test_region_condition_on_axes_inside_outside_and_nan():
    pts = np.array([[5.0, 50.0, 5.0], [5.0, -50.0, 15.0], [np.nan, 0.0, 0.0]])
    square_xz = PolygonRegion("sq", SQUARE.vertices, axes="xz")
    on, clear = flags(rule(RegionCondition(square_xz, "j0")), poses_at(pts))
    assert on == [True, False, False] and clear == [False, True, False]     # y is ignored; NaN is neither
    on, clear = flags(rule(RegionCondition(square_xz, "j0", inside=False)), poses_at(pts))
    assert on == [False, True, False] and clear == [True, False, False]


def test_region_hysteresis_is_a_distance_outside():
    x = np.array([5.0, 10.5, 12.5, 7.0, 1.0])       # 5 deep, just out, 2.5 out, 3 deep, 1 deep
    pts = np.stack([x, np.full(5, 5.0), np.zeros(5)], axis=1)
    on, clear = flags(rule(RegionCondition(SQUARE, "j0", hysteresis=2.0)), poses_at(pts))
    assert on == [True, False, False, True, True]
    assert clear == [False, False, True, False, False]
    # outside-of-region condition: clear once 2 deep inside
    on, clear = flags(rule(RegionCondition(SQUARE, "j0", inside=False, hysteresis=2.0)), poses_at(pts))
    assert on == [False, True, True, False, False]
    assert clear == [True, False, False, True, False]


# --------------------------------------------------------------- speed, angle
def test_speed_from_last_two_observed_frames():
    # x advances 1, 2, 4, 8 mm per frame: speeds 25, 50, 100, 200 mm/s
    x = np.array([0.0, 1.0, 3.0, 7.0, 15.0])
    pts = np.stack([x, np.zeros(5), np.zeros(5)], axis=1)
    on, clear = flags(rule(SpeedCondition("j0", above=60.0, hysteresis=20.0)), poses_at(pts))
    assert on == [False, False, False, True, True]          # frame 0 has no speed: neither
    assert clear == [False, True, False, False, False]      # 50 is within 20 of 60; 25 is below 40
    on, clear = flags(rule(SpeedCondition("j0", below=60.0)), poses_at(pts))
    assert on == [False, True, True, False, False]
    assert clear == [False, False, False, True, True]


def test_angle_at_joint_between_parent_and_child():
    # j0 - j1 - j2: the angle at j1 is 90 degrees, then 180 (straight), then 45
    def pose(bend_deg):
        b = math.radians(180 - bend_deg)
        p = np.zeros((4, 3))
        p[0] = [-1.0, 0, 0]
        p[2] = [math.cos(b), math.sin(b), 0]
        p[3] = p[2] * 2
        return p

    obs = np.stack([pose(90), pose(180), pose(45)])[:, None]
    on, clear = flags(rule(AngleCondition("j1", "j2", below=120.0, hysteresis=10.0)), obs)
    assert on == [True, False, True] and clear == [False, True, False]
    on, clear = flags(rule(AngleCondition("j1", "j2", above=60.0)), obs)
    assert on == [True, True, False] and clear == [False, False, True]
    obs[1, 0, 2] = obs[1, 0, 1]                       # zero-length bone: "missing"
    on, clear = flags(rule(AngleCondition("j1", "j2", above=60.0)), obs)
    assert on[1] is False and clear[1] is False


def test_all_and_any_nesting_three_valued():
    x = np.array([5.0, 5.0, 50.0, 13.0])              # in, in, far out, 3 out
    pts = np.stack([x, np.full(4, 5.0), np.zeros(4)], axis=1)
    obs = poses_at(pts)
    in_square = RegionCondition(SQUARE, "j0", hysteresis=5.0)
    fast = SpeedCondition("j0", above=100.0, hysteresis=50.0)   # speeds -, 0, 1125, 925 mm/s
    on, clear = flags(rule(AllOf((in_square, fast))), obs)
    assert on == [False, False, False, False]
    assert clear == [False, True, True, False]          # frame 1 slow (clear); frame 2 far out
    on, clear = flags(rule(AnyOf((in_square, fast))), obs)
    assert on == [True, True, True, True]
    nested = AnyOf((AllOf((in_square, fast)), RegionCondition(SQUARE, "j0", inside=False)))
    on, clear = flags(rule(nested), obs)
    assert on == [False, False, True, True]
    assert clear == [False, True, False, False]         # frame 1: slow, and inside the square


# ------------------------------------------------------------------- lead
def test_lead_interpolates_between_horizons_and_from_observed():
    # forecast: x = 100 * horizon_s (units), observed at x = 0
    h = np.array([0.04, 0.08, 0.12])
    obs = np.zeros((1, 1, 4, 3))
    fc = np.zeros((1, 3, 1, 4, 3))
    fc[0, :, 0, 0, 0] = 100 * h
    square = PolygonRegion("band", [[5.0, -1], [9.0, -1], [9.0, 1], [5.0, 1]])   # x in (5, 9)
    for lead_ms, expect in [(20, False), (60, True), (80, True), (100, False), (120, False)]:
        # x at the lead: 2, 6, 8, 10, 12
        on, _ = flags(rule(RegionCondition(square, "j0"), lead_ms=lead_ms), obs, fc, h)
        assert on == [expect], lead_ms
    # lead beyond the forecast is refused
    with pytest.raises(LabpipeError, match="reaches only 120 ms"):
        flags(rule(RegionCondition(square, "j0"), lead_ms=150), obs, fc, h)


def test_speed_at_lead_is_a_centred_difference_of_the_forecast():
    # accelerating forecast x = 500 t^2: speed 1000 t. A centred difference over
    # one frame is exact for a parabola; the knots are every frame.
    h = np.arange(1, 11) / FPS
    obs = np.zeros((1, 1, 4, 3))
    fc = np.zeros((1, 10, 1, 4, 3))
    fc[0, :, 0, 0, 0] = 500 * h ** 2
    for lead_ms, speed in [(80, 80.0), (200, 200.0)]:
        for threshold, expect in [(speed - 1, True), (speed + 1, False)]:
            on, _ = flags(rule(SpeedCondition("j0", above=threshold), lead_ms=lead_ms), obs, fc, h)
            assert on == [expect], (lead_ms, threshold)


# ------------------------------------------------------------ state machine
def run_engine(rules, observed, forecast=None, horizon_s=None, skeleton=SK, nan_as_none=True):
    """Firing frames of every rule, feeding the frames one by one (missing forecasts as None)."""
    eng = RuleEngine(rules, skeleton, FPS)
    fired: dict[str, list[int]] = {r.name: [] for r in eng.rules}
    for f in range(len(observed)):
        missing = forecast is None or (nan_as_none and np.isnan(forecast[f]).all())
        fc = None if missing else forecast[f]
        for firing in eng.step(f, f / FPS, observed[f], fc, horizon_s if fc is not None else None):
            fired[firing.rule].append(firing.frame)
    return fired


def band_trajectory(x: list[float]) -> np.ndarray:
    x = np.asarray(x, float)
    return poses_at(np.stack([x, np.full(len(x), 5.0), np.zeros(len(x))], axis=1))


# x jitters across the square's right edge (x = 10), then leaves far and comes back
JITTER = [20, 9.5, 10.5, 9.5, 10.5, 9.5, 20, 20, 9.5, 9.5, 9.5, 20]


def test_hysteresis_suppresses_jitter():
    obs = band_trajectory(JITTER)
    no_h = rule(RegionCondition(SQUARE, "j0"))
    with_h = rule(RegionCondition(SQUARE, "j0", hysteresis=2.0))
    assert run_engine([no_h], obs)["r"] == [1, 3, 5, 8]
    assert run_engine([with_h], obs)["r"] == [1, 8]
    assert evaluate_offline([with_h], SK, FPS, obs)["r"].tolist() == [1, 8]


def test_min_frames_and_refractory():
    obs = band_trajectory(JITTER)
    two = rule(RegionCondition(SQUARE, "j0"), min_frames=2)
    assert run_engine([two], obs)["r"] == [9]
    # refractory 0.3 s = 7.5 frames: the onset at 3 (2 frames after 1) is swallowed and
    # disarms; 5 re-armed by frame 4 but 4 frames after 1: swallowed; 8 is 7 frames after
    # the firing at 1 (0.28 s): swallowed too
    refr = rule(RegionCondition(SQUARE, "j0"), refractory_ms=300)
    assert run_engine([refr], obs)["r"] == [1]
    refr = rule(RegionCondition(SQUARE, "j0"), refractory_ms=100)   # 2.5 frames
    assert run_engine([refr], obs)["r"] == [1, 5, 8]


def test_refractory_does_not_fire_when_it_ends_while_still_true():
    obs = band_trajectory([20, 9, 20, 9, 9, 9, 9, 9, 9, 20, 9])
    r = rule(RegionCondition(SQUARE, "j0"), refractory_ms=100)      # onset at 3 within 2 frames of 1
    assert run_engine([r], obs)["r"] == [1, 10]


def test_nan_never_fires_and_never_rearms():
    obs = band_trajectory([9, 20, 9, np.nan, 9, np.nan, 20, 9])
    r = rule(RegionCondition(SQUARE, "j0", hysteresis=2.0))
    # 0 fires; 1 re-arms; 2 fires; NaN neither re-arms nor fires; 4 is a new onset
    # (a NaN frame breaks the run) but the rule is not re-armed; 6 re-arms; 7 fires
    assert run_engine([r], obs)["r"] == [0, 2, 7]
    assert evaluate_offline([r], SK, FPS, obs)["r"].tolist() == [0, 2, 7]


def test_fire_frames_and_onsets_directly():
    on = np.array([1, 1, 0, 1, 0, 1, 1, 1, 0, 1, 1], bool)
    assert onset_frames(on, 1).tolist() == [0, 3, 5, 9]
    assert onset_frames(on, 2).tolist() == [1, 6, 10]
    assert onset_frames(on, 3).tolist() == [7]
    clear = np.array([0, 0, 1, 0, 0, 0, 0, 0, 0, 0, 0], bool)
    t = np.arange(11) / FPS
    assert fire_frames(on, clear, 1, 0.0, t).tolist() == [0, 3]     # never re-armed after 3


# ----------------------------------------------------------- the engine
def test_engine_firing_fields_max_lead_and_reset():
    rules = [rule(RegionCondition(SQUARE, "j0"), name="a", channel=3, pulse_ms=50, rule_id=7),
             rule(SpeedCondition("j1", above=1.0), name="b", action="on", pulse_ms=None, rule_id=8, lead_ms=80)]
    eng = RuleEngine(rules, SK, FPS)
    assert eng.max_lead_s == pytest.approx(0.08)
    obs = band_trajectory([5.0])[0]
    (f,) = eng.step(0, 0.0, obs)
    assert (f.rule_id, f.rule, f.frame, f.t_s, f.lead_ms, f.channel, f.action, f.pulse_ms) == \
        (7, "a", 0, 0.0, 0, 3, "pulse", 50)
    assert isinstance(f.lead_ms, int)      # the command carries whole ms
    assert eng.step(1, 0.04, obs) == []              # still inside: no second firing
    eng.reset()
    assert [x.rule for x in eng.step(2, 0.08, obs)] == ["a"]
    with pytest.raises(LabpipeError, match="reaches only 40 ms"):
        eng.step(3, 0.12, obs, np.zeros((1, 1, 4, 3)), np.array([0.04]))
    with pytest.raises(LabpipeError, match="frames must increase"):
        eng.step(3, 0.12, obs)
        eng.step(3, 0.12, obs)


def test_lead_rule_without_forecast_never_fires():
    r = rule(RegionCondition(SQUARE, "j0"), lead_ms=40)
    eng = RuleEngine([r], SK, FPS)
    assert eng.step(0, 0.0, band_trajectory([5.0])[0]) == []


def test_bind_errors_name_the_rule_and_the_skeleton():
    with pytest.raises(InputError, match=r"\[rules.r\] joint 'snout' is not in skeleton chain4 "
                                         r"\(joints: j0, j1, j2, j3\)"):
        bind_rules([rule(SpeedCondition("snout", above=1.0))], SK)
    with pytest.raises(InputError, match="it is a root"):
        bind_rules([rule(AngleCondition("j0", "j1", above=10.0))], SK)
    with pytest.raises(InputError, match="'j3' is not one of its children.*children: j2"):
        bind_rules([rule(AngleCondition("j1", "j3", above=10.0))], SK)
    with pytest.raises(InputError, match="individual 'bob' is unknown"):
        bind_rules([rule(SpeedCondition("j0", above=1.0), individual="bob")], SK, ["alice"])
    assert bind_rules([rule(SpeedCondition("j0", above=1.0), individual="bob")], SK, ["alice", "bob"])[0].individual == 1
    with pytest.raises(InputError, match="rule_id 0 is also the id"):
        bind_rules([rule(SpeedCondition("j0", above=1.0), name="a"),
                    rule(SpeedCondition("j0", above=1.0), name="b")], SK)


@pytest.mark.parametrize("make, message", [
    (lambda: SpeedCondition("j0", above=1.0, below=2.0), "exactly one"),
    (lambda: SpeedCondition("j0", above=10.0, hysteresis=10.0), "never re-arm"),
    (lambda: AngleCondition("j1", "j2", above=200.0), "between 0 and 180"),
    (lambda: AngleCondition("j1", "j2", below=175.0, hysteresis=10.0), "outside 0..180"),
    (lambda: RegionCondition(CircleRegion("c", [0, 0], 2.0), "j0", inside=False, hysteresis=2.0), "radius"),
    (lambda: rule(SpeedCondition("j0", above=1.0), pulse_ms=None), "needs pulse_ms"),
    (lambda: rule(SpeedCondition("j0", above=1.0), action="on"), "for action 'pulse' only"),
    (lambda: rule(SpeedCondition("j0", above=1.0), channel=256), "channel"),
    (lambda: rule(SpeedCondition("j0", above=1.0), lead_ms=-1), "lead_ms"),
    (lambda: rule(SpeedCondition("j0", above=1.0), min_frames=0), "min_frames"),
])
def test_bad_specs(make, message):
    with pytest.raises(ValueError, match=message):
        make()


# ------------------------------------------------- streaming == offline
def random_session(rng: np.random.Generator, t: int = 400, n_ind: int = 2, h: int = 6):
    # joints wander around (5, 5, 5) (an AR(1) process, so that every region is visited)
    # with speeds of tens of units/s, each joint a noisy offset from the previous one
    obs = np.empty((t, n_ind, 4, 3))
    obs[0] = 5.0
    for k in range(1, t):
        obs[k] = 5.0 + 0.85 * (obs[k - 1] - 5.0) + rng.normal(0, 1.2, size=(n_ind, 4, 3))
    obs[:, :, 1:] = obs[:, :, :1] + 0.5 * (obs[:, :, 1:] - 5.0) + rng.normal(0, 0.3, size=(t, n_ind, 3, 3))
    obs[rng.random((t, n_ind, 4)) < 0.05] = np.nan                              # missing points
    obs[rng.random(t) < 0.03] = np.nan                                          # whole missing frames
    horizon = np.arange(1, h + 1) / FPS
    # a noisy constant-velocity forecast; no forecast for the first 5 frames and a few others
    vel = np.zeros_like(obs)
    vel[1:] = obs[1:] - obs[:-1]
    fc = obs[:, None] + np.arange(1, h + 1)[None, :, None, None, None] * vel[:, None]
    fc = fc + rng.normal(0, 0.5, size=fc.shape)
    fc[:5] = np.nan
    fc[rng.random(t) < 0.05] = np.nan
    return obs, fc, horizon


def equivalence_rules() -> list[RuleSpec]:
    poly = PolygonRegion("tri", [[0.0, 0.0], [12.0, 2.0], [4.0, 11.0]])
    circ = CircleRegion("c", [6.0, 6.0], 4.0, axes="zx")
    box = BoxRegion("b", [0.0, 0.0, 0.0], [8.0, 8.0, 8.0])
    sph = SphereRegion("s", [5.0, 5.0, 5.0], 3.0)
    specs = [
        (RegionCondition(poly, "j0"), dict(lead_ms=0)),
        (RegionCondition(poly, "j0", hysteresis=1.5), dict(lead_ms=60, min_frames=2)),
        (RegionCondition(circ, "j1", inside=False, hysteresis=1.0), dict(lead_ms=80, refractory_ms=200)),
        (RegionCondition(box, "j2", hysteresis=0.5), dict(lead_ms=240, individual=1)),
        (RegionCondition(sph, "j0"), dict(lead_ms=10, min_frames=3, refractory_ms=120)),
        (SpeedCondition("j0", above=40.0, hysteresis=10.0), dict(lead_ms=0)),
        (SpeedCondition("j1", below=45.0, hysteresis=5.0), dict(lead_ms=100, min_frames=2)),
        (AngleCondition("j1", "j2", below=90.0, hysteresis=10.0), dict(lead_ms=0, refractory_ms=300)),
        (AngleCondition("j2", "j3", above=100.0, hysteresis=15.0), dict(lead_ms=140, individual=1)),
        (AllOf((RegionCondition(box, "j0", hysteresis=1.0), SpeedCondition("j0", above=20.0, hysteresis=5.0))),
         dict(lead_ms=120)),
        (AnyOf((AllOf((RegionCondition(poly, "j1"), AngleCondition("j1", "j2", above=60.0))),
                SpeedCondition("j3", above=60.0, hysteresis=20.0))), dict(lead_ms=0, min_frames=2)),
    ]
    return [rule(c, name=f"r{k}", rule_id=k, **kw) for k, (c, kw) in enumerate(specs)]


@pytest.mark.parametrize("seed, quantum", [(0, None), (1, None), (2, None), (3, 0.5)])
def test_streaming_equals_offline_on_random_data_with_nans(seed, quantum):
    obs, fc, horizon = random_session(np.random.default_rng(seed))
    if quantum:   # coordinates on a grid: many points exactly on edges and thresholds
        obs, fc = np.round(obs / quantum) * quantum, np.round(fc / quantum) * quantum
    rules = equivalence_rules()
    offline = evaluate_offline(rules, SK, FPS, obs, fc, horizon)
    streaming = run_engine(rules, obs, fc, horizon)
    # a forecast of NaNs is the same as no forecast
    nan_forecasts = run_engine(rules, obs, fc, horizon, nan_as_none=False)
    for r in rules:
        assert streaming[r.name] == offline[r.name].tolist(), r.name
        assert nan_forecasts[r.name] == offline[r.name].tolist(), r.name
        assert len(offline[r.name]) > 0, r.name        # the data exercise every rule


def test_offline_needs_a_forecast_for_lead_rules():
    obs, _, _ = random_session(np.random.default_rng(3), t=20)
    with pytest.raises(LabpipeError, match="needs a forecast"):
        evaluate_offline([rule(SpeedCondition("j0", above=1.0), lead_ms=40)], SK, FPS, obs)
    with pytest.raises(LabpipeError, match="individual 2 does not exist"):
        evaluate_offline([rule(SpeedCondition("j0", above=1.0), individual=2)], SK, FPS, obs)


def test_firings_encode_with_the_wire_protocol():
    """Every field of a Firing fits the controller's TRIGGER message as it is."""
    from labpipe.live.protocol import Decoder, encode_trigger

    rules = [rule(RegionCondition(SQUARE, "j0"), name="p", channel=3, pulse_ms=50, rule_id=7, lead_ms=12.6),
             rule(RegionCondition(SQUARE, "j0"), name="o", action="off", pulse_ms=None, rule_id=8)]
    eng = RuleEngine(rules, SK, FPS)
    obs = band_trajectory([5.0])[0]
    fc = np.repeat(obs[None], 2, axis=0)
    firings = eng.step(0, 0.0, obs, fc, np.array([0.04, 0.08]))
    assert [f.lead_ms for f in firings] == [13, 0]
    for f in firings:
        (msg,) = Decoder().feed(encode_trigger(seq=1, t_us=0, rule_id=f.rule_id, channel=f.channel,
                                               action=f.action, pulse_ms=f.pulse_ms, lead_ms=f.lead_ms))
        assert (msg.rule_id, msg.channel, msg.pulse_ms, msg.lead_ms) == (f.rule_id, f.channel, f.pulse_ms, f.lead_ms)
