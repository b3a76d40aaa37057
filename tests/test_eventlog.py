"""Event log: tables, summary, refusal to overwrite, and what survives a kill -9."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from labpipe.errors import InputError
from labpipe.live.eventlog import EventLog, read_event_log, serial_latency_ms, summarize_event_log


def test_tables_and_summary(tmp_path: Path):
    with EventLog(tmp_path / "log.h5", {"source": "replay", "predictor": "hmr", "rules": {"1": "enter"}}) as log:
        for i in range(5):
            log.frame(i, 1000 * i, 1000 * i + 10, 1000 * i + 20, 1000 * i + 30, i > 1, i == 3, int(i == 4))
            log.serial(i, "pose", "sent", 1000 * i + 15, 1000 * i + 500_000, i, "")
        log.firing(4, 4020, 1, 200.0, 2, "pulse", 10, 4)
        log.problem(5, "udp", "skipped message: not JSON", 0)
    data = read_event_log(tmp_path / "log.h5")
    assert len(data["frames"]) == 5 and data["frames"]["overrun"].sum() == 1
    np.testing.assert_allclose(serial_latency_ms(data["frames"], data["serial"]), 0.5)
    text = "\n".join(summarize_event_log(data))
    assert "frames: 5" in text and "1 overruns" in text and "enter 1" in text
    assert "serial bytes written: p50 0.500 ms" in text and "not JSON" in text
    assert "ready for the next pose (writer, work ahead): p50 0.000 ms" in text  # 10 ns
    with pytest.raises(InputError, match="already exists"):
        EventLog(tmp_path / "log.h5")


def test_not_an_event_log(tmp_path: Path):
    p = tmp_path / "x.h5"
    p.write_bytes(b"nope")
    with pytest.raises(InputError, match="cannot read as an event log"):
        read_event_log(p)


WRITER = """
import sys, time
from labpipe.live.eventlog import EventLog
log = EventLog(sys.argv[1], flush_s=0.1)
i = 0
while True:
    log.frame(i, i, i, i, i, True, False, 0)
    i += 1
    if i == 200:
        print("go", flush=True)
    time.sleep(0.0005)
"""


def test_kill_9_loses_at_most_the_last_flush(tmp_path: Path):
    path = tmp_path / "crash.h5"
    proc = subprocess.Popen([sys.executable, "-c", WRITER, str(path)], stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "go"
    time.sleep(0.6)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    frames = read_event_log(path)["frames"]
    assert len(frames) > 200  # rows written after "go" were flushed before the kill
    np.testing.assert_array_equal(frames["index"], np.arange(len(frames)))  # no torn rows
