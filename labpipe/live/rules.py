"""Trigger rules: conditions on (predicted) poses that send commands to a stimulus controller.

A rule watches one individual and asks a question of its pose: is a joint
inside a region, is a joint moving faster (or slower) than a threshold, is
the angle at a joint above (or below) a threshold, or a combination of
these with ``all`` / ``any``. Unlike a trigger on the pose just seen, a
rule can look ``lead_ms`` ahead: it fires when the pose *forecast* for
``lead_ms`` from now satisfies its condition, so the command can reach the
controller when the animal gets there rather than after.

Conventions
-----------
- Positions are in the session's units (mm for the Lie-X mouse), on the
  session's axes ``x, y, z`` (index 0, 1, 2 of the last axis of a pose).
- A pose is ``(I, J, D)``: individuals, joints in skeleton order,
  coordinates; NaN marks a missing point. A forecast is ``(H, I, J, D)``,
  the poses ``horizon_s (H,)`` seconds after the observed frame.
- Speeds are in session units per second, angles in degrees, times in
  seconds (``*_s``) or milliseconds (``*_ms``), frames are integer indices.

Evaluating a condition
----------------------
Every condition gives two flags per frame: ``on`` (the condition holds)
and ``clear`` (it is false *by at least the hysteresis margin*: the joint
is more than ``hysteresis`` units outside the region, the speed is more
than ``hysteresis`` below an ``above`` threshold, ...). With no
hysteresis, ``clear`` is simply "false". ``all`` is on when every part is
on and clear when any part is clear; ``any`` is on when any part is on and
clear when every part is clear. A missing joint (NaN) makes its condition
neither on nor clear: a NaN pose never fires a rule and never re-arms it.

The pose at the rule's lead is the linear interpolation, in time, of the
piecewise-linear path through the observed pose (time 0) and the forecast
poses (``horizon_s``). The velocity at the lead is the centred difference
of that path over one frame (``1 / fps``), clipped to the forecast's
range; at lead 0 it is the backward difference of the last two observed
frames (the engine keeps the previous one).

The state machine
-----------------
A rule is *armed* at the start. At the frame where its condition has held
for ``min_frames`` consecutive frames (the onset), an armed rule fires and
disarms. If that onset falls within ``refractory_ms`` of the rule's last
firing, it is swallowed: the rule disarms without firing. A disarmed rule
re-arms at the first frame its condition is ``clear``. Only onsets can
fire: a condition that is still true when the refractory period ends does
not fire then.

:class:`RuleEngine` runs this frame by frame (the live loop);
:func:`evaluate_offline` computes the same firings for a whole recording
at once, vectorised over frames (the state machine walks only the onsets).
Both share the per-frame arithmetic, so their firings are identical.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Literal, Union

import numpy as np
from numpy.typing import NDArray

from labpipe.errors import InputError, LabpipeError
from labpipe.live.regions import (  # noqa: F401 (regions are part of this module's API)
    AXIS_NAMES,
    BoxRegion,
    CircleRegion,
    PolygonRegion,
    Region,
    SphereRegion,
    _sq_norm,
)
from labpipe.skeleton import Skeleton

Array = NDArray[np.float64]
Flags = tuple[NDArray[np.bool_], NDArray[np.bool_]]

ACTIONS = ("pulse", "on", "off")
#: Largest ``pulse_ms`` a command can carry (the controller's field is 16 bits).
MAX_PULSE_MS = 65535
#: Largest ``lead_ms`` a command can carry (a signed 16-bit field on the wire).
MAX_LEAD_MS = 32767

__all__ = [
    "at_lead_zero",
    "AllOf",
    "AngleCondition",
    "AnyOf",
    "BoundRule",
    "BoxRegion",
    "CircleRegion",
    "Condition",
    "Firing",
    "PolygonRegion",
    "Region",
    "RegionCondition",
    "RuleEngine",
    "RuleSpec",
    "SpeedCondition",
    "SphereRegion",
    "bind_rules",
    "evaluate_offline",
    "fire_frames",
    "onset_frames",
    "rule_flags",
]


# --------------------------------------------------------------- conditions
def _check_margin(hysteresis: float) -> float:
    if isinstance(hysteresis, bool) or not isinstance(hysteresis, (int, float)) \
            or not math.isfinite(hysteresis) or hysteresis < 0:
        raise ValueError(f"hysteresis must be a number >= 0, found {hysteresis!r}")
    return float(hysteresis)


def _check_threshold(above: float | None, below: float | None) -> tuple[float, bool]:
    """``(threshold, is_above)`` from exactly one of ``above`` / ``below``."""
    if (above is None) == (below is None):
        raise ValueError("give exactly one of 'above' and 'below'")
    value = above if above is not None else below
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ValueError(f"threshold must be a finite number, found {value!r}")
    return float(value), above is not None


@dataclass(frozen=True)
class RegionCondition:
    """A joint is inside (``inside=True``) or outside a region.

    ``hysteresis`` (session units): after firing, the rule re-arms only once
    the joint is that far on the other side of the region's boundary.
    """

    region: Region
    joint: str
    inside: bool = True
    hysteresis: float = 0.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "hysteresis", _check_margin(self.hysteresis))
        radius = getattr(self.region, "radius", None)
        if not self.inside and radius is not None and self.hysteresis >= radius:
            raise ValueError(f"hysteresis {self.hysteresis:g} must be smaller than the radius {radius:g} "
                             "of the region for inside = false (the joint could never be that deep inside)")


@dataclass(frozen=True)
class SpeedCondition:
    """A joint's speed (session units / s) is above or below a threshold.

    ``hysteresis`` (units / s): re-arm once the speed is that far on the
    other side of the threshold.
    """

    joint: str
    above: float | None = None
    below: float | None = None
    hysteresis: float = 0.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "hysteresis", _check_margin(self.hysteresis))
        value, is_above = _check_threshold(self.above, self.below)
        if value < 0:
            raise ValueError(f"a speed threshold must be >= 0, found {value:g}")
        if is_above and value - self.hysteresis <= 0:
            raise ValueError(f"hysteresis {self.hysteresis:g} must be smaller than the threshold above = {value:g} "
                             "(the rule could never re-arm)")


@dataclass(frozen=True)
class AngleCondition:
    """The angle (degrees) at ``joint`` between its parent bone and the bone to ``child``.

    The angle is the one between the vectors from ``joint`` to its parent
    and from ``joint`` to ``child``: 180 for a straight chain, smaller the
    more it bends. ``child`` must be a child of ``joint`` in the skeleton.
    ``hysteresis`` (degrees): re-arm once the angle is that far on the
    other side of the threshold.
    """

    joint: str
    child: str
    above: float | None = None
    below: float | None = None
    hysteresis: float = 0.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "hysteresis", _check_margin(self.hysteresis))
        value, is_above = _check_threshold(self.above, self.below)
        if not 0 < value < 180:
            raise ValueError(f"an angle threshold must be between 0 and 180 degrees, found {value:g}")
        rearm = value - self.hysteresis if is_above else value + self.hysteresis
        if not 0 < rearm < 180:
            raise ValueError(f"hysteresis {self.hysteresis:g} puts the re-arm angle at {rearm:g} degrees, "
                             "outside 0..180 (the rule could never re-arm)")


@dataclass(frozen=True)
class AllOf:
    """Every condition holds (re-arms once any of them is clear)."""

    conditions: tuple[Condition, ...]

    def __post_init__(self) -> None:
        object.__setattr__(self, "conditions", tuple(self.conditions))
        if not self.conditions:
            raise ValueError("'all' needs at least one condition")


@dataclass(frozen=True)
class AnyOf:
    """At least one condition holds (re-arms once all of them are clear)."""

    conditions: tuple[Condition, ...]

    def __post_init__(self) -> None:
        object.__setattr__(self, "conditions", tuple(self.conditions))
        if not self.conditions:
            raise ValueError("'any' needs at least one condition")


Condition = Union[RegionCondition, SpeedCondition, AngleCondition, AllOf, AnyOf]


# --------------------------------------------------------------------- rules
@dataclass(frozen=True)
class RuleSpec:
    """A trigger rule as written in a rig file: joints by name.

    Attributes
    ----------
    name
        Unique name (the rig file's ``[rules.<name>]``).
    condition
        What must hold of the pose.
    channel
        Output channel of the stimulus controller (0..255).
    action
        ``"pulse"`` (on for ``pulse_ms``), ``"on"`` or ``"off"``.
    pulse_ms
        Pulse length in ms (1..65535) for ``"pulse"``; 0 for the others.
    rule_id
        Stable 8-bit id sent with the command (0..255).
    lead_ms
        How far ahead the rule looks: the pose forecast ``lead_ms`` after
        the current frame is tested. 0 tests the observed pose. At most
        32767 (the command carries it as a 16-bit integer).
    min_frames
        Consecutive frames the condition must hold before the rule fires.
    refractory_ms
        No second firing within this time of a firing (ms).
    individual
        Index along the individuals axis, or a name bound against the
        session's individuals.
    source
        Where the rule came from (a rig file), for error messages.
    """

    name: str
    condition: Condition
    channel: int
    action: Literal["pulse", "on", "off"] = "pulse"
    pulse_ms: int | None = None
    rule_id: int = 0
    lead_ms: float = 0.0
    min_frames: int = 1
    refractory_ms: float = 0.0
    individual: int | str = 0
    source: str = "<memory>"

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise ValueError("a rule needs a non-empty name")
        _check_int("channel", self.channel, 0, 255)
        _check_int("rule_id", self.rule_id, 0, 255)
        _check_int("min_frames", self.min_frames, 1, None)
        if self.action not in ACTIONS:
            raise ValueError(f"action must be one of {', '.join(ACTIONS)}, found {self.action!r}")
        if self.action == "pulse":
            if self.pulse_ms is None:
                raise ValueError("action 'pulse' needs pulse_ms (the pulse length in ms)")
            _check_int("pulse_ms", self.pulse_ms, 1, MAX_PULSE_MS)
        else:
            if self.pulse_ms not in (None, 0):
                raise ValueError(f"pulse_ms is for action 'pulse' only (this rule's action is {self.action!r})")
            object.__setattr__(self, "pulse_ms", 0)
        for key in ("lead_ms", "refractory_ms"):
            value = getattr(self, key)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value < 0:
                raise ValueError(f"{key} must be a number >= 0, found {value!r}")
            object.__setattr__(self, key, float(value))
        if self.lead_ms > MAX_LEAD_MS:
            raise ValueError(f"lead_ms must be at most {MAX_LEAD_MS} (16 bits on the wire), found {self.lead_ms:g}")
        if isinstance(self.individual, bool) or not isinstance(self.individual, (int, str)) \
                or (isinstance(self.individual, int) and self.individual < 0) or self.individual == "":
            raise ValueError(f"individual must be an index >= 0 or a name, found {self.individual!r}")


def _check_int(key: str, value: object, lo: int, hi: int | None) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < lo \
            or (hi is not None and value > hi):
        bounds = f"{lo}..{hi}" if hi is not None else f">= {lo}"
        raise ValueError(f"{key} must be an integer {bounds}, found {value!r}")


@dataclass(frozen=True)
class Firing:
    """One command a rule sends: what, on which channel, and why.

    Attributes
    ----------
    rule_id, rule
        The rule's 8-bit id and name.
    frame, t_s
        The frame (and its time, seconds) at which the rule fired: when
        the command is sent, not when the predicted event is due.
    lead_ms
        How far ahead the rule looked (the event is due about this much
        later), rounded to whole ms as the command carries it.
    channel, action, pulse_ms
        The command (``pulse_ms`` 0 for ``on`` / ``off``).
    """

    rule_id: int
    rule: str
    frame: int
    t_s: float
    lead_ms: int
    channel: int
    action: str
    pulse_ms: int


# ---------------------------------------------------------- bound conditions
# A bound condition maps the pose at the lead P (..., J, D) and the velocity
# V (..., J, D) of one individual to the flags (on, clear), each (...).

def _axis_selector(axis_index: tuple[int, ...]) -> slice | list[int]:
    """A slice where the axes are consecutive and increasing (much cheaper than a list index)."""
    a = axis_index
    if all(b - c == 1 for b, c in zip(a[1:], a[:-1])):
        return slice(a[0], a[-1] + 1)
    return list(a)


@dataclass(frozen=True, eq=False)
class _RegionLeaf:
    joint: int
    region: Region
    inside: bool
    hysteresis: float
    needs_velocity = False
    axes: slice | list[int] = field(init=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "axes", _axis_selector(self.region.axis_index))

    def flags(self, pos: Array, vel: Array | None) -> Flags:
        pts = pos[..., self.joint, self.axes]
        ins = self.region.inside(pts)          # False for a missing point
        if self.inside and self.hysteresis > 0:
            out = ~ins
            if isinstance(out, np.bool_) and not out:
                return ins, out                # one pose, inside: no need for the distance
            # distance > margin is False for a missing point, so no finiteness test is needed
            return ins, out & (self.region.distance(pts) > self.hysteresis)
        finite = np.isfinite(pts[..., 0] + pts[..., 1])   # NaN or inf in either coordinate
        if self.region.dims == 3:
            finite = finite & np.isfinite(pts[..., 2])
        on, other_side = (ins, ~ins & finite) if self.inside else (~ins & finite, ins)
        if self.hysteresis > 0:
            if isinstance(other_side, np.bool_) and not other_side:
                return on, other_side
            return on, other_side & (self.region.distance(pts) > self.hysteresis)
        return on, other_side


@dataclass(frozen=True, eq=False)
class _SpeedLeaf:
    joint: int
    threshold: float
    above: bool
    hysteresis: float
    needs_velocity = True

    def flags(self, pos: Array, vel: Array | None) -> Flags:
        speed = np.sqrt(_sq_norm(vel[..., self.joint, :]))
        # comparisons with NaN are False: a missing joint is neither on nor clear
        if self.above:
            return speed > self.threshold, speed < self.threshold - self.hysteresis
        return speed < self.threshold, speed > self.threshold + self.hysteresis


@dataclass(frozen=True, eq=False)
class _AngleLeaf:
    joint: int
    parent: int
    child: int
    cos_on: float     # cos of the threshold
    cos_clear: float  # cos of the re-arm angle
    above: bool
    needs_velocity = False

    def flags(self, pos: Array, vel: Array | None) -> Flags:
        centre = pos[..., self.joint, :]
        a = pos[..., self.parent, :] - centre
        b = pos[..., self.child, :] - centre
        den = np.sqrt(_sq_norm(a)) * np.sqrt(_sq_norm(b))
        # Compared through cosines (monotone on 0..180 degrees): no arccos, and a
        # zero-length bone gives NaN, i.e. "missing", without a warning.
        cos = (a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1] + (a[..., 2] * b[..., 2] if a.shape[-1] > 2 else 0.0)) \
            / np.where(den > 0, den, np.nan)
        if self.above:   # angle > threshold  <=>  cos < cos(threshold)
            return cos < self.cos_on, cos > self.cos_clear
        return cos > self.cos_on, cos < self.cos_clear


@dataclass(frozen=True, eq=False)
class _AllLeaf:
    parts: tuple
    needs_velocity: bool

    def flags(self, pos: Array, vel: Array | None) -> Flags:
        on, clear = self.parts[0].flags(pos, vel)
        for part in self.parts[1:]:
            o, c = part.flags(pos, vel)
            on, clear = on & o, clear | c
        return on, clear


@dataclass(frozen=True, eq=False)
class _AnyLeaf:
    parts: tuple
    needs_velocity: bool

    def flags(self, pos: Array, vel: Array | None) -> Flags:
        on, clear = self.parts[0].flags(pos, vel)
        for part in self.parts[1:]:
            o, c = part.flags(pos, vel)
            on, clear = on | o, clear & c
        return on, clear


@dataclass(frozen=True, eq=False)
class BoundRule:
    """A :class:`RuleSpec` resolved against a skeleton: joint names became indices.

    Attributes
    ----------
    spec
        The rule as written.
    individual
        Index along the individuals axis.
    condition
        The bound condition (internal: maps a pose to ``(on, clear)``).
    """

    spec: RuleSpec
    individual: int
    condition: object

    @property
    def name(self) -> str:
        return self.spec.name

    @property
    def rule_id(self) -> int:
        return self.spec.rule_id

    @property
    def lead_s(self) -> float:
        return self.spec.lead_ms / 1000.0

    @property
    def refractory_s(self) -> float:
        return self.spec.refractory_ms / 1000.0

    @property
    def min_frames(self) -> int:
        return self.spec.min_frames

    @property
    def needs_velocity(self) -> bool:
        return bool(self.condition.needs_velocity)

    def firing(self, frame: int, t_s: float) -> Firing:
        s = self.spec
        return Firing(rule_id=s.rule_id, rule=s.name, frame=int(frame), t_s=float(t_s), lead_ms=round(s.lead_ms),
                      channel=s.channel, action=s.action, pulse_ms=int(s.pulse_ms or 0))


def _joint(skeleton: Skeleton, name: str, rule: RuleSpec) -> int:
    j = skeleton.find(name)
    if j is None:
        raise InputError(rule.source, f"[rules.{rule.name}] joint {name!r} is not in skeleton {skeleton.name} "
                                      f"(joints: {', '.join(skeleton.joint_names)})")
    return j


def _bind_condition(cond: Condition, skeleton: Skeleton, rule: RuleSpec):
    if isinstance(cond, RegionCondition):
        return _RegionLeaf(_joint(skeleton, cond.joint, rule), cond.region, cond.inside, cond.hysteresis)
    if isinstance(cond, SpeedCondition):
        value, is_above = _check_threshold(cond.above, cond.below)
        return _SpeedLeaf(_joint(skeleton, cond.joint, rule), value, is_above, cond.hysteresis)
    if isinstance(cond, AngleCondition):
        j = _joint(skeleton, cond.joint, rule)
        c = _joint(skeleton, cond.child, rule)
        p = int(skeleton.parents[j])
        where = f"[rules.{rule.name}]"
        if p < 0:
            raise InputError(rule.source, f"{where} angle at joint {cond.joint!r}: it is a root of skeleton "
                                          f"{skeleton.name}, so it has no parent bone")
        if int(skeleton.parents[c]) != j:
            children = [skeleton.joints[k].name for k in range(skeleton.n_joints) if skeleton.parents[k] == j]
            raise InputError(rule.source, f"{where} angle at joint {cond.joint!r}: {cond.child!r} is not one of its "
                                          f"children in skeleton {skeleton.name} "
                                          f"(children: {', '.join(children) or 'none'})")
        value, is_above = _check_threshold(cond.above, cond.below)
        rearm = value - cond.hysteresis if is_above else value + cond.hysteresis
        return _AngleLeaf(j, p, c, math.cos(math.radians(value)), math.cos(math.radians(rearm)), is_above)
    if isinstance(cond, (AllOf, AnyOf)):
        parts = tuple(_bind_condition(c, skeleton, rule) for c in cond.conditions)
        kind = _AllLeaf if isinstance(cond, AllOf) else _AnyLeaf
        return kind(parts, any(p.needs_velocity for p in parts))
    raise TypeError(f"not a condition: {cond!r}")


def at_lead_zero(rule: RuleSpec | BoundRule) -> RuleSpec:
    """The rule evaluated on the pose just seen (lead 0): observed-pose triggering."""
    spec = rule.spec if isinstance(rule, BoundRule) else rule
    return replace(spec, lead_ms=0.0)


def bind_rules(rules: Sequence[RuleSpec | BoundRule], skeleton: Skeleton,
               individuals: Sequence[str] | None = None) -> tuple[BoundRule, ...]:
    """Resolve joint and individual names and check the rules fit ``skeleton``.

    Parameters
    ----------
    rules
        Rule specs (already bound rules pass through unchanged).
    skeleton
        The skeleton of the pose stream; joint names match its names and aliases.
    individuals
        The session's individual names, needed only by rules that name one.

    Raises
    ------
    InputError
        Naming the rule's source and ``[rules.<name>]``: an unknown joint,
        an angle at a root or with a joint that is not a child, an unknown
        individual, or two rules with one name or one ``rule_id``.
    """
    bound: list[BoundRule] = []
    for rule in rules:
        if isinstance(rule, BoundRule):
            bound.append(rule)
            continue
        if isinstance(rule.individual, str):
            names = list(individuals or ())
            if rule.individual not in names:
                known = f"(individuals: {', '.join(names)})" if names else "(the stream names no individuals)"
                raise InputError(rule.source, f"[rules.{rule.name}] individual {rule.individual!r} is unknown {known}")
            index = names.index(rule.individual)
        else:
            index = int(rule.individual)
        bound.append(BoundRule(rule, index, _bind_condition(rule.condition, skeleton, rule)))
    seen_names: dict[str, BoundRule] = {}
    seen_ids: dict[int, BoundRule] = {}
    for rule in bound:
        if rule.name in seen_names:
            raise InputError(rule.spec.source, f"[rules.{rule.name}] two rules have this name")
        if rule.rule_id in seen_ids:
            other = seen_ids[rule.rule_id].name
            raise InputError(rule.spec.source, f"[rules.{rule.name}] rule_id {rule.rule_id} is also the id of "
                                               f"[rules.{other}]")
        seen_names[rule.name] = rule
        seen_ids[rule.rule_id] = rule
    return tuple(bound)


# ------------------------------------------------------- sampling the lead
@dataclass(frozen=True)
class _Sampler:
    """Linear combinations of knots (0 = observed, k = forecast row k - 1) for one lead."""

    pos: tuple[tuple[int, float], tuple[int, float]]
    vel_hi: tuple[tuple[int, float], tuple[int, float]]
    vel_lo: tuple[tuple[int, float], tuple[int, float]]
    vel_dt: float


def _interp(t: float, knots: Array) -> tuple[tuple[int, float], tuple[int, float]]:
    k = int(np.searchsorted(knots, t, side="right")) - 1
    k = min(max(k, 0), len(knots) - 1)
    if k == len(knots) - 1 or knots[k] == t:
        return (k, 1.0), (k, 0.0)
    w = (t - knots[k]) / (knots[k + 1] - knots[k])
    return (k, 1.0 - w), (k + 1, w)


def _sampler(lead_s: float, horizon_s: Array, frame_s: float) -> _Sampler:
    knots = np.concatenate([[0.0], horizon_s])
    lo = min(max(lead_s - 0.5 * frame_s, 0.0), knots[-1])
    hi = min(max(lead_s + 0.5 * frame_s, 0.0), knots[-1])
    return _Sampler(_interp(lead_s, knots), _interp(hi, knots), _interp(lo, knots), float(hi - lo))


def _knot(obs_i: Array, fc_i: Array, k: int) -> Array:
    # fc_i is (..., H, J, D): one forecast (H, J, D) live, a recording's (T, H, J, D) offline
    return obs_i if k == 0 else fc_i[..., k - 1, :, :]


def _combine(obs_i: Array, fc_i: Array, pairs: tuple[tuple[int, float], tuple[int, float]]) -> Array:
    (k0, w0), (k1, w1) = pairs
    return w0 * _knot(obs_i, fc_i, k0) + w1 * _knot(obs_i, fc_i, k1)


def _sample_forecast(obs_i: Array, fc_i: Array, s: _Sampler, velocity: bool) -> tuple[Array, Array | None]:
    pos = _combine(obs_i, fc_i, s.pos)
    if not velocity:
        return pos, None
    return pos, (_combine(obs_i, fc_i, s.vel_hi) - _combine(obs_i, fc_i, s.vel_lo)) / s.vel_dt


def _check_horizons(horizon_s: object, need_s: float) -> Array:
    h = np.asarray(horizon_s, dtype=np.float64)
    if h.ndim != 1 or len(h) == 0 or not np.isfinite(h).all() or h[0] <= 0 or (np.diff(h) <= 0).any():
        raise LabpipeError(f"horizon_s must be increasing positive seconds, found {h!r}")
    if h[-1] < need_s - 1e-9:
        raise LabpipeError(f"the rules look {need_s * 1000:g} ms ahead but the forecast reaches only "
                           f"{h[-1] * 1000:g} ms")
    return h


# ------------------------------------------------------------------ offline
def _check_observed(observed: object, skeleton: Skeleton, rules: Sequence[BoundRule]) -> Array:
    obs = np.asarray(observed, dtype=np.float64)
    if obs.ndim != 4 or obs.shape[2] != skeleton.n_joints or obs.shape[3] not in (2, 3):
        raise LabpipeError(f"observed poses must be (T, I, {skeleton.n_joints}, D) with D 2 or 3, "
                           f"found shape {obs.shape}")
    _check_fits(rules, obs.shape[1], obs.shape[3])
    return obs


def _check_fits(rules: Sequence[BoundRule], n_individuals: int, n_dims: int) -> None:
    for rule in rules:
        if rule.individual >= n_individuals:
            raise LabpipeError(f"[rules.{rule.name}] individual {rule.individual} does not exist: "
                               f"the poses have {n_individuals}")
        need = _max_axis(rule.condition)
        if need >= n_dims:
            raise LabpipeError(f"[rules.{rule.name}] uses axis {AXIS_NAMES[need]!r} but the poses are {n_dims}-D")


def _max_axis(cond: object) -> int:
    if isinstance(cond, (_AllLeaf, _AnyLeaf)):
        return max(_max_axis(p) for p in cond.parts)
    if isinstance(cond, _RegionLeaf):
        return max(cond.region.axis_index)
    return 0


def rule_flags(rule: BoundRule, observed: Array, forecast: Array | None, horizon_s: Array | None,
               fps: float) -> Flags:
    """The per-frame flags ``(on, clear)``, each ``(T,)``, of one bound rule over a recording.

    Parameters
    ----------
    rule
        A bound rule (see :func:`bind_rules`).
    observed : (T, I, J, D)
        Observed poses, session units, NaN = missing.
    forecast : (T, H, I, J, D) or None
        For each frame, the poses forecast ``horizon_s`` after it (NaN rows
        where there is no forecast). Needed when ``rule.lead_s > 0``.
    horizon_s : (H,)
        Seconds ahead of each forecast row.
    fps
        Frame rate of the recording (frames per second).
    """
    obs_i = observed[:, rule.individual]
    if rule.lead_s == 0:
        vel = None
        if rule.needs_velocity:
            vel = np.full_like(obs_i, np.nan)
            vel[1:] = (obs_i[1:] - obs_i[:-1]) / (1 / fps)
        return rule.condition.flags(obs_i, vel)
    if forecast is None or horizon_s is None:
        raise LabpipeError(f"[rules.{rule.name}] looks {rule.spec.lead_ms:g} ms ahead: it needs a forecast")
    h = _check_horizons(horizon_s, rule.lead_s)
    fc = np.asarray(forecast, dtype=np.float64)
    if fc.shape != (observed.shape[0], len(h), *observed.shape[1:]):
        raise LabpipeError(f"forecast must be (T, H, I, J, D) = {(observed.shape[0], len(h), *observed.shape[1:])}, "
                           f"found {fc.shape}")
    pos, vel = _sample_forecast(obs_i, fc[:, :, rule.individual], _sampler(rule.lead_s, h, 1 / fps),
                                rule.needs_velocity)
    return rule.condition.flags(pos, vel)


def fire_frames(on: NDArray[np.bool_], clear: NDArray[np.bool_], min_frames: int, refractory_s: float,
                t_s: Array) -> NDArray[np.int64]:
    """The frames at which a rule fires, given its flags (the state machine, offline).

    Parameters
    ----------
    on, clear : (T,) bool
        Condition holds / is false by the hysteresis margin, per frame
        (never both at once).
    min_frames
        Consecutive ``on`` frames needed: an onset is the ``min_frames``-th
        frame of a run of ``on``.
    refractory_s
        Onsets within this many seconds of the last firing are swallowed.
    t_s : (T,)
        Time of each frame, seconds.

    Returns
    -------
    ndarray of int64
        Firing frames, increasing.

    Notes
    -----
    Vectorised over frames; the loop runs over onsets only. Between two
    onsets the rule re-arms iff some frame after the earlier onset, up to
    the later one, is ``clear`` (a prefix count answers that in O(1)).
    """
    on = np.asarray(on, dtype=bool)
    clear_count = np.cumsum(np.asarray(clear, dtype=bool), dtype=np.int64)
    onsets = onset_frames(on, min_frames)
    fires: list[int] = []
    armed = True
    last_fire = -math.inf
    disarmed_at = -1
    for f in onsets.tolist():
        if not armed:
            armed = bool(clear_count[f] - clear_count[disarmed_at] > 0)
        if armed:
            if not t_s[f] - last_fire < refractory_s:
                fires.append(f)
                last_fire = t_s[f]
            armed = False
            disarmed_at = f
    return np.asarray(fires, dtype=np.int64)


def onset_frames(on: NDArray[np.bool_], min_frames: int = 1) -> NDArray[np.int64]:
    """The ``min_frames``-th frame of every run of ``True`` at least that long."""
    on = np.asarray(on, dtype=bool)
    edges = np.diff(np.concatenate([[False], on, [False]]).astype(np.int8))
    starts = np.flatnonzero(edges == 1)
    ends = np.flatnonzero(edges == -1)          # exclusive
    keep = ends - starts >= min_frames
    return (starts[keep] + (min_frames - 1)).astype(np.int64)


def evaluate_offline(rules: Sequence[RuleSpec | BoundRule], skeleton: Skeleton, fps: float,
                     observed: Array, forecast: Array | None = None, horizon_s: Array | None = None, *,
                     individuals: Sequence[str] | None = None, t_s: Array | None = None) -> dict[str, NDArray[np.int64]]:
    """Every rule's firing frames over a whole recording, as :class:`RuleEngine` would give them.

    Parameters
    ----------
    rules
        Rule specs or bound rules.
    skeleton
        The recording's skeleton.
    fps
        Frame rate (Hz): frame ``t`` is at ``t / fps`` seconds unless ``t_s`` is given.
    observed : (T, I, J, D)
        Observed poses, session units, NaN = missing.
    forecast : (T, H, I, J, D) or None
        The forecast made at each frame (NaN rows where none was made);
        needed by rules with ``lead_ms > 0``.
    horizon_s : (H,)
        Seconds ahead of each forecast row.
    individuals
        Names of the individuals, for rules that name one.
    t_s : (T,)
        Frame times in seconds (used by the refractory period).

    Returns
    -------
    dict
        ``{rule name: firing frames (int64, increasing)}`` in rule order.
    """
    bound = bind_rules(rules, skeleton, individuals)
    obs = _check_observed(observed, skeleton, bound)
    times = np.arange(obs.shape[0]) / fps if t_s is None else np.asarray(t_s, dtype=np.float64)
    out: dict[str, NDArray[np.int64]] = {}
    for rule in bound:
        on, clear = rule_flags(rule, obs, forecast, horizon_s, fps)
        out[rule.name] = fire_frames(on, clear, rule.min_frames, rule.refractory_s, times)
    return out


# ---------------------------------------------------------------- streaming
class RuleEngine:
    """Evaluates rules on a live pose stream, one frame at a time.

    Parameters
    ----------
    rules
        Rule specs (bound here) or bound rules.
    skeleton
        The stream's skeleton.
    fps
        The stream's frame rate (Hz): sets ``dt`` of the observed-pose
        speed and the one-frame span of the forecast speed.
    individuals
        Names of the individuals, for rules that name one.

    Notes
    -----
    State per rule: armed, the current run of frames the condition has
    held, and the time of the last firing; plus the previous observed pose
    (for lead-0 speeds). :meth:`reset` clears it all. Feeding every frame
    of a recording gives exactly the firings of :func:`evaluate_offline`.
    """

    def __init__(self, rules: Sequence[RuleSpec | BoundRule], skeleton: Skeleton, fps: float,
                 individuals: Sequence[str] | None = None) -> None:
        if not (math.isfinite(fps) and fps > 0):
            raise ValueError(f"fps must be positive, found {fps!r}")
        self.rules: tuple[BoundRule, ...] = bind_rules(rules, skeleton, individuals)
        self.skeleton = skeleton
        self.fps = float(fps)
        self._forecast_rules = [k for k, r in enumerate(self.rules) if r.lead_s > 0]
        # what step() needs of each rule, looked up once rather than every frame
        self._plan = [(k, r, r.individual, r.lead_s > 0, r.needs_velocity, r.condition.flags, r.min_frames,
                       r.refractory_s) for k, r in enumerate(self.rules)]
        self._horizon_obj: object = None
        self._horizon: Array | None = None
        self._samplers: dict[int, _Sampler] = {}
        self._checked_shape: tuple[int, ...] | None = None
        self.reset()

    @property
    def max_lead_s(self) -> float:
        """The furthest any rule looks ahead (s): the forecaster must reach at least this far."""
        return max((r.lead_s for r in self.rules), default=0.0)

    def reset(self) -> None:
        """Forget all state: every rule armed, no run, no past firing, no previous pose."""
        n = len(self.rules)
        self._armed = [True] * n
        self._run = [0] * n
        self._last_fire = [-math.inf] * n
        self._prev: Array | None = None
        self._prev_frame = 0

    def _samplers_for(self, horizon_s: object) -> dict[int, _Sampler]:
        if horizon_s is self._horizon_obj:
            return self._samplers
        h = np.asarray(horizon_s, dtype=np.float64)
        if self._horizon is None or h.shape != self._horizon.shape or not np.array_equal(h, self._horizon):
            h = _check_horizons(h, self.max_lead_s)
            frame_s = 1 / self.fps
            self._samplers = {k: _sampler(self.rules[k].lead_s, h, frame_s) for k in self._forecast_rules}
            self._horizon = h.copy()
        self._horizon_obj = horizon_s
        return self._samplers

    def step(self, frame: int, t_s: float, observed: Array, forecast: Array | None = None,
             horizon_s: Array | None = None) -> list[Firing]:
        """Evaluate every rule on one frame; the commands to send now.

        Parameters
        ----------
        frame
            Index of the observed frame (consecutive frames differ by 1).
        t_s
            Its time in seconds (the refractory clock).
        observed : (I, J, D)
            The pose just observed, session units, NaN = missing.
        forecast : (H, I, J, D) or None
            Poses forecast ``horizon_s`` after this frame; ``None`` while
            the forecaster has no forecast yet (rules that look ahead are
            then neither on nor clear).
        horizon_s : (H,)
            Seconds ahead of each forecast row (increasing, reaching
            :attr:`max_lead_s`).

        Returns
        -------
        list of Firing
            In rule order; usually empty.
        """
        obs = np.asarray(observed, dtype=np.float64)
        if obs.shape != self._checked_shape:
            if obs.ndim != 3 or obs.shape[1] != self.skeleton.n_joints or obs.shape[2] not in (2, 3):
                raise LabpipeError(f"observed pose must be (I, {self.skeleton.n_joints}, D), found {obs.shape}")
            _check_fits(self.rules, obs.shape[0], obs.shape[2])
            self._checked_shape = obs.shape
        samplers = self._samplers_for(horizon_s) if forecast is not None and self._forecast_rules else None
        fc = None if samplers is None else np.asarray(forecast, dtype=np.float64)
        prev = self._prev
        dt = (frame - self._prev_frame) / self.fps
        if prev is not None and dt <= 0:
            raise LabpipeError(f"frame {frame} does not follow frame {self._prev_frame} (frames must increase)")
        fired: list[Firing] = []
        armed, runs, last_fire = self._armed, self._run, self._last_fire
        for k, rule, i, ahead, needs_velocity, flags, min_frames, refractory_s in self._plan:
            if not ahead:
                vel = None
                if needs_velocity:
                    vel = (obs[i] - prev[i]) / dt if prev is not None else np.full_like(obs[i], np.nan)
                on, clear = flags(obs[i], vel)
            elif fc is None:
                on = clear = False
            else:
                pos, vel = _sample_forecast(obs[i], fc[:, i], samplers[k], needs_velocity)
                on, clear = flags(pos, vel)
            # the state machine (mirrors fire_frames: on and clear never hold together)
            if clear and not armed[k]:
                armed[k] = True
            run = runs[k] + 1 if on else 0
            runs[k] = run
            if run == min_frames and armed[k]:
                if not t_s - last_fire[k] < refractory_s:
                    fired.append(rule.firing(frame, t_s))
                    last_fire[k] = t_s
                armed[k] = False
        self._prev = obs.copy()
        self._prev_frame = frame
        return fired
