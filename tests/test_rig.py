"""Rig files: parsing, defaults, one-line errors naming the table and key, binding to a skeleton."""

from __future__ import annotations

from pathlib import Path

import pytest

from labpipe.errors import InputError
from labpipe.live.rules import (
    AllOf,
    AnyOf,
    BoxRegion,
    CircleRegion,
    PolygonRegion,
    RegionCondition,
    RuleEngine,
    SpeedCondition,
    SphereRegion,
)
from labpipe.rig import load_rig
from labpipe.skeleton import load_skeleton

REPO = Path(__file__).resolve().parents[1]
EXAMPLES = sorted((REPO / "rigs" / "examples").glob("*.toml"))

GOOD = """
name = "test-rig"
description = "everything"
fps = 25.0
units = "mm"
skeleton = "liex-mouse"

[serial]
port = "/dev/ttyACM0"
baudrate = 57600
mode = "text"
ack = false
heartbeat_s = 0.5
queue_size = 8

[source]
kind = "replay"
session = "data/S2.h5"

[regions.strip]
shape = "polygon"
vertices = [[0, 0], [10, 0], [10, 5], [0, 5]]

[regions.disc]
shape = "circle"
axes = "xz"
centre = [1.0, 2.0]
radius = 3.0

[regions.ball]
shape = "sphere"
centre = [0.0, 0.0, -850.0]
radius = 30.0

[regions.raised]
shape = "box"
min = [-250, -220, -825]
max = [50, 250, -700]

[rules.enter]
kind = "region"
region = "strip"
joint = "body_4"
lead_ms = 200
hysteresis = 10.0
min_frames = 2
refractory_ms = 1000
channel = 1
action = "pulse"
pulse_ms = 50

[rules.fast]
rule_id = 9
kind = "speed"
joint = "body_0"
above = 150.0
individual = "mouse"
channel = 2
action = "on"

[rules.combo]
channel = 3
action = "off"
any = [
    { kind = "angle", joint = "body_2", child = "body_3", below = 150.0 },
    { all = [ { kind = "region", region = "disc", joint = "body_1", inside = false },
              { kind = "speed", joint = "body_1", below = 5.0, hysteresis = 2.0 } ] },
]

[cameras.top]
size = [1280, 1024]
matrix = [[1000.0, 0.0, 640.0], [0.0, 1000.0, 512.0], [0.0, 0.0, 1.0]]
distortions = [0.0, 0.0, 0.0, 0.0, 0.0]
rotation = [0.0, 0.0, 0.0]
translation = [0.0, 0.0, 0.0]
"""


def write(tmp_path: Path, text: str, name: str = "rig.toml") -> Path:
    p = tmp_path / name
    p.write_text(text, encoding="utf-8")
    return p


def test_good_rig_every_section(tmp_path):
    rig = load_rig(write(tmp_path, GOOD))
    assert (rig.name, rig.fps, rig.units, rig.skeleton, rig.description) == \
        ("test-rig", 25.0, "mm", "liex-mouse", "everything")
    s = rig.serial
    assert (s.port, s.baudrate, s.mode, s.ack, s.heartbeat_s, s.queue_size) == ("/dev/ttyACM0", 57600, "text", False,
                                                                                0.5, 8)
    assert rig.source.kind == "replay" and rig.source.session == tmp_path / "data" / "S2.h5"
    assert [type(r) for r in rig.regions.values()] == [PolygonRegion, CircleRegion, SphereRegion, BoxRegion]
    assert rig.regions["disc"].axis_index == (0, 2)
    enter, fast, combo = rig.rules
    assert (enter.name, enter.rule_id, enter.lead_ms, enter.min_frames, enter.refractory_ms, enter.channel,
            enter.action, enter.pulse_ms) == ("enter", 0, 200.0, 2, 1000.0, 1, "pulse", 50)
    assert isinstance(enter.condition, RegionCondition) and enter.condition.hysteresis == 10.0
    assert enter.condition.region is rig.regions["strip"]
    assert (fast.rule_id, fast.individual, fast.pulse_ms) == (9, "mouse", 0)
    assert isinstance(fast.condition, SpeedCondition) and fast.condition.above == 150.0
    assert combo.rule_id == 2 and isinstance(combo.condition, AnyOf)
    assert isinstance(combo.condition.conditions[1], AllOf)
    assert rig.max_lead_ms == 200.0
    assert list(rig.cameras) == ["top"] and rig.depth_cameras == {}
    sk = load_skeleton("liex-mouse")
    bound = rig.bind(sk, individuals=["mouse"], units="mm")
    assert [b.individual for b in bound] == [0, 0, 0]
    assert isinstance(rig.engine(sk, individuals=["mouse"]), RuleEngine)


def test_defaults(tmp_path):
    rig = load_rig(write(tmp_path, "", "bare.toml"))
    assert rig.name == "bare" and rig.fps is None and rig.source is None and rig.rules == () and rig.regions == {}
    s = rig.serial
    assert (s.port, s.baudrate, s.mode, s.ack, s.heartbeat_s, s.queue_size) == (None, 115200, "binary", False, 1.0, 256)
    off = load_rig(write(tmp_path, "[serial]\nheartbeat_s = 0\n")).serial
    assert off.heartbeat_s is None
    udp = load_rig(write(tmp_path, '[source]\nkind = "udp"\nport = 9870\n')).source
    assert (udp.host, udp.port) == ("127.0.0.1", 9870)


@pytest.mark.parametrize("path", EXAMPLES, ids=lambda p: p.name)
def test_examples_load_and_bind(path):
    rig = load_rig(path)
    assert rig.rules and rig.skeleton and rig.units and rig.fps
    bound = rig.bind(load_skeleton(rig.skeleton), units=rig.units)
    assert len(bound) == len(rig.rules)


def test_examples_are_the_documented_ones():
    assert {p.name for p in EXAMPLES} >= {"mouse_region.toml", "fish_speed.toml"}


RULE = '[regions.z]\nshape = "circle"\ncentre = [0, 0]\nradius = 5\n[rules.r]\n'
LEAF = RULE + 'kind = "region"\nregion = "z"\njoint = "body_0"\nchannel = 1\npulse_ms = 10\n'

BAD = [
    ("schema = 2\n", "top level: schema 2 is not supported"),
    ("colour = 1\n", "top level: unknown key 'colour'"),
    ("[cam_0]\nname = 'a'\n", "cameras go under [cameras.<name>]"),
    ("fps = -25\n", "fps must be a positive number, found -25"),
    ("units = 'inch'\n", "units must be one of"),
    ("serial = 3\n", "[serial] must be a table"),
    ("[serial]\nbaud = 9600\n", "[serial] unknown key 'baud' (known: port, baudrate, mode, ack, heartbeat_s, "
                                "queue_size); did you mean 'baudrate'?"),
    ("[serial]\nbaudrate = 'fast'\n", "[serial] baudrate must be an integer >= 1, found 'fast'"),
    ("[serial]\nmode = 'ascii'\n", "[serial] mode must be one of 'binary', 'text', found 'ascii'"),
    ("[serial]\nack = 1\n", "[serial] ack must be true or false, found 1"),
    ("[serial]\nheartbeat_s = -1\n", "[serial] heartbeat_s must be a number >= 0, found -1"),
    ("[serial]\nmode = 'text'\nack = true\n", "[serial] ack = true needs mode = 'binary'"),
    ("[source]\nport = 1\n", "[source] is missing 'kind'"),
    ("[source]\nkind = 'udp'\n", "[source] kind 'udp' needs a port"),
    ("[source]\nkind = 'udp'\nport = 70000\n", "[source] port must be an integer 1..65535, found 70000"),
    ("[source]\nkind = 'stdin'\nhost = 'x'\n", "[source] host is for kind = 'udp', this source is 'stdin'"),
    ("[source]\nkind = 'tcp'\n", "[source] kind must be one of 'replay', 'udp', 'stdin', found 'tcp'"),
    ("[regions.z]\nradius = 1\n", "[regions.z] is missing 'shape'"),
    ("[regions.z]\nshape = 'star'\n", "[regions.z] shape must be one of 'polygon', 'circle', 'sphere', 'box'"),
    ("[regions.z]\nshape = 'polygon'\nvertices = [[0, 0], [1, 1]]\n", "[regions.z] vertices must be at least 3 points"),
    ("[regions.z]\nshape = 'polygon'\n", "[regions.z] is missing 'vertices'"),
    ("[regions.z]\nshape = 'circle'\ncentre = [0, 0]\nradius = -1\n", "[regions.z] radius must be a positive number"),
    ("[regions.z]\nshape = 'circle'\ncenter = [0, 0]\nradius = 1\n", "[regions.z] unknown key 'center' "
                                                                     "(known: shape, axes, centre, radius); did you mean 'centre'?"),
    ("[regions.z]\nshape = 'circle'\ncentre = [0, 0]\nradius = 1\naxes = 'xw'\n", "[regions.z] axes must be 2 different"),
    ("[regions.z]\nshape = 'sphere'\ncentre = [0, 0, 0]\nradius = 1\naxes = 'xy'\n", "[regions.z] unknown key 'axes'"),
    ("[regions.z]\nshape = 'box'\nmin = [0, 0, 0]\nmax = [1, 1, 0]\n", "[regions.z] min must be below max"),
    (RULE + "channel = 1\n", "[rules.r] needs exactly one of 'kind' (region, speed, angle), 'all' or 'any'"),
    (RULE + "kind = 'region'\nall = []\n", "found kind, all"),
    (RULE + "kind = 'position'\n", "[rules.r] kind must be one of 'region', 'speed', 'angle'"),
    (LEAF.replace('region = "z"', 'region = "nest"'), "[rules.r] region 'nest' is not defined (regions: z)"),
    (LEAF.replace('joint = "body_0"\n', ""), "[rules.r] is missing 'joint'"),
    (LEAF.replace("channel = 1\n", ""), "[rules.r] is missing 'channel'"),
    (LEAF.replace("channel = 1", "channel = 300"), "[rules.r] channel must be an integer 0..255, found 300"),
    (LEAF.replace("pulse_ms = 10\n", ""), "[rules.r] action 'pulse' needs pulse_ms"),
    (LEAF + "action = 'on'\n", "[rules.r] pulse_ms is for action 'pulse' only"),
    (LEAF + "action = 'toggle'\n", "[rules.r] action must be one of 'pulse', 'on', 'off'"),
    (LEAF.replace("pulse_ms = 10", "pulse_ms = 2.5"), "[rules.r] pulse_ms must be an integer 1..65535, found 2.5"),
    (LEAF + "lead_ms = -5\n", "[rules.r] lead_ms must be a number >= 0, found -5"),
    (LEAF + "lead_ms = 40000\n", "[rules.r] lead_ms must be at most 32767"),
    (LEAF + "refractory_ms = 'long'\n", "[rules.r] refractory_ms must be a number >= 0, found 'long'"),
    (LEAF + "min_frames = 0\n", "[rules.r] min_frames must be an integer >= 1, found 0"),
    (LEAF + "individual = -1\n", "[rules.r] individual must be an index >= 0 or a name, found -1"),
    (LEAF + "rule_id = 256\n", "[rules.r] rule_id must be an integer 0..255, found 256"),
    (LEAF + "hysteresis = -1\n", "[rules.r] hysteresis must be a number >= 0, found -1"),
    (LEAF + "above = 3\n", "[rules.r] unknown key 'above'"),
    (LEAF + "inside = 'yes'\n", "[rules.r] inside must be true or false"),
    (RULE + "kind = 'speed'\njoint = 'a'\nchannel = 1\npulse_ms = 1\n", "[rules.r] give exactly one of 'above' and 'below'"),
    (RULE + "kind = 'speed'\njoint = 'a'\nabove = 5\nhysteresis = 5\nchannel = 1\npulse_ms = 1\n",
     "[rules.r] hysteresis 5 must be smaller than the threshold"),
    (RULE + "kind = 'angle'\njoint = 'a'\nbelow = 5\nchannel = 1\npulse_ms = 1\n", "[rules.r] is missing 'child'"),
    (RULE + "channel = 1\npulse_ms = 1\nall = []\n", "[rules.r] all must be a non-empty list of conditions"),
    (RULE + "channel = 1\npulse_ms = 1\nall = [1]\n", "[rules.r] all[0] must be a table"),
    (RULE + "channel = 1\npulse_ms = 1\nany = [{ kind = 'speed', joint = 'a', above = 1, colour = 2 }]\n",
     "[rules.r] any[0] unknown key 'colour'"),
    (RULE + "channel = 1\npulse_ms = 1\nany = [{ all = [{ kind = 'speed', joint = 'a' }] }]\n",
     "[rules.r] any[0] all[0] give exactly one of 'above' and 'below'"),
    (RULE + "channel = 1\npulse_ms = 1\nhysteresis = 2\nall = [{ kind = 'speed', joint = 'a', above = 5 }]\n",
     "[rules.r] hysteresis goes on each condition of an 'all' rule"),
    (LEAF + "[rules.s]\nkind = 'speed'\njoint = 'a'\nabove = 1\nchannel = 1\npulse_ms = 1\nrule_id = 0\n",
     "[rules.s] rule_id 0 is also the id of [rules.r]"),
    ("[cameras.top]\nsize = [10, 10]\n", "[cameras.top]"),
    ("name = 'unterminated\n", "not valid TOML"),
]


@pytest.mark.parametrize("text, message", BAD, ids=[m[:40] for _, m in BAD])
def test_bad_rig_files_give_one_line_messages(tmp_path, text, message):
    path = write(tmp_path, text)
    with pytest.raises(InputError) as err:
        load_rig(path)
    text = str(err.value)
    assert "\n" not in text
    assert text.startswith(str(path))
    assert message in text, text


def test_missing_file(tmp_path):
    with pytest.raises(InputError, match="does not exist"):
        load_rig(tmp_path / "nope.toml")


def test_bind_errors(tmp_path):
    rig = load_rig(write(tmp_path, GOOD.replace('joint = "body_4"', 'joint = "snout"')))
    sk = load_skeleton("liex-mouse")
    with pytest.raises(InputError) as err:
        rig.bind(sk, individuals=["mouse"])
    assert str(err.value) == (f"{tmp_path / 'rig.toml'}: [rules.enter] joint 'snout' is not in skeleton liex-mouse "
                              "(joints: body_0, body_1, body_2, body_3, body_4)")
    rig = load_rig(write(tmp_path, GOOD))
    with pytest.raises(InputError, match="written for skeleton liex-mouse, the poses are on skeleton liex-fish"):
        rig.bind(load_skeleton("liex-fish"))
    with pytest.raises(InputError, match="regions and thresholds are in mm, the poses are in px"):
        rig.bind(sk, individuals=["mouse"], units="px")
    with pytest.raises(InputError, match=r"\[rules.fast\] individual 'mouse' is unknown"):
        rig.bind(sk)
    with pytest.raises(InputError, match="no fps"):
        load_rig(write(tmp_path, "")).engine(sk)
