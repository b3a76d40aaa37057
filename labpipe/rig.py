"""Rig files: one recording set-up's stimulus link, regions, trigger rules and cameras.

A rig file is TOML (the full reference is ``docs/rigs.md``)::

    name = "liex-arena"
    fps = 25.0                    # optional: the stream's frame rate
    units = "mm"                  # optional: units of regions and thresholds
    skeleton = "liex-mouse"       # optional: the skeleton the rules name joints of

    [serial]                      # the stimulus controller
    port = "/dev/ttyACM0"         # absent: no controller (dry run)
    baudrate = 115200
    mode = "binary"               # or "text"
    ack = true                    # binary mode only
    heartbeat_s = 1.0             # 0: no heartbeats
    queue_size = 256

    [source]                      # defaults for `labpipe live`
    kind = "udp"                  # replay | udp | stdin
    host = "127.0.0.1"
    port = 9870

    [regions.corner]
    shape = "circle"              # polygon | circle | sphere | box
    axes = "xy"
    centre = [-215.0, 215.0]
    radius = 20.0

    [rules.enter_corner]
    kind = "region"               # region | speed | angle, or all = [...] / any = [...]
    region = "corner"
    joint = "body_4"
    lead_ms = 200
    hysteresis = 10.0
    channel = 1
    action = "pulse"
    pulse_ms = 50

    [cameras.top]                 # optional, read by labpipe.camera.load_cameras
    ...

:func:`load_rig` checks every key (unknown keys are errors, with a
suggestion when one is close to a known key) and raises
:class:`~labpipe.errors.InputError` with a one-line message naming the
file and the table, e.g. ``rig.toml: [rules.enter_corner] lead_ms must be a
number >= 0, found -5``. Joint names are checked against a skeleton only
when the rules are bound (:meth:`Rig.bind`): a rig file does not fix the
skeleton unless it says ``skeleton = ...``.
"""

from __future__ import annotations

import difflib
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from labpipe.camera import Camera, load_cameras
from labpipe.errors import InputError
from labpipe.live.rules import (
    AllOf,
    AngleCondition,
    AnyOf,
    BoundRule,
    BoxRegion,
    CircleRegion,
    Condition,
    PolygonRegion,
    Region,
    RegionCondition,
    RuleEngine,
    RuleSpec,
    SpeedCondition,
    SphereRegion,
    at_lead_zero,
    bind_rules,
)
from labpipe.skeleton import Skeleton
from labpipe.tomlfile import load_toml

SCHEMA_VERSION = 1
UNITS = ("mm", "cm", "m", "px", "au")
SERIAL_MODES = ("binary", "text")
SOURCE_KINDS = ("replay", "udp", "stdin")
DEFAULT_UDP_HOST = "127.0.0.1"

_TOP_KEYS = ("schema", "name", "description", "fps", "units", "skeleton", "serial", "source", "regions", "rules",
             "cameras", "depth_cameras")
_SERIAL_KEYS = ("port", "baudrate", "mode", "ack", "heartbeat_s", "queue_size")
_SOURCE_KEYS = ("kind", "host", "port", "session")
_REGION_KEYS = {
    "polygon": ("shape", "axes", "vertices"),
    "circle": ("shape", "axes", "centre", "radius"),
    "sphere": ("shape", "centre", "radius"),
    "box": ("shape", "min", "max"),
}
_RULE_KEYS = ("description", "rule_id", "lead_ms", "min_frames", "refractory_ms", "individual", "channel",
              "action", "pulse_ms")
_LEAF_KEYS = {
    "region": ("kind", "region", "joint", "inside", "hysteresis"),
    "speed": ("kind", "joint", "above", "below", "hysteresis"),
    "angle": ("kind", "joint", "child", "above", "below", "hysteresis"),
}


@dataclass(frozen=True)
class SerialConfig:
    """How to reach the stimulus controller (``[serial]``).

    Attributes
    ----------
    port
        Serial device (``"/dev/ttyACM0"``, ``"COM3"``); ``None``: no
        controller, commands are only logged (a dry run).
    baudrate
        Bits per second (default 115200).
    mode
        ``"binary"`` (fixed-size framed commands) or ``"text"`` (one line
        per command, for a terminal or a simple sketch).
    ack
        Whether the controller acknowledges each command (default false;
        binary mode only: text lines carry no sequence number).
    heartbeat_s
        Seconds between keep-alive messages (default 1.0; the controller
        can switch its outputs off when they stop); ``None``: none are sent
        (``heartbeat_s = 0`` in the file).
    queue_size
        Commands that may wait for the link before new ones are dropped
        (default 256).

    The defaults are those of :class:`labpipe.live.serial_link.SerialLink`.
    """

    port: str | None = None
    baudrate: int = 115200
    mode: Literal["binary", "text"] = "binary"
    ack: bool = False
    heartbeat_s: float | None = 1.0
    queue_size: int = 256


@dataclass(frozen=True)
class SourceConfig:
    """Where ``labpipe live`` reads poses from by default (``[source]``).

    Attributes
    ----------
    kind
        ``"replay"`` (a recorded session, at its frame rate), ``"udp"``
        (pose datagrams) or ``"stdin"``.
    host, port
        UDP address to listen on (``host`` default ``"127.0.0.1"``);
        ``port`` is required for ``udp``, ``None`` otherwise.
    session
        For ``replay``: the session file, relative paths taken from the
        rig file's folder; ``None`` if the command line gives it.
    """

    kind: Literal["replay", "udp", "stdin"]
    host: str = DEFAULT_UDP_HOST
    port: int | None = None
    session: Path | None = None


@dataclass(frozen=True, eq=False)
class Rig:
    """A parsed rig file (see the module docstring and ``docs/rigs.md``).

    Attributes
    ----------
    path
        The file it was read from.
    name
        The rig's name (default: the file's stem).
    serial
        The stimulus-controller link.
    regions
        Named regions, in file order (session units).
    rules
        Trigger rules in file order, joints still by name.
    fps
        Frame rate of the stream it expects, or ``None``.
    units
        Units of its regions and thresholds, or ``None`` (unchecked).
    skeleton
        Name of the skeleton its rules are written for, or ``None``.
    description
        Free text.
    source
        Default pose source for ``labpipe live``, or ``None``.
    cameras, depth_cameras
        ``[cameras.<name>]`` / ``[depth_cameras.<name>]`` tables, read by
        :func:`labpipe.camera.load_cameras`; empty when the file has none.
    """

    path: Path
    name: str
    serial: SerialConfig
    regions: Mapping[str, Region]
    rules: tuple[RuleSpec, ...]
    fps: float | None = None
    units: str | None = None
    skeleton: str | None = None
    description: str = ""
    source: SourceConfig | None = None
    cameras: Mapping[str, Camera] = field(default_factory=dict)
    depth_cameras: Mapping[str, Camera] = field(default_factory=dict)

    @property
    def max_lead_ms(self) -> float:
        """How far ahead (ms) the forecaster must predict for these rules."""
        return max((r.lead_ms for r in self.rules), default=0.0)

    def bind(self, skeleton: Skeleton, individuals: Sequence[str] | None = None,
             units: str | None = None, observed: bool = False) -> tuple[BoundRule, ...]:
        """The rules resolved against a stream's skeleton (and checked against its units).

        ``observed=True`` binds every rule at lead 0, on the pose just seen
        (speeds from its last two frames): observed-pose triggering, as
        :func:`labpipe.live.score.compare_triggers` scores it.

        Raises
        ------
        InputError
            Naming this file: a skeleton or units other than the rig's,
            or a rule naming a joint or individual the stream lacks.
        """
        if self.skeleton is not None and skeleton.name != self.skeleton:
            raise InputError(self.path, f"the rules are written for skeleton {self.skeleton}, "
                                        f"the poses are on skeleton {skeleton.name}")
        if self.units is not None and units is not None and units != self.units:
            raise InputError(self.path, f"regions and thresholds are in {self.units}, the poses are in {units}")
        return bind_rules([at_lead_zero(r) for r in self.rules] if observed else self.rules, skeleton, individuals)

    def engine(self, skeleton: Skeleton, fps: float | None = None, individuals: Sequence[str] | None = None,
               units: str | None = None, observed: bool = False) -> RuleEngine:
        """A :class:`~labpipe.live.rules.RuleEngine` for these rules (``fps`` default: the rig's; ``observed``: :meth:`bind`)."""
        rate = fps if fps is not None else self.fps
        if rate is None:
            raise InputError(self.path, "no fps: give the stream's frame rate (the rig file has no 'fps')")
        return RuleEngine(self.bind(skeleton, individuals, units, observed), skeleton, rate)


# ------------------------------------------------------------------ reading
@dataclass(frozen=True)
class _Table:
    """One TOML table being read: its keys, where it is, for messages."""

    data: Mapping[str, Any]
    where: str
    source: str

    def fail(self, problem: str) -> InputError:
        return InputError(self.source, f"{self.where} {problem}")

    def only(self, allowed: Sequence[str]) -> None:
        for key in self.data:
            if key not in allowed:
                close = difflib.get_close_matches(key, allowed, n=1)
                hint = f"; did you mean {close[0]!r}?" if close else ""
                raise self.fail(f"unknown key {key!r} (known: {', '.join(allowed)}){hint}")

    def require(self, key: str) -> Any:
        if key not in self.data:
            raise self.fail(f"is missing {key!r}")
        return self.data[key]

    def number(self, key: str, default: float | None, *, minimum: float | None = None,
               positive: bool = False) -> float | None:
        value = self.data.get(key, default)
        if value is None:
            return None
        ok = not isinstance(value, bool) and isinstance(value, (int, float)) and math.isfinite(value)
        if ok and positive:
            ok = value > 0
        if ok and minimum is not None:
            ok = value >= minimum
        if not ok:
            what = "a positive number" if positive else f"a number >= {minimum:g}" if minimum is not None else "a number"
            raise self.fail(f"{key} must be {what}, found {value!r}")
        return float(value)

    def integer(self, key: str, default: int | None, lo: int, hi: int | None = None) -> int | None:
        value = self.data.get(key, default)
        if value is None:
            return None
        if isinstance(value, bool) or not isinstance(value, int) or value < lo or (hi is not None and value > hi):
            bounds = f"{lo}..{hi}" if hi is not None else f">= {lo}"
            raise self.fail(f"{key} must be an integer {bounds}, found {value!r}")
        return value

    def string(self, key: str, default: str | None, choices: Sequence[str] | None = None) -> str | None:
        value = self.data.get(key, default)
        if value is None:
            return None
        if not isinstance(value, str) or not value.strip():
            raise self.fail(f"{key} must be a non-empty string, found {value!r}")
        if choices is not None and value not in choices:
            raise self.fail(f"{key} must be one of {', '.join(repr(c) for c in choices)}, found {value!r}")
        return value

    def boolean(self, key: str, default: bool) -> bool:
        value = self.data.get(key, default)
        if not isinstance(value, bool):
            raise self.fail(f"{key} must be true or false, found {value!r}")
        return value

    def sub(self, key: str, where: str) -> _Table:
        value = self.data[key]
        if not isinstance(value, dict):
            raise InputError(self.source, f"{where} must be a table, found {type(value).__name__}")
        return _Table(value, where, self.source)


def load_rig(path: str | Path) -> Rig:
    """Read and check a rig file (see the module docstring; reference in ``docs/rigs.md``).

    Parameters
    ----------
    path
        The rig's TOML file.

    Returns
    -------
    Rig
        Regions, rules (joints by name: bind them with :meth:`Rig.bind`),
        serial link, source defaults, and cameras if the file has any.

    Raises
    ------
    InputError
        One line naming the file and the table at fault.
    """
    path = Path(path)
    source = str(path)
    top = _Table(load_toml(path), "top level:", source)
    for key in top.data:
        if key.startswith("cam_"):
            raise top.fail(f"camera table [{key}]: in a rig file cameras go under [cameras.<name>]")
    top.only(_TOP_KEYS)
    schema = top.integer("schema", SCHEMA_VERSION, 1)
    if schema != SCHEMA_VERSION:
        raise top.fail(f"schema {schema} is not supported (this labpipe reads schema {SCHEMA_VERSION})")
    serial = _parse_serial(top.sub("serial", "[serial]") if "serial" in top.data else _Table({}, "[serial]", source))
    src = _parse_source(top.sub("source", "[source]"), path.parent) if "source" in top.data else None
    regions = _parse_regions(top, source)
    rules = _parse_rules(top, regions, source)
    cameras = load_cameras(path, section="cameras") if "cameras" in top.data else {}
    depth = load_cameras(path, section="depth_cameras") if "depth_cameras" in top.data else {}
    return Rig(
        path=path,
        name=top.string("name", path.stem) or path.stem,
        serial=serial,
        regions=regions,
        rules=rules,
        fps=top.number("fps", None, positive=True),
        units=top.string("units", None, UNITS),
        skeleton=top.string("skeleton", None),
        description=str(top.data.get("description", "")),
        source=src,
        cameras=cameras,
        depth_cameras=depth,
    )


def _parse_serial(t: _Table) -> SerialConfig:
    t.only(_SERIAL_KEYS)
    heartbeat = t.number("heartbeat_s", 1.0, minimum=0.0)
    mode = t.string("mode", "binary", SERIAL_MODES)
    ack = t.boolean("ack", False)
    if ack and mode == "text":
        raise t.fail("ack = true needs mode = 'binary' (text lines carry no sequence number to acknowledge)")
    return SerialConfig(
        port=t.string("port", None),
        baudrate=t.integer("baudrate", 115200, 1),
        mode=mode,
        ack=ack,
        heartbeat_s=heartbeat or None,      # 0 switches heartbeats off
        queue_size=t.integer("queue_size", 256, 1),
    )


def _parse_source(t: _Table, folder: Path) -> SourceConfig:
    t.only(_SOURCE_KEYS)
    kind = t.string("kind", None, SOURCE_KINDS)
    if kind is None:
        raise t.fail(f"is missing 'kind' (one of {', '.join(SOURCE_KINDS)})")
    for key, owner in (("host", "udp"), ("port", "udp"), ("session", "replay")):
        if key in t.data and kind != owner:
            raise t.fail(f"{key} is for kind = {owner!r}, this source is {kind!r}")
    port = t.integer("port", None, 1, 65535)
    if kind == "udp" and port is None:
        raise t.fail("kind 'udp' needs a port (1..65535)")
    session = t.string("session", None)
    return SourceConfig(kind=kind, host=t.string("host", DEFAULT_UDP_HOST) or DEFAULT_UDP_HOST, port=port,
                        session=(folder / session) if session is not None else None)


def _parse_regions(top: _Table, source: str) -> dict[str, Region]:
    if "regions" not in top.data:
        return {}
    group = top.sub("regions", "[regions]")
    regions: dict[str, Region] = {}
    for name in group.data:
        regions[name] = _parse_region(name, group.sub(name, f"[regions.{name}]"))
    return regions


def _parse_region(name: str, t: _Table) -> Region:
    shape = t.string("shape", None, tuple(_REGION_KEYS))
    if shape is None:
        raise t.fail(f"is missing 'shape' (one of {', '.join(_REGION_KEYS)})")
    t.only(_REGION_KEYS[shape])
    try:
        if shape == "polygon":
            return PolygonRegion(name, t.require("vertices"), t.string("axes", "xy"))
        if shape == "circle":
            return CircleRegion(name, t.require("centre"), t.require("radius"), t.string("axes", "xy"))
        if shape == "sphere":
            return SphereRegion(name, t.require("centre"), t.require("radius"))
        return BoxRegion(name, t.require("min"), t.require("max"))
    except (ValueError, TypeError) as exc:
        raise t.fail(str(exc)) from None


def _parse_rules(top: _Table, regions: Mapping[str, Region], source: str) -> tuple[RuleSpec, ...]:
    if "rules" not in top.data:
        return ()
    group = top.sub("rules", "[rules]")
    rules = [_parse_rule(name, group.sub(name, f"[rules.{name}]"), k, regions) for k, name in enumerate(group.data)]
    ids: dict[int, str] = {}
    for rule in rules:
        if rule.rule_id in ids:
            raise InputError(source, f"[rules.{rule.name}] rule_id {rule.rule_id} is also the id of "
                                     f"[rules.{ids[rule.rule_id]}] (ids default to the rule's position, from 0: "
                                     "give every rule an explicit rule_id)")
        ids[rule.rule_id] = rule.name
    return tuple(rules)


def _parse_rule(name: str, t: _Table, index: int, regions: Mapping[str, Region]) -> RuleSpec:
    forms = [k for k in ("kind", "all", "any") if k in t.data]
    if len(forms) != 1:
        raise t.fail("needs exactly one of 'kind' (region, speed, angle), 'all' or 'any'"
                     + (f", found {', '.join(forms)}" if forms else ""))
    if forms[0] == "kind":
        kind = t.string("kind", None, tuple(_LEAF_KEYS))
        t.only(_RULE_KEYS + _LEAF_KEYS[kind])
        leaf = {k: v for k, v in t.data.items() if k in _LEAF_KEYS[kind]}
        condition = _parse_leaf(_Table(leaf, t.where, t.source), regions)
    else:
        if "hysteresis" in t.data:
            raise t.fail(f"hysteresis goes on each condition of an {forms[0]!r} rule "
                         "(their quantities have different units)")
        t.only(_RULE_KEYS + (forms[0],))
        condition = _parse_combination(forms[0], t.data[forms[0]], t.where, t.source, regions)
    try:
        return RuleSpec(
            name=name,
            condition=condition,
            channel=t.integer("channel", t.require("channel"), 0, 255),
            action=t.string("action", "pulse", ("pulse", "on", "off")),
            pulse_ms=t.data.get("pulse_ms"),
            rule_id=t.integer("rule_id", index, 0, 255),
            lead_ms=t.number("lead_ms", 0.0, minimum=0.0),
            min_frames=t.integer("min_frames", 1, 1),
            refractory_ms=t.number("refractory_ms", 0.0, minimum=0.0),
            individual=_individual(t),
            source=t.source,
        )
    except (ValueError, TypeError) as exc:
        raise t.fail(str(exc)) from None


def _individual(t: _Table) -> int | str:
    value = t.data.get("individual", 0)
    if isinstance(value, bool) or not isinstance(value, (int, str)) or (isinstance(value, int) and value < 0) \
            or value == "":
        raise t.fail(f"individual must be an index >= 0 or a name, found {value!r}")
    return value


def _parse_combination(kind: str, items: Any, where: str, source: str,
                       regions: Mapping[str, Region]) -> Condition:
    if not isinstance(items, list) or not items:
        raise InputError(source, f"{where} {kind} must be a non-empty list of conditions, found {items!r}")
    parts = []
    for k, item in enumerate(items):
        here = f"{where} {kind}[{k}]"
        if not isinstance(item, dict):
            raise InputError(source, f"{here} must be a table such as {{ kind = \"speed\", ... }}, found {item!r}")
        t = _Table(item, here, source)
        forms = [f for f in ("kind", "all", "any") if f in item]
        if len(forms) != 1:
            raise t.fail("needs exactly one of 'kind' (region, speed, angle), 'all' or 'any'")
        if forms[0] == "kind":
            parts.append(_parse_leaf(t, regions))
        else:
            t.only((forms[0],))
            parts.append(_parse_combination(forms[0], item[forms[0]], here, source, regions))
    return AllOf(tuple(parts)) if kind == "all" else AnyOf(tuple(parts))


def _parse_leaf(t: _Table, regions: Mapping[str, Region]) -> Condition:
    kind = t.string("kind", None, tuple(_LEAF_KEYS))
    t.only(_LEAF_KEYS[kind])
    joint = t.string("joint", None)
    if joint is None:
        raise t.fail("is missing 'joint'")
    hysteresis = t.number("hysteresis", 0.0, minimum=0.0)
    try:
        if kind == "region":
            region_name = t.string("region", None)
            if region_name is None:
                raise t.fail("is missing 'region'")
            if region_name not in regions:
                known = ", ".join(regions) or "none defined"
                raise t.fail(f"region {region_name!r} is not defined (regions: {known})")
            return RegionCondition(regions[region_name], joint, t.boolean("inside", True), hysteresis)
        above = t.number("above", None)
        below = t.number("below", None)
        if kind == "speed":
            return SpeedCondition(joint, above, below, hysteresis)
        child = t.string("child", None)
        if child is None:
            raise t.fail("is missing 'child' (the joint at the end of the second bone)")
        return AngleCondition(joint, child, above, below, hysteresis)
    except (ValueError, TypeError) as exc:
        raise t.fail(str(exc)) from None
