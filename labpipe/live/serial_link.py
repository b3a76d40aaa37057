"""Serial link to the stimulus controller, built so the forecasting loop never waits on it.

:class:`SerialLink` owns the port. The caller's ``send_trigger`` /
``send_pose`` only encode the message and put it on a bounded queue (a few
microseconds); a writer thread writes it, and a reader thread decodes what
the controller sends back (ACKs). What became of each message is reported
as a :class:`LinkEvent` to the ``on_event`` callback and in :meth:`SerialLink.stats`.

Timing
------
All times are ``time.perf_counter_ns()`` (monotonic, ns). A message's
``t_us`` field on the wire is the same clock at encoding, in µs modulo 2**32.
``t_written_ns`` is taken right after ``write()`` returned, i.e. when the
bytes were handed to the operating system, not when they left the cable;
at 115200 baud a 19-byte TRIGGER then takes 1.65 ms on the wire, and a
USB-serial adapter adds its own latency (1-16 ms; FTDI's latency timer).
With ``ack=True`` the round trip to the controller and back, measured from
the start of the write to the read that returned the ACK, is in each
``acked`` event (``rtt_ns``, and in words in ``detail``). (Not from
``t_written_ns``: a thread switch just after the system call can push that
past the ACK's arrival when the controller answers within microseconds.)

Threads
-------
``on_event`` is called from the link's writer or reader thread, never from
the caller of ``send_*``: it must be fast (it delays the next write) and
thread-safe. Exceptions it raises are counted (``callback_errors``) and
logged, not propagated.

Port loss
---------
A write or read that fails (the cable pulled, the board reset), or a port
path that vanishes while idle, closes the port at once (so that the kernel
can give the replugged device the same name) and emits one ``port-lost``
event. Messages queued during the outage are reported ``failed`` with the
reason; the writer reopens the same path every ``reconnect_interval_s`` and
emits ``reconnected`` when it succeeds. Boards that reset when the port is
opened (Arduino Uno and Nano) ignore input for about 1.5 s after that; with
``ack=True`` triggers sent in that window come back as ``ack-timeout``.
"""

from __future__ import annotations

import collections
import errno
import itertools
import logging
import os
import queue
import stat
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import numpy as np
import serial
from numpy.typing import NDArray

from labpipe.errors import LabpipeError
from labpipe.live import protocol
from labpipe.live.protocol import AckStatus, Action, Decoder, MsgType

log = logging.getLogger(__name__)

Kind = Literal["trigger", "pose", "heartbeat", "ack", "port"]
Status = Literal["sent", "dropped", "failed", "acked", "ack-timeout", "dry-run", "port-lost", "reconnected", "waiting"]

_READ_POLL_S = 0.05  # reader's read timeout: how long a close() may wait for it at most
_WRITER_POLL_S = 0.05  # the writer wakes at least this often to check the port
_CLOSE_BUDGET_S = 0.4  # close() flushes and waits for ACKs this long at most
_STOP = object()  # queue sentinel: close() was called
_WAKE = object()  # queue sentinel: the reader saw the port fail


@dataclass(frozen=True)
class LinkEvent:
    """What happened to one message, or to the port.

    Attributes
    ----------
    seq
        The message's sequence number (0..65535, wraps); -1 for port events.
        For ``ack`` events, the TRIGGER's.
    kind
        ``"trigger"``, ``"pose"``, ``"heartbeat"``, ``"ack"`` (the fate of a
        TRIGGER's acknowledgement) or ``"port"``.
    status
        ``sent`` (written), ``dropped`` (queue full, never written),
        ``failed`` (could not be written: port lost or absent, write timeout,
        link closed), ``acked``, ``ack-timeout``, ``dry-run`` (``dry_run``
        link: nothing written), and for port events ``port-lost``,
        ``reconnected`` (also the first open after ``waiting``) and
        ``waiting`` (``wait_for_port``: the port is not there yet).
    t_enqueued_ns
        perf_counter_ns when ``send_*`` was called (or the heartbeat was due).
    t_written_ns
        perf_counter_ns just after ``write()`` returned; 0 if never written.
    frame
        The pose frame that caused the message, as given to ``send_*``; -1 if none.
    detail
        Human-readable reason or measurement ("rtt 2.131 ms", "port lost: ...").
    rtt_ns
        ``acked`` only: from the start of the ``write()`` call to the return of
        the read that brought the ACK.
    """

    seq: int
    kind: Kind
    status: Status
    t_enqueued_ns: int
    t_written_ns: int = 0
    frame: int = -1
    detail: str = ""
    rtt_ns: int = 0


class _Pending:
    """A written TRIGGER waiting for its ACK."""

    __slots__ = ("t_enqueued_ns", "t_write_start_ns", "t_written_ns", "frame", "deadline_ns", "announced",
                 "early_ack")

    def __init__(self, t_enqueued_ns: int, frame: int) -> None:
        self.t_enqueued_ns = t_enqueued_ns
        self.t_write_start_ns = 0
        self.t_written_ns = 0
        self.frame = frame
        self.deadline_ns = 0
        # The controller can answer before the writer has reported the write
        # (a pty answers in microseconds): the reader then parks the ACK here
        # and the writer reports it after "sent", so events keep their order.
        self.announced = False
        self.early_ack: tuple[int, int] | None = None


def _ports_present() -> str:
    """The serial ports the system lists, for error messages."""
    try:
        from serial.tools import list_ports

        names = sorted(p.device for p in list_ports.comports())
    except Exception:  # listing is a courtesy; never fail on it
        return "serial ports could not be listed"
    return f"ports present: {', '.join(names)}" if names else "no serial ports present"


def _short_reason(exc: BaseException) -> str:
    code = getattr(exc, "errno", None)
    if code == errno.ENOENT:
        return "not present"
    if code in (errno.EACCES, errno.EPERM):
        return "permission denied"
    return str(exc)


def open_problem(port: str, exc: BaseException) -> str:
    """A one-line description of why ``port`` could not be opened, with what to do."""
    code = getattr(exc, "errno", None)
    if code == errno.ENOENT or not os.path.exists(port) and port.startswith("/"):
        return f"serial port {port}: not found ({_ports_present()}); use --wait-for-port to wait for it"
    if code in (errno.EACCES, errno.EPERM):
        return (f"serial port {port}: permission denied; on Linux add yourself to the dialout group "
                "(sudo usermod -aG dialout $USER) and log in again")
    if code in (errno.EAGAIN, errno.EBUSY):
        return f"serial port {port}: in use by another program (close the Arduino serial monitor or other labpipe)"
    if port.startswith("/") and os.path.exists(port) and not stat.S_ISCHR(os.stat(port).st_mode):
        return f"serial port {port}: not a serial device"
    return f"serial port {port}: cannot open ({exc})"


class SerialLink:
    """Non-blocking link to a stimulus controller on a serial port.

    Parameters
    ----------
    port
        Device path (``/dev/ttyACM0``; prefer the stable ``/dev/serial/by-id/...``) or ``COM3``.
    baudrate
        Must match the firmware's (``BAUD`` in the sketch).
    mode
        ``"binary"`` (the framed protocol) or ``"text"`` (one ASCII line per
        message, for simple sketches; triggers and heartbeats only).
    ack
        Expect an ACK for each TRIGGER (binary only) and report ``acked``
        or ``ack-timeout``.
    on_event
        Called with each :class:`LinkEvent`, from the link's threads (see module doc).
    reconnect_interval_s
        How often a lost (or awaited) port is tried again.
    wait_for_port
        If the port is absent at :meth:`open`, wait for it instead of raising.
    dry_run
        Open nothing; report every message as ``dry-run``.
    heartbeat_s
        Send a HEARTBEAT every this many seconds whether or not other messages
        flow, and one at each (re)connection, so the controller's watchdog has
        one fixed period to check; None sends none.
    ack_timeout_s
        How long after its write a TRIGGER's ACK may come.
    queue_size
        Messages waiting to be written before ``send_*`` starts dropping.
    write_timeout_s
        A write that cannot complete in this time (the controller stopped
        reading) is reported ``failed``.
    """

    def __init__(
        self,
        port: str,
        baudrate: int = 115200,
        mode: Literal["binary", "text"] = "binary",
        ack: bool = False,
        on_event: Callable[[LinkEvent], None] | None = None,
        reconnect_interval_s: float = 0.1,
        wait_for_port: bool = False,
        dry_run: bool = False,
        heartbeat_s: float | None = 1.0,
        *,
        ack_timeout_s: float = 0.2,
        queue_size: int = 256,
        write_timeout_s: float = 0.1,
    ) -> None:
        if mode not in ("binary", "text"):
            raise LabpipeError(f"serial port {port}: mode must be 'binary' or 'text', got {mode!r}")
        if ack and mode == "text":
            raise LabpipeError(f"serial port {port}: ACKs need the binary mode (text lines carry no sequence number)")
        for name, value in (("reconnect_interval_s", reconnect_interval_s), ("ack_timeout_s", ack_timeout_s),
                            ("write_timeout_s", write_timeout_s), ("heartbeat_s", heartbeat_s)):
            if value is not None and not value > 0:
                raise LabpipeError(f"serial port {port}: {name} must be > 0, got {value!r}")
        if isinstance(baudrate, bool) or not isinstance(baudrate, int) or baudrate <= 0:
            raise LabpipeError(f"serial port {port}: baudrate must be a positive whole number, got {baudrate!r}")
        if queue_size < 1:
            raise LabpipeError(f"serial port {port}: queue_size must be >= 1, got {queue_size!r}")
        self.port = port
        self.baudrate = baudrate
        self.mode = mode
        self.ack = ack
        self.on_event = on_event
        self.reconnect_interval_s = reconnect_interval_s
        self.wait_for_port = wait_for_port
        self.dry_run = dry_run
        self.heartbeat_s = heartbeat_s
        self.ack_timeout_s = ack_timeout_s
        self.write_timeout_s = write_timeout_s

        self._queue: queue.Queue[object] = queue.Queue(maxsize=queue_size)
        # messages queued and not yet handled by the writer (wait_sent)
        self._unsent = 0
        self._unsent_cv = threading.Condition()
        self._seq = itertools.count()  # next() is atomic under the GIL: send_* may race
        self._state: Literal["new", "open", "closed"] = "new"
        self._closing = threading.Event()
        self._connected = threading.Event()
        self._reader_stop = threading.Event()
        self._writer: threading.Thread | None = None
        self._reader: threading.Thread | None = None
        # The writer owns the port: it alone opens, replaces and closes it.
        # The reader reads under _port_lock, so a close never pulls the
        # descriptor from under a read (the number could be reused by then).
        self._port: serial.Serial | None = None
        self._port_lock = threading.Lock()
        self._reader_loss: tuple[serial.Serial, str] | None = None
        self._down_reason = "not opened yet"
        self._down_since_ns = 0
        self._waiting = False
        self._next_open_ns = 0
        self._next_path_check_ns = 0
        self._next_heartbeat_ns = 0
        self._pending: collections.OrderedDict[int, _Pending] = collections.OrderedDict()
        self._pending_lock = threading.Lock()
        self._drops: collections.deque[LinkEvent] = collections.deque()
        self._counts: collections.Counter[str] = collections.Counter()
        self._counts_lock = threading.Lock()
        self._rx = Decoder()

    # ---- lifetime -------------------------------------------------------

    def open(self) -> None:
        """Open the port and start the link's threads.

        Raises :class:`LabpipeError` naming the port if it cannot be opened,
        unless ``wait_for_port``: then a ``waiting`` event is emitted and
        ``open`` returns once the port has opened, or once :meth:`close` is
        called from another thread.
        """
        if self._state != "new":
            raise LabpipeError(f"serial port {self.port}: a link opens once; make a new SerialLink")
        if not (self.dry_run or self.wait_for_port):
            self._install(self._open_port())
        self._state = "open"
        self._waiting = self.wait_for_port and not self.dry_run
        # The reader first: the writer joins it when it stops.
        if not self.dry_run:
            self._reader = threading.Thread(target=self._read_loop, name="labpipe-serial-reader", daemon=True)
            self._reader.start()
        self._writer = threading.Thread(target=self._write_loop, name="labpipe-serial-writer", daemon=True)
        self._writer.start()
        if self._waiting:
            while not (self._connected.wait(_WRITER_POLL_S) or self._closing.is_set()):
                pass

    def close(self) -> None:
        """Write what is queued, wait briefly for outstanding ACKs, stop the threads, close the port.

        Takes at most about 0.5 s. Messages still unwritten then are
        reported ``failed``, ACKs still missing ``ack-timeout``.
        """
        if self._state == "closed":
            return
        self._state = "closed"
        self._closing.set()
        try:
            self._queue.put_nowait(_STOP)
        except queue.Full:
            pass  # the writer polls _closing as well
        for thread in (self._writer, self._reader):
            if thread is not None and thread.ident is not None:  # started (open() may be racing us)
                thread.join(timeout=_CLOSE_BUDGET_S + 0.1)
                if thread.is_alive():
                    log.warning("serial port %s: %s did not stop in time", self.port, thread.name)
        if self._writer is None and self._port is not None:
            self._close_port(self._port)

    def __enter__(self) -> SerialLink:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def connected(self) -> bool:
        """True while the port is open (always False for a dry run)."""
        return self._connected.is_set()

    # ---- sending (caller's thread: never blocks) ------------------------

    def send_trigger(
        self,
        rule_id: int,
        channel: int,
        action: Action | int | str = Action.PULSE,
        pulse_ms: int = 0,
        lead_ms: int = 0,
        *,
        frame: int = -1,
    ) -> int:
        """Queue a TRIGGER; its sequence number, returned at once.

        Raises :class:`LabpipeError` for a field out of range (see
        :func:`labpipe.live.protocol.encode_trigger`) or a link not open.
        ``frame`` is the pose frame that fired the rule, echoed in its events.
        In text mode ``lead_ms`` is not sent.
        """
        self._check_open()
        seq = next(self._seq) & 0xFFFF
        t = time.perf_counter_ns()
        if self.mode == "binary":
            data = protocol.encode_trigger(seq, t // 1000, rule_id, channel, action, pulse_ms, lead_ms)
        else:
            data = protocol.encode_text_trigger(rule_id, channel, action, pulse_ms)
        self._enqueue((seq, "trigger", data, t, frame))
        return seq

    def send_pose(self, positions: NDArray[np.floating], *, frame: int = -1) -> int:
        """Queue a POSE ((J, D) positions, at most 61 values); its sequence number, returned at once."""
        self._check_open()
        if self.mode != "binary":
            raise LabpipeError(f"serial port {self.port}: poses need the binary mode")
        seq = next(self._seq) & 0xFFFF
        t = time.perf_counter_ns()
        self._enqueue((seq, "pose", protocol.encode_pose(seq, t // 1000, positions), t, frame))
        return seq

    def stats(self) -> dict[str, int]:
        """Counts so far.

        ``submitted`` (``send_*`` calls), ``sent``, ``dropped``, ``failed``,
        ``dry_run`` (triggers and poses); ``heartbeats`` (written); ``acked``, ``ack_timeout``,
        ``late_acks`` (an ACK after its timeout, or for an unknown seq),
        ``rejected`` (acked with a REJECTED status); ``port_lost``,
        ``reconnected``; ``callback_errors``; ``queued`` and ``pending_acks``
        (now); ``rx_bytes`` and the decoder's ``rx_messages``, ``rx_bad_crc``,
        ``rx_malformed``, ``rx_resyncs`` for what the controller sent.
        """
        with self._counts_lock:
            out = {k: self._counts[k] for k in (
                "submitted", "sent", "dropped", "failed", "dry_run", "heartbeats", "acked", "ack_timeout",
                "late_acks", "rejected", "port_lost", "reconnected", "callback_errors", "rx_bytes")}
        out["queued"] = self._queue.qsize()
        with self._pending_lock:
            out["pending_acks"] = len(self._pending)
        out.update({f"rx_{k}": v for k, v in self._rx.counts().items()})
        return out

    def _check_open(self) -> None:
        if self._state != "open":
            raise LabpipeError(f"serial port {self.port}: link is {self._state}, not open")

    def wait_sent(self, timeout_s: float) -> bool:
        """Wait until every message queued so far has been written (or failed); False if ``timeout_s`` ran out.

        The live loop calls this after a frame's messages and before work
        it may do ahead for the next frame (:meth:`labpipe.live.predictor.ModelForecaster.prepare`):
        waiting releases the interpreter lock, so the writer thread writes
        at once instead of queuing behind that work for up to Python's
        thread switch interval (5 ms).
        """
        with self._unsent_cv:
            return self._unsent_cv.wait_for(lambda: self._unsent <= 0, timeout_s)

    def _handled(self) -> None:
        with self._unsent_cv:
            self._unsent -= 1
            if self._unsent <= 0:
                self._unsent_cv.notify_all()

    def _enqueue(self, item: tuple[int, str, bytes, int, int]) -> None:
        with self._unsent_cv:
            self._unsent += 1  # before the put: the writer may handle it before put_nowait returns
        try:
            self._queue.put_nowait(item)
        except queue.Full:
            self._handled()
            seq, kind, _, t, frame = item
            # Reported by the writer, so that on_event never runs here.
            self._drops.append(LinkEvent(seq, kind, "dropped", t, 0, frame,  # type: ignore[arg-type]
                                         f"queue full ({self._queue.maxsize} messages waiting)"))
        self._count("submitted")

    # ---- events and counts ------------------------------------------------

    def _count(self, key: str, n: int = 1) -> None:
        with self._counts_lock:
            self._counts[key] += n

    def _emit(self, event: LinkEvent) -> None:
        if event.kind == "heartbeat" and event.status == "sent":
            self._count("heartbeats")
        elif event.kind != "heartbeat":
            self._count(event.status.replace("-", "_"))
        if event.status in ("port-lost", "failed", "ack-timeout", "waiting"):
            log.debug("serial port %s: %s %s seq=%d %s", self.port, event.kind, event.status, event.seq,
                      event.detail)
        if self.on_event is None:
            return
        try:
            self.on_event(event)
        except Exception:
            self._count("callback_errors")
            log.exception("serial port %s: on_event raised (event %s)", self.port, event)

    def _port_event(self, status: Status, detail: str) -> None:
        self._emit(LinkEvent(-1, "port", status, time.perf_counter_ns(), detail=detail))

    # ---- the port (writer thread) -------------------------------------------

    def _serial_open(self) -> serial.Serial:
        # Reads wait at most _READ_POLL_S (select-based, so data returns at
        # once). Writes get a finite timeout rather than 0: pyserial's
        # write_timeout=0 retries EAGAIN in a busy loop when the buffer is
        # full. exclusive: a second program on the port is an error, not a
        # silent fight over the bytes.
        return serial.Serial(self.port, self.baudrate, timeout=_READ_POLL_S,
                             write_timeout=self.write_timeout_s, exclusive=True)

    def _open_port(self) -> serial.Serial:
        """The opened port; :class:`LabpipeError` naming it and the problem otherwise."""
        try:
            return self._serial_open()
        except ValueError as exc:  # pyserial's answer to a bad baudrate
            raise LabpipeError(f"serial port {self.port}: cannot use baudrate {self.baudrate} ({exc})") from None
        except (serial.SerialException, OSError) as exc:
            raise LabpipeError(open_problem(self.port, exc)) from None

    def _install(self, port: serial.Serial) -> None:
        now = time.perf_counter_ns()
        self._port = port
        self._next_heartbeat_ns = now  # tell the controller at once that we are here
        self._next_path_check_ns = now + int(self.reconnect_interval_s * 1e9)
        self._connected.set()

    def _close_port(self, port: serial.Serial) -> None:
        try:
            port.cancel_read()  # wake the reader's select so the lock frees now
        except Exception:
            pass
        with self._port_lock:
            try:
                port.close()
            except Exception:
                pass  # the device may be gone; the descriptor is released all the same

    def _lose_port(self, reason: str) -> None:
        port, self._port = self._port, None
        self._connected.clear()
        if port is not None:
            self._close_port(port)
        now = time.perf_counter_ns()
        self._down_reason = reason
        self._down_since_ns = now
        self._next_open_ns = now + int(self.reconnect_interval_s * 1e9)
        log.warning("serial port %s: lost (%s); retrying every %g s", self.port, reason, self.reconnect_interval_s)
        self._port_event("port-lost", reason)

    def _try_reopen(self) -> None:
        now = time.perf_counter_ns()
        try:
            port = self._serial_open()
        except Exception as exc:  # absent, not yet accessible (udev), busy: try again later
            self._next_open_ns = now + int(self.reconnect_interval_s * 1e9)
            if self._waiting and self._down_since_ns == 0:
                self._down_since_ns = now
                self._down_reason = f"waiting for it: {_short_reason(exc)}"
                self._port_event("waiting", f"waiting for {self.port} ({_short_reason(exc)})")
            return
        down_s = (now - self._down_since_ns) / 1e9 if self._down_since_ns else 0.0
        self._install(port)
        if self._waiting:
            self._waiting = False
            if not self._down_since_ns:
                return  # there at the first try: nothing was awaited
            detail = f"opened after waiting {down_s:.2f} s"
        else:
            detail = f"reopened after {down_s:.2f} s"
        log.info("serial port %s: %s", self.port, detail)
        self._port_event("reconnected", detail)

    def _check_port(self) -> None:
        """Act on a failure the reader saw, retry a lost port, notice a vanished path."""
        loss = self._reader_loss
        if loss is not None:
            self._reader_loss = None
            if loss[0] is self._port:
                self._lose_port(loss[1])
        if self.dry_run:
            return
        now = time.perf_counter_ns()
        if self._port is None:
            if now >= self._next_open_ns:
                self._try_reopen()
        elif now >= self._next_path_check_ns:
            self._next_path_check_ns = now + int(self.reconnect_interval_s * 1e9)
            # An idle link writes nothing that could fail; a device path that
            # vanished (USB unplugged, by-id link removed) tells the same.
            # Only for paths: COM3 is no file.
            if self.port.startswith("/") and not os.path.exists(self.port):
                self._lose_port("the port vanished")

    # ---- the writer thread --------------------------------------------------

    def _write_loop(self) -> None:
        while not self._closing.is_set():
            item = self._next_item()
            if item is _STOP:
                break
            if item is not None and item is not _WAKE:
                self._send(item)  # type: ignore[arg-type]
                self._handled()
            self._emit_drops()
            self._check_port()
            self._heartbeat_if_due()
        self._shutdown()

    def _next_item(self) -> object | None:
        now = time.perf_counter_ns()
        wake = now + int(_WRITER_POLL_S * 1e9)
        if self._port is None and not self.dry_run:
            wake = min(wake, self._next_open_ns)
        elif self.heartbeat_s is not None:
            wake = min(wake, self._next_heartbeat_ns)
        try:
            return self._queue.get(timeout=max(0.0, (wake - now) / 1e9))
        except queue.Empty:
            return None

    def _emit_drops(self) -> None:
        while self._drops:
            self._emit(self._drops.popleft())

    def _heartbeat_if_due(self) -> None:
        if self.heartbeat_s is None or (self._port is None and not self.dry_run):
            return
        now = time.perf_counter_ns()
        if now < self._next_heartbeat_ns:
            return
        period = int(self.heartbeat_s * 1e9)
        # A fixed grid, except after a stall: then restart it from now rather
        # than send a burst of overdue heartbeats.
        self._next_heartbeat_ns = max(self._next_heartbeat_ns + period, now + period // 2)
        seq = next(self._seq) & 0xFFFF
        if self.mode == "binary":
            data = protocol.encode_heartbeat(seq, now // 1000)
        else:
            data = protocol.encode_text_heartbeat()
        self._send((seq, "heartbeat", data, now, -1))

    def _send(self, item: tuple[int, str, bytes, int, int]) -> None:
        seq, kind, data, t_enq, frame = item
        if self.dry_run:
            self._emit(LinkEvent(seq, kind, "dry-run", t_enq, 0, frame, "dry run: nothing written"))  # type: ignore[arg-type]
            return
        port = self._port
        if port is None:
            self._emit(LinkEvent(seq, kind, "failed", t_enq, 0, frame,  # type: ignore[arg-type]
                                 f"port unavailable ({self._down_reason})"))
            return
        entry = None
        if self.ack and kind == "trigger":
            entry = _Pending(t_enq, frame)
            with self._pending_lock:
                self._pending[seq] = entry
        t_start, t_written, problem, lost = self._write(port, data)
        if problem:
            if entry is not None:
                with self._pending_lock:
                    self._pending.pop(seq, None)
            if lost:
                self._lose_port(problem)
                problem = f"port lost ({problem})"
            self._emit(LinkEvent(seq, kind, "failed", t_enq, 0, frame, problem))  # type: ignore[arg-type]
            return
        if entry is not None:
            with self._pending_lock:
                entry.t_write_start_ns = t_start
                entry.t_written_ns = t_written
                entry.deadline_ns = t_written + int(self.ack_timeout_s * 1e9)
        self._emit(LinkEvent(seq, kind, "sent", t_enq, t_written, frame))  # type: ignore[arg-type]
        if entry is not None:
            with self._pending_lock:
                entry.announced = True
                early = entry.early_ack
                if early is not None:
                    self._pending.pop(seq, None)
            if early is not None:
                self._report_ack(seq, entry, *early)

    def _write(self, port: serial.Serial, data: bytes) -> tuple[int, int, str, bool]:
        """Write ``data``: (t_start_ns, t_written_ns, problem or "", port lost?)."""
        t_start = time.perf_counter_ns()
        try:
            n = port.write(data)
        except serial.SerialTimeoutException:
            # The frame may be half out; the next frame's leading 0x00 lets
            # the controller drop the half.
            return t_start, 0, f"write timed out after {self.write_timeout_s:g} s (controller not reading?)", False
        except Exception as exc:  # SerialException, OSError, or pyserial tripping over a closed fd
            return t_start, 0, str(exc) or type(exc).__name__, True
        t_written = time.perf_counter_ns()
        if n != len(data):
            return t_start, 0, f"only {n} of {len(data)} bytes written", False
        return t_start, t_written, "", False

    def _shutdown(self) -> None:
        deadline = time.perf_counter_ns() + int(_CLOSE_BUDGET_S * 0.6 * 1e9)
        while True:
            try:
                item = self._queue.get_nowait()
            except queue.Empty:
                break
            if item is _STOP or item is _WAKE:
                continue
            seq, kind, _, t_enq, frame = item  # type: ignore[misc]
            if time.perf_counter_ns() < deadline:
                self._send(item)  # type: ignore[arg-type]
            else:
                self._emit(LinkEvent(seq, kind, "failed", t_enq, 0, frame, "link closed before it was written"))
            self._handled()
        self._emit_drops()
        # Give ACKs in flight a chance (bounded), then let the reader report the rest.
        ack_deadline = time.perf_counter_ns() + int(_CLOSE_BUDGET_S * 0.4 * 1e9)
        while self._pending and self._port is not None and time.perf_counter_ns() < ack_deadline:
            time.sleep(0.002)
        self._reader_stop.set()
        port = self._port
        if port is not None:
            try:
                port.cancel_read()
            except Exception:
                pass
        if self._reader is not None and self._reader.ident is not None:
            self._reader.join(timeout=0.2)
        if port is not None:
            self._port = None
            self._connected.clear()
            self._close_port(port)

    # ---- the reader thread --------------------------------------------------

    def _read_loop(self) -> None:
        while not self._reader_stop.is_set():
            data = self._read_once()
            t_read = time.perf_counter_ns()
            if data:
                self._count("rx_bytes", len(data))
                if self.mode == "binary":
                    for msg in self._rx.feed(data):
                        if msg.kind is MsgType.ACK:
                            self._on_ack(msg, t_read)
            elif data is None:
                self._reader_stop.wait(0.01)  # port down: nothing to read for now
            self._expire_acks(t_read)
        self._expire_acks(None)

    def _read_once(self) -> bytes | None:
        """What the port returned (b"" on timeout); None while there is no usable port."""
        with self._port_lock:
            port = self._port
            if port is None or (self._reader_loss is not None and self._reader_loss[0] is port):
                return None
            try:
                return port.read(max(1, port.in_waiting))
            except Exception as exc:
                if self._reader_stop.is_set() or self._port is not port:
                    return None  # our own close, not a loss
                self._reader_loss = (port, str(exc) or type(exc).__name__)
        try:
            self._queue.put_nowait(_WAKE)
        except queue.Full:
            pass  # a busy writer will check soon anyway
        return None

    def _on_ack(self, msg: protocol.Message, t_read: int) -> None:
        with self._pending_lock:
            entry = self._pending.get(msg.acked_seq)
            if entry is not None and not entry.announced:
                entry.early_ack = (t_read, msg.status)
                return
            if entry is not None:
                del self._pending[msg.acked_seq]
        if entry is None:
            self._count("late_acks")
            return
        self._report_ack(msg.acked_seq, entry, t_read, msg.status)

    def _report_ack(self, seq: int, entry: _Pending, t_read: int, status: int) -> None:
        # From the start of the write: the end of write() is no bound, since
        # a thread switch after the system call can delay it past the ACK's
        # arrival (seen on a pty, whose controller answers in microseconds).
        rtt = t_read - entry.t_write_start_ns
        detail = f"rtt {rtt / 1e6:.3f} ms"
        if status != AckStatus.DONE:
            self._count("rejected")
            detail += f"; rejected by the controller (status {status}: no such channel?)"
        self._emit(LinkEvent(seq, "ack", "acked", entry.t_enqueued_ns, entry.t_written_ns, entry.frame, detail, rtt))

    def _expire_acks(self, now: int | None) -> None:
        """Report ACKs overdue at ``now``; all still missing if ``now`` is None (closing)."""
        expired: list[tuple[int, _Pending]] = []
        with self._pending_lock:
            for seq, entry in self._pending.items():
                awaiting = entry.announced and entry.early_ack is None  # else the writer still handles it
                if now is None or (awaiting and now >= entry.deadline_ns):
                    expired.append((seq, entry))
                elif awaiting:
                    break  # entries are in write order: the rest are younger
            for seq, _ in expired:
                del self._pending[seq]
        timeout_ms = self.ack_timeout_s * 1e3
        for seq, entry in expired:
            detail = f"no ACK within {timeout_ms:g} ms" if now is not None else "link closed before the ACK came"
            self._emit(LinkEvent(seq, "ack", "ack-timeout", entry.t_enqueued_ns, entry.t_written_ns, entry.frame,
                                 detail))
