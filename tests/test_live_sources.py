"""Live pose sources: message parsing, localhost-only UDP, gaps and garbage counted, replay pacing."""

from __future__ import annotations

import io
import json
import socket
import threading
import time

import numpy as np
import pytest

from labpipe.errors import LabpipeError
from labpipe.live.sources import ReplaySource, StdinSource, UdpSource, parse_message
from labpipe.session import Session
from labpipe.skeleton import load_skeleton


def test_parse_json_pose_with_missing_joint_and_likelihood():
    pose, frame, t = parse_message(json.dumps({"frame": 7, "time": 1.5, "pose": [[1, 2], None, [3, 4]]}), 1, 3, 2)
    assert frame == 7 and t == 1.5
    assert pose.shape == (1, 3, 2) and np.isnan(pose[0, 1]).all()
    pose, _, _ = parse_message(json.dumps({"pose": [[1, 2, 0.9], [3, 4, 0.1], [5, 6, 0.95]]}), 1, 3, 2, min_confidence=0.5)
    assert np.isnan(pose[0, 1]).all() and pose[0, 2].tolist() == [5, 6]


def test_parse_multi_animal_and_number_lines():
    pose, _, _ = parse_message(json.dumps({"poses": [[[1, 2, 3]], [[4, 5, 6]]]}), 2, 1, 3)
    assert pose[:, 0].tolist() == [[1, 2, 3], [4, 5, 6]]
    pose, frame, _ = parse_message("1 2 3, 4 5 6", 1, 2, 3)
    assert frame is None and pose.reshape(-1).tolist() == [1, 2, 3, 4, 5, 6]


@pytest.mark.parametrize("bad, why", [
    ("{not json", "not JSON"),
    ('{"pose": [[1, 2]]}', "expected 3 joint rows"),
    ('{"pose": [[1], [2], [3]]}', "expected 2 numbers"),
    ('{"pose": [["a", 1], [1, 2], [1, 2]]}', "not a number"),
    ('{"frame": -1, "pose": [[1, 2], [1, 2], [1, 2]]}', "non-negative integer"),
    ('{"nothing": 1}', "no 'pose'"),
    ("1 2 3", "expected 6 numbers"),
    ("", "empty"),
])
def test_parse_rejects_with_reason(bad, why):
    with pytest.raises(ValueError, match=why):
        parse_message(bad, 1, 3, 2)


def test_stdin_counts_garbage_and_gaps_and_goes_on():
    lines = "\n".join([
        json.dumps({"frame": 0, "pose": [[0, 0], [1, 1]]}),
        "garbage here",
        json.dumps({"frame": 1, "pose": [[0, 0], [1, 1]]}),
        json.dumps({"frame": 4, "pose": [[0, 0], [1, 1]]}),  # 2 and 3 never came
        json.dumps({"frame": 4, "pose": [[0, 0], [1, 1]]}),  # repeated
        '{"frame": 5, "pose": [[0, 0]',  # truncated
        json.dumps({"frame": 6, "pose": [[0, 0], [1, 1]]}),
    ])
    problems = []
    frames = list(StdinSource(io.StringIO(lines), 1, 2, 2, on_problem=problems.append))
    assert [f.index for f in frames] == [0, 1, 4, 6]
    assert sum(p.dropped_frames for p in problems) == 3  # 2 and 3 never came, 5 came broken
    assert len(problems) == 5
    assert "stdin:2" in problems[0].where and "not a number line" in problems[0].problem


def test_udp_refuses_remote_bind_without_permission():
    with pytest.raises(LabpipeError, match="--allow-remote"):
        UdpSource("0.0.0.0", 0, 1, 2, 2)


def test_udp_receives_on_localhost():
    problems = []
    src = UdpSource("127.0.0.1", 0, 1, 2, 3, on_problem=problems.append, idle_timeout_s=0.5)
    addr = src.address
    got = []

    def consume():
        for f in src:
            got.append(f)
            if len(got) == 3:
                break

    th = threading.Thread(target=consume)
    th.start()
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    for n in range(3):
        tx.sendto(b"\xff\xfe broken", addr)
        tx.sendto(json.dumps({"frame": n, "pose": [[n, 0, 0], [0, n, 0]]}).encode(), addr)
    th.join(5)
    src.close()
    tx.close()
    assert [f.index for f in got] == [0, 1, 2]
    assert got[2].pose[0, 1, 1] == 2
    assert len(problems) == 3 and all("skipped message" in p.problem for p in problems)


def test_replay_paces_frames_and_keeps_all():
    skel = load_skeleton("liex-mouse")
    kp = np.zeros((20, 1, skel.n_joints, 3))
    s = Session(keypoints=kp, skeleton=skel, fps=25.0, units="mm")
    t0 = time.perf_counter_ns()
    frames = list(ReplaySource(s, rate_hz=200.0))
    took = (time.perf_counter_ns() - t0) / 1e9
    assert [f.index for f in frames] == list(range(20))
    assert 19 / 200 - 0.002 <= took < 19 / 200 + 0.1
    lateness = np.array([f.t_recv_ns - f.due_ns for f in frames]) / 1e6
    assert (lateness >= 0).all() and np.median(lateness) < 1.0
