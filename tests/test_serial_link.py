"""SerialLink against the controller emulator, through a real pseudo-terminal."""

from __future__ import annotations

import statistics
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import serial

from labpipe.errors import LabpipeError
from labpipe.live.emulator import ControllerEmulator
from labpipe.live.protocol import Action, MsgType
from labpipe.live.serial_link import LinkEvent, SerialLink

WAIT = 2.0  # generous upper bound for things that normally take milliseconds (shared CPUs)


class EventLog:
    """A thread-safe on_event that tests can wait on."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self.events: list[LinkEvent] = []

    def __call__(self, event: LinkEvent) -> None:
        with self._cond:
            self.events.append(event)
            self._cond.notify_all()

    def of(self, kind: str | None = None, status: str | None = None) -> list[LinkEvent]:
        with self._cond:
            return [e for e in self.events if (kind is None or e.kind == kind)
                    and (status is None or e.status == status)]

    def wait(self, pred: Callable[[], bool], timeout: float = WAIT) -> bool:
        with self._cond:
            return self._cond.wait_for(pred, timeout=timeout)

    def wait_count(self, n: int, kind: str | None = None, status: str | None = None,
                   timeout: float = WAIT) -> bool:
        return self.wait(lambda: len(self.of(kind, status)) >= n, timeout)


@pytest.fixture
def port_path(tmp_path: Path) -> Path:
    return tmp_path / "ttyLABPIPE"


@pytest.fixture
def emu(port_path: Path):
    with ControllerEmulator(port_path) as e:
        yield e


@pytest.fixture
def log() -> EventLog:
    return EventLog()


def make_link(path: Path, log: EventLog, **kw) -> SerialLink:
    kw.setdefault("heartbeat_s", None)
    return SerialLink(str(path), on_event=log, **kw)


# ---- the pty itself ----------------------------------------------------------


def test_pty_passes_every_byte_value_both_ways(port_path):
    data = bytes(range(256)) * 4
    with ControllerEmulator(port_path, record_raw=True) as em:
        with serial.Serial(str(port_path), 115200, timeout=0.2, write_timeout=1) as s:
            s.write(data)
            assert em.wait_for_raw(len(data), WAIT) and em.raw == data
            em.write(data)
            got = b""
            deadline = time.monotonic() + WAIT
            while len(got) < len(data) and time.monotonic() < deadline:
                got += s.read(len(data) - len(got))
            assert got == data


# ---- messages ------------------------------------------------------------------


def test_messages_arrive_in_order_with_their_payloads(emu, port_path, log, rng):
    poses = [rng.normal(size=(10, 3)) for _ in range(5)]
    with make_link(port_path, log) as link:
        seqs = []
        for i in range(40):
            seqs.append(link.send_trigger(i % 7, i % 4, "pulse", 1 + i, lead_ms=-i, frame=1000 + i))
            if i % 8 == 0:
                seqs.append(link.send_pose(poses[i // 8], frame=1000 + i))
        assert emu.wait_for(len(seqs), WAIT)
        assert log.wait_count(len(seqs), status="sent")
    got = [r.message for r in emu.messages]
    assert [m.seq for m in got] == seqs == list(range(len(seqs)))
    triggers = [m for m in got if m.kind is MsgType.TRIGGER]
    assert [(m.rule_id, m.channel, m.action, m.pulse_ms, m.lead_ms) for m in triggers] == [
        (i % 7, i % 4, Action.PULSE, 1 + i, -i) for i in range(40)]
    for m, p in zip([m for m in got if m.kind is MsgType.POSE], poses):
        np.testing.assert_array_equal(m.positions, p.astype(np.float32))
    sent = log.of(status="sent")
    assert [e.seq for e in sent] == seqs
    assert all(0 < e.t_enqueued_ns <= e.t_written_ns for e in sent)
    assert [e.frame for e in sent if e.kind == "trigger"] == [1000 + i for i in range(40)]
    # The emulator's receive times are on the same clock. (Not necessarily
    # after t_written_ns: that is taken once write() has returned, and the
    # emulator may have read the bytes by then.)
    t_rx = {r.message.seq: r.t_received_ns for r in emu.messages}
    assert all(t_rx[e.seq] > e.t_enqueued_ns for e in sent)


def test_wait_sent_returns_once_everything_queued_is_written(emu, port_path, log):
    with make_link(port_path, log) as link:
        assert link.wait_sent(0.0)  # nothing queued
        for i in range(20):
            link.send_trigger(1, 0, "pulse", 5, frame=i)
        assert link.wait_sent(WAIT)
        assert len(log.of("trigger", "sent")) == 20  # written (and reported) before wait_sent returned
    with make_link(port_path, log, dry_run=True) as link:
        link.send_trigger(1, 0, "pulse", 5)
        assert link.wait_sent(WAIT) and log.of("trigger", "dry-run")


def test_pulses_drive_the_emulated_ttl(emu, port_path, log):
    with make_link(port_path, log) as link:
        link.send_trigger(1, 2, "pulse", 150)  # long enough to be still on when we look
        link.send_trigger(1, 3, "on")
        assert emu.wait_for(2, WAIT)
        assert emu.level(2) == 1 and emu.level(3) == 1
        link.send_trigger(1, 3, "off")
        assert emu.wait_for(3, WAIT)
    deadline = time.monotonic() + WAIT
    while emu.level(2) and time.monotonic() < deadline:
        time.sleep(0.005)
    ch2 = [e for e in emu.edges if e.channel == 2]
    assert [e.level for e in ch2] == [1, 0]
    assert 150e6 <= ch2[1].t_ns - ch2[0].t_ns < 150e6 + 0.5e9
    assert emu.level(3) == 0


def send_times_us(send: Callable[[], int], n: int) -> list[float]:
    out = []
    for _ in range(n):
        t = time.perf_counter_ns()
        send()
        out.append((time.perf_counter_ns() - t) / 1e3)
    return out


def test_send_returns_at_once_connected_and_unplugged(emu, port_path, log):
    with make_link(port_path, log, queue_size=4096) as link:
        connected = send_times_us(lambda: link.send_trigger(1, 0, "pulse", 5), 300)
        emu.unplug()
        assert log.wait_count(1, "port", "port-lost")
        unplugged = send_times_us(lambda: link.send_trigger(1, 0, "pulse", 5), 300)
        assert log.wait_count(1, "trigger", "failed")
    for times in (connected, unplugged):
        # The median is what the loop pays; a rare outlier is the GIL handing
        # the writer a turn (switch interval 5 ms) on a busy machine.
        assert statistics.median(times) < 50
        assert sorted(times)[int(0.95 * len(times))] < 1000


# ---- a lost port ---------------------------------------------------------------


@pytest.mark.parametrize("ack", [False, True])
def test_unplug_fails_messages_and_replug_reconnects_within_1s(emu, port_path, log, ack):
    with make_link(port_path, log, ack=ack, reconnect_interval_s=0.05) as link:
        for _ in range(3):
            link.send_trigger(1, 0, "pulse", 5)
        assert emu.wait_for(3, WAIT)
        if ack:  # else they may die in the pty with it, and come back as ack-timeout
            assert log.wait_count(3, "ack", "acked")
        emu.unplug()
        for i in range(5):
            link.send_trigger(2, 0, "pulse", 5, frame=i)
        assert log.wait_count(5, "trigger", "failed")
        assert log.wait_count(1, "port", "port-lost")
        failed = log.of("trigger", "failed")
        assert [e.frame for e in failed] == list(range(5))
        assert all(e.t_written_ns == 0 and e.detail for e in failed)
        t_replug = time.perf_counter_ns()
        emu.replug()
        assert log.wait_count(1, "port", "reconnected")
        assert log.of("port", "reconnected")[0].t_enqueued_ns - t_replug < 1e9
        later = [link.send_trigger(3, 1, "pulse", 5) for _ in range(3)]
        assert emu.wait_for(6, WAIT)
        if ack:
            assert log.wait_count(6, "ack", "acked")
    assert [r.message.seq for r in emu.messages][-3:] == later
    assert len(log.of("port", "port-lost")) == 1
    stats = link.stats()
    assert (stats["sent"], stats["failed"], stats["port_lost"], stats["reconnected"]) == (6, 5, 1, 1)


def test_an_idle_link_notices_the_port_vanish(emu, port_path, log):
    with make_link(port_path, log, reconnect_interval_s=0.05) as link:
        emu.unplug()
        assert log.wait_count(1, "port", "port-lost")
        assert not link.connected
        emu.replug()
        assert log.wait_count(1, "port", "reconnected")
        assert link.connected


def test_heartbeats_keep_coming_with_other_traffic(emu, port_path, log):
    with make_link(port_path, log, heartbeat_s=0.05) as link:
        t_end = time.monotonic() + 0.3
        while time.monotonic() < t_end:
            link.send_trigger(1, 0, "pulse", 1)
            time.sleep(0.01)
    beats = [r for r in emu.messages if r.message.kind is MsgType.HEARTBEAT]
    assert len(beats) >= 4  # one at connection, then every 50 ms
    gaps = np.diff([r.t_received_ns for r in beats]) / 1e6
    assert np.median(gaps) == pytest.approx(50, abs=15)


# ---- opening ---------------------------------------------------------------------


def test_absent_port_is_a_clear_error(port_path):
    link = SerialLink(str(port_path))
    with pytest.raises(LabpipeError, match=rf"^serial port {port_path}: not found \(.*\); use --wait-for-port"):
        link.open()


def test_a_file_is_not_a_serial_port(tmp_path):
    path = tmp_path / "notes.txt"
    path.write_text("hello")
    with pytest.raises(LabpipeError, match="not a serial device"):
        SerialLink(str(path)).open()


def test_a_port_in_use_is_a_clear_error(emu, port_path, log):
    with make_link(port_path, log):
        with pytest.raises(LabpipeError, match="in use by another program"):
            SerialLink(str(port_path)).open()


def test_wait_for_port_connects_when_the_port_appears(port_path, log):
    link = make_link(port_path, log, wait_for_port=True, reconnect_interval_s=0.05)
    opener = threading.Thread(target=link.open)
    opener.start()
    assert log.wait_count(1, "port", "waiting")
    assert opener.is_alive()
    t0 = time.perf_counter()
    with ControllerEmulator(port_path) as em:
        opener.join(WAIT)
        assert not opener.is_alive() and time.perf_counter() - t0 < 1.0
        link.send_trigger(1, 0, "pulse", 5)
        assert em.wait_for(1, WAIT, MsgType.TRIGGER)
        link.close()
    assert [e.status for e in log.of("port")] == ["waiting", "reconnected"]


def test_close_ends_a_wait_for_port(port_path, log):
    link = make_link(port_path, log, wait_for_port=True)
    opener = threading.Thread(target=link.open)
    opener.start()
    assert log.wait_count(1, "port", "waiting")
    t0 = time.perf_counter()
    link.close()
    opener.join(WAIT)
    assert not opener.is_alive() and time.perf_counter() - t0 < 0.5


# ---- ACKs --------------------------------------------------------------------------


def test_ack_round_trip(emu, port_path, log):
    with make_link(port_path, log, ack=True) as link:
        seqs = [link.send_trigger(1, i % 4, "pulse", 2, frame=i) for i in range(10)]
        bad = link.send_trigger(1, 7, "pulse", 2, frame=99)  # the emulator has 4 channels
        assert log.wait_count(11, "ack", "acked")
    acked = log.of("ack", "acked")
    assert sorted(e.seq for e in acked) == sorted(seqs + [bad])
    assert all(e.rtt_ns > 0 and e.detail.startswith("rtt ") for e in acked)
    assert {e.seq: e.frame for e in acked}[bad] == 99
    assert "rejected" in {e.seq: e.detail for e in acked}[bad]
    # Each trigger's "sent" comes before its "acked".
    order = [(e.seq, e.status) for e in log.events if e.kind in ("trigger", "ack")]
    assert all(order.index((s, "sent")) < order.index((s, "acked")) for s in seqs)
    stats = link.stats()
    assert (stats["acked"], stats["rejected"], stats["ack_timeout"], stats["pending_acks"]) == (11, 1, 0, 0)


def test_missing_acks_time_out(port_path, log):
    with ControllerEmulator(port_path, ack=False) as em:
        with make_link(port_path, log, ack=True, ack_timeout_s=0.05) as link:
            t0 = time.perf_counter_ns()
            seqs = [link.send_trigger(1, 0, "pulse", 2) for _ in range(3)]
            assert log.wait_count(3, "ack", "ack-timeout")
            assert em.wait_for(3, WAIT)
    timeouts = log.of("ack", "ack-timeout")
    assert [e.seq for e in timeouts] == seqs
    assert all(e.t_written_ns - t0 < 0.5e9 and "no ACK within 50 ms" in e.detail for e in timeouts)
    assert link.stats()["ack_timeout"] == 3


def test_garbage_from_the_controller_is_counted_not_fatal(emu, port_path, log):
    with make_link(port_path, log, ack=True) as link:
        emu.write(b"\x00\x13\x11\x0a\x0d garbage \x00\x05\x01\x00")
        link.send_trigger(1, 0, "pulse", 2)
        assert log.wait_count(1, "ack", "acked")
        stats = link.stats()
    assert stats["rx_resyncs"] + stats["rx_bad_crc"] >= 1 and stats["rx_messages"] == 1


# ---- dry run, drops, callbacks, text, close ------------------------------------------


def test_dry_run_opens_nothing(tmp_path, log):
    with make_link(tmp_path / "nothing-here", log, dry_run=True, heartbeat_s=0.05) as link:
        link.send_trigger(1, 0, "pulse", 5, frame=7)
        link.send_pose(np.zeros((2, 3)))
        assert log.wait_count(1, "trigger", "dry-run") and log.wait_count(1, "pose", "dry-run")
        assert log.wait_count(1, "heartbeat", "dry-run")
        assert not link.connected
    assert log.of("trigger")[0].frame == 7 and log.of("trigger")[0].t_written_ns == 0
    assert link.stats()["dry_run"] == 2


def test_a_full_queue_drops_without_blocking(emu, port_path):
    entered, release = threading.Event(), threading.Event()
    events: list[LinkEvent] = []

    def slow(event: LinkEvent) -> None:
        events.append(event)
        if len(events) == 1:  # hold the writer inside the first callback
            entered.set()
            release.wait(WAIT)

    with SerialLink(str(port_path), on_event=slow, heartbeat_s=None, queue_size=2) as link:
        first = link.send_trigger(1, 0, "pulse", 5)
        assert entered.wait(WAIT)
        queued = [link.send_trigger(1, 0, "pulse", 5) for _ in range(2)]
        t = time.perf_counter_ns()
        dropped = [link.send_trigger(1, 0, "pulse", 5, frame=i) for i in range(3)]
        assert time.perf_counter_ns() - t < 3e6
        release.set()
        assert emu.wait_for(3, WAIT)
    by_status = {s: [e.seq for e in events if e.status == s] for s in ("sent", "dropped")}
    assert by_status == {"sent": [first, *queued], "dropped": dropped}
    assert [e.frame for e in events if e.status == "dropped"] == [0, 1, 2]
    assert all("queue full" in e.detail for e in events if e.status == "dropped")
    assert [r.message.seq for r in emu.messages] == [first, *queued]
    assert link.stats()["dropped"] == 3


def test_a_failing_callback_is_counted_and_the_link_goes_on(emu, port_path):
    def boom(event: LinkEvent) -> None:
        raise RuntimeError("callback bug")

    with SerialLink(str(port_path), on_event=boom, heartbeat_s=None) as link:
        link.send_trigger(1, 0, "pulse", 5)
        link.send_trigger(1, 0, "pulse", 5)
        assert emu.wait_for(2, WAIT)
    assert link.stats()["callback_errors"] == 2


def test_text_mode(port_path, log):
    with ControllerEmulator(port_path, mode="text") as em:
        with make_link(port_path, log, mode="text", heartbeat_s=0.05) as link:
            link.send_trigger(4, 1, "pulse", 20)
            link.send_trigger(5, 2, "on")
            with pytest.raises(LabpipeError, match="poses need the binary mode"):
                link.send_pose(np.zeros((1, 3)))
            assert em.wait_for(2, WAIT, MsgType.TRIGGER) and em.wait_for(1, WAIT, MsgType.HEARTBEAT)
        got = [r.message for r in em.triggers()]
        assert [(m.rule_id, m.channel, m.action, m.pulse_ms, m.seq) for m in got] == [
            (4, 1, Action.PULSE, 20, -1), (5, 2, Action.ON, 0, -1)]
        assert em.stats()["malformed"] == 0 and em.level(2) == 1


def test_text_mode_has_no_acks(port_path):
    with pytest.raises(LabpipeError, match="ACKs need the binary mode"):
        SerialLink(str(port_path), mode="text", ack=True)


def test_close_is_prompt_and_final(emu, port_path, log):
    link = make_link(port_path, log, ack=True, heartbeat_s=0.01)
    link.open()
    for _ in range(50):
        link.send_trigger(1, 0, "pulse", 1)
    t0 = time.perf_counter()
    link.close()
    assert time.perf_counter() - t0 < 0.5
    stats = link.stats()
    # Everything queued was written (flushed) and accounted for.
    assert stats["sent"] + stats["failed"] == 50
    assert stats["acked"] + stats["ack_timeout"] == stats["sent"]
    with pytest.raises(LabpipeError, match="link is closed"):
        link.send_trigger(1, 0, "pulse", 1)
    link.close()  # idempotent
