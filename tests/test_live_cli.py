"""labpipe live end to end: replay -> forecaster -> rules -> serial -> emulated controller, and its faults."""

from __future__ import annotations

import io
import json
import threading
import time
from pathlib import Path

import pytest
import torch
from click.testing import CliRunner

from cli.main import main
from labpipe.bundle import Bundle, save_bundle
from labpipe.demo import sample_path
from labpipe.errors import LabpipeError
from labpipe.io.registry import read
from labpipe.live.app import LiveOptions, run_live
from labpipe.live.emulator import ControllerEmulator
from labpipe.live.eventlog import read_event_log
from labpipe.live.protocol import MsgType
from labpipe.models import build_model
from labpipe.session import write_session
from labpipe.skeleton import load_skeleton

RIG = """
schema = 1
name = "test-rig"
fps = 25.0
units = "mm"
skeleton = "liex-mouse"

[serial]
{port}
ack = true
heartbeat_s = 0.2

[regions.west]
shape = "polygon"
vertices = [[-400.0, -400.0], [-150.0, -400.0], [-150.0, 400.0], [-400.0, 400.0]]

[rules.west]
kind = "region"
region = "west"
joint = "body_4"
lead_ms = 120
hysteresis = 5.0
channel = 1
action = "pulse"
pulse_ms = 5

[rules.fast]
kind = "speed"
joint = "body_4"
above = 60.0
hysteresis = 20.0
lead_ms = 0
channel = 2
pulse_ms = 5
"""


def write_rig(tmp: Path, port: str | None) -> Path:
    p = tmp / "rig.toml"
    p.write_text(RIG.format(port=f'port = "{port}"' if port else ""))
    return p


@pytest.fixture(scope="module")
def assets(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("live")
    skel = load_skeleton("liex-mouse")
    torch.manual_seed(0)
    model = build_model("hmr", input_size=8, hidden_size=8)
    bundle = Bundle(kind="hmr", model_config=model.config, features={"kind": "liex_transport", "species": "mouse"},
                    skeleton_toml=skel.to_toml(), experiment={"windows": {"input": 12}}, fps=25.0,
                    state_dict=model.state_dict())
    save_bundle(bundle, tmp / "bundle")
    session = read(sample_path("liex_mouse_S2.txt"), format="liex", skeleton="liex-mouse")
    write_session(session, tmp / "mouse.h5")
    fish = read(sample_path("liex_fish_S6_first600.txt"), format="liex", skeleton="liex-fish")
    write_session(fish, tmp / "fish.h5")
    return tmp


def test_replay_through_the_emulator_delivers_every_firing(assets, tmp_path):
    port = tmp_path / "ttyLAB"
    with ControllerEmulator(port, ack=True) as emu:
        opts = LiveOptions(model=assets / "bundle", replay=assets / "mouse.h5", rate_hz=None, port=str(port),
                           log=tmp_path / "log.h5", max_frames=400)
        stats, log_path = run_live(write_rig(tmp_path, None), opts, echo=lambda s: None)
        emu.wait_for(stats.firings, 2.0, kind=MsgType.TRIGGER)
        triggers = emu.triggers()
    log = read_event_log(log_path)
    assert stats.frames == 400 and len(log["frames"]) == 400
    assert stats.firings > 0 and len(log["firings"]) == stats.firings
    assert [t.message.seq for t in triggers] == log["firings"]["seq"].tolist()
    sent = log["serial"][log["serial"]["kind"] == b"trigger"]
    assert set(sent["status"].tolist()) == {b"sent"}
    acked = log["serial"][log["serial"]["status"] == b"acked"]
    assert len(acked) == stats.firings
    assert (log["frames"]["forecast"][11:] == 1).all() and (log["frames"]["forecast"][:11] == 0).all()


def test_port_absent_refused_or_waited_for(assets, tmp_path):
    port = tmp_path / "ttyLATE"
    opts = LiveOptions(model=assets / "bundle", replay=assets / "mouse.h5", rate_hz=None, port=str(port),
                       log=tmp_path / "a.h5", max_frames=30)
    with pytest.raises(LabpipeError, match="wait-for-port"):
        run_live(write_rig(tmp_path, None), opts, echo=lambda s: None)
    assert not (tmp_path / "a.h5").exists()  # refused before anything was written
    emu = ControllerEmulator(port, ack=False)
    timer = threading.Timer(0.3, emu.start)
    timer.start()
    try:
        opts = LiveOptions(model=assets / "bundle", replay=assets / "mouse.h5", rate_hz=None, port=str(port),
                           log=tmp_path / "b.h5", max_frames=30, wait_for_port=True)
        stats, log_path = run_live(write_rig(tmp_path, None), opts, echo=lambda s: None)
    finally:
        timer.join()
        emu.close()
    statuses = read_event_log(log_path)["serial"]["status"].tolist()
    assert b"waiting" in statuses and b"reconnected" in statuses and stats.frames == 30


def test_unplugged_mid_run_loop_goes_on_and_reconnects(assets, tmp_path):
    port = tmp_path / "ttyPULL"
    emu = ControllerEmulator(port, ack=False).start()
    t_replug = []

    def pull_and_replug():
        time.sleep(0.5)
        emu.unplug()
        time.sleep(0.5)
        emu.replug()
        t_replug.append(time.perf_counter_ns())

    th = threading.Thread(target=pull_and_replug)
    opts = LiveOptions(model=assets / "bundle", replay=assets / "mouse.h5", rate_hz=200.0, port=str(port),
                       log=tmp_path / "log.h5", max_frames=400, pose_lead_ms=40)
    th.start()
    try:
        stats, log_path = run_live(write_rig(tmp_path, None), opts, echo=lambda s: None)
    finally:
        th.join()
        emu.close()
    log = read_event_log(log_path)
    assert stats.frames == 400 and len(log["frames"]) == 400  # no frame lost to the outage
    se = log["serial"]
    lost = se[se["status"] == b"port-lost"]
    back = se[se["status"] == b"reconnected"]
    assert len(lost) == 1 and len(back) == 1
    assert (se["status"] == b"failed").sum() > 0  # poses sent while unplugged, each logged
    assert (back["t_enqueued_ns"][0] if back["t_written_ns"][0] == 0 else back["t_written_ns"][0]) - t_replug[0] < 1e9
    after = se[(se["kind"] == b"pose") & (se["status"] == b"sent") & (se["t_written_ns"] > t_replug[0])]
    assert len(after) > 10


def test_garbage_on_stdin_is_counted_and_skipped(assets, tmp_path):
    session = read(assets / "mouse.h5")
    lines = []
    for t in range(40):
        lines.append(json.dumps({"frame": t, "pose": session.keypoints[t, 0].tolist()}))
        if t % 10 == 3:
            lines.append("%%% garbage")
        if t % 10 == 7:
            lines.append(lines[-1][: len(lines[-1]) // 2])  # truncated
    opts = LiveOptions(model=assets / "bundle", stdin=True, dry_run=True, log=tmp_path / "log.h5",
                       stdin_stream=io.StringIO("\n".join(lines)))
    stats, log_path = run_live(write_rig(tmp_path, None), opts, echo=lambda s: None)
    log = read_event_log(log_path)
    assert stats.frames == 40 and len(log["problems"]) == 8


def test_bundle_for_another_skeleton_refused_before_start(assets, tmp_path):
    opts = LiveOptions(model=assets / "bundle", replay=assets / "fish.h5", dry_run=True, log=tmp_path / "log.h5")
    with pytest.raises(LabpipeError, match="not the one the model was trained on"):
        run_live(write_rig(tmp_path, None), opts, echo=lambda s: None)
    assert not (tmp_path / "log.h5").exists()


def test_cli_dry_run_evaluate_and_info(assets, tmp_path):
    rig = write_rig(tmp_path, None)
    r = CliRunner().invoke(main, ["live", "--rig", str(rig), "--model", str(assets / "bundle"), "--replay",
                                  str(assets / "mouse.h5"), "--rate", "fast", "--dry-run", "--frames", "100",
                                  "--log", str(tmp_path / "log.h5")])
    assert r.exit_code == 0, r.output
    assert "frames: 100" in r.output
    r = CliRunner().invoke(main, ["info", str(tmp_path / "log.h5")])
    assert r.exit_code == 0 and "firings:" in r.output
    r = CliRunner().invoke(main, ["live", "--rig", str(rig), "--model", str(assets / "bundle"), "--replay",
                                  str(assets / "mouse.h5"), "--evaluate"])
    assert r.exit_code == 0, r.output
    assert "| west | hmr | 120 |" in r.output and "| west | observed | 0 |" in r.output
    r = CliRunner().invoke(main, ["live", "--rig", str(rig), "--model", str(assets / "bundle"), "--udp",
                                  "0.0.0.0:0", "--dry-run", "--log", str(tmp_path / "u.h5")])
    assert r.exit_code == 1 and "--allow-remote" in r.output
    assert not (tmp_path / "u.h5").exists()


@pytest.mark.parametrize("predictor", ["observed", "kalman"])
def test_fast_replay_fires_as_the_offline_scoring(assets, tmp_path, predictor):
    """A replay at any rate keeps the recording's clock, and --predictor observed is the rules at lead 0:
    the live loop's firings are the offline scoring's, frame for frame."""
    from labpipe.live.app import evaluate_replay

    rig = write_rig(tmp_path, None).read_text().replace("lead_ms = 0\n", "lead_ms = 0\nrefractory_ms = 400\n")
    rig = rig.replace("hysteresis = 5.0\n", "hysteresis = 5.0\nrefractory_ms = 1000\n")
    (tmp_path / "rig.toml").write_text(rig)
    opts = LiveOptions(predictor=predictor, replay=assets / "mouse.h5", rate_hz=None, dry_run=True,
                       log=tmp_path / "log.h5")
    stats, log_path = run_live(tmp_path / "rig.toml", opts, echo=lambda s: None)
    _, rows = evaluate_replay(tmp_path / "rig.toml", None, assets / "mouse.h5")
    fired = read_event_log(log_path)["firings"]
    names = {"west": 0, "fast": 1}  # rule ids in file order
    for row in rows:
        if row.trigger == predictor:
            assert row.score.n_fires == int((fired["rule_id"] == names[row.rule]).sum()) > 0, row
