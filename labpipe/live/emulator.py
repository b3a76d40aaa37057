"""A stimulus controller in software, behind a pseudo-terminal.

:class:`ControllerEmulator` behaves like ``rigs/controller``'s firmware on
the far end of a serial cable, so that :class:`~labpipe.live.serial_link.SerialLink`
(and anything built on it) can be tested, and rehearsed without a board,
through a real tty that pyserial opens like any other port:

- it owns the master side of a pty (``os.openpty()``) and exposes the slave
  under a stable path, a symlink such as ``tmp/ttyLABPIPE``;
- :meth:`~ControllerEmulator.unplug` closes the pty and removes the
  symlink: the host's writes then fail (EIO) and the path vanishes, as when
  a USB cable is pulled; :meth:`~ControllerEmulator.replug` makes a new pty
  and points the symlink at it, as when the cable goes back in;
- it decodes what arrives with labpipe's own decoders, records each message
  with its receive time (``time.perf_counter_ns``, the clock SerialLink
  stamps writes with, so differences are one-way latencies), keeps an
  emulated TTL level per channel (a PULSE lasts ``pulse_ms``) and answers
  each TRIGGER with an ACK when asked to.

The pty is switched to raw mode, so every byte value (0x00 delimiters,
0x0A, 0x0D, XON/XOFF 0x11/0x13) passes unchanged both ways.
"""

from __future__ import annotations

import os
import select
import termios
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from labpipe.errors import LabpipeError
from labpipe.live.protocol import (
    AckStatus,
    Action,
    Decoder,
    Message,
    MsgType,
    TextDecoder,
    encode_ack,
)

_POLL_S = 0.05  # longest the thread sleeps with no input and no pulse to end


@dataclass(frozen=True)
class Received:
    """A message as the emulated controller got it.

    Attributes
    ----------
    message
        The decoded message.
    t_received_ns
        ``time.perf_counter_ns()`` just after the read that completed it.
    """

    message: Message
    t_received_ns: int


@dataclass(frozen=True)
class Edge:
    """A change of an emulated TTL output: ``level`` (0/1) from ``t_ns`` (perf_counter_ns) on."""

    t_ns: int
    channel: int
    level: int


def make_raw(fd: int) -> None:
    """Switch the tty ``fd`` to raw 8-bit mode: no echo, no line editing, no byte translated or eaten.

    Like ``cfmakeraw`` and, beyond ``tty.setraw``, also clears IXOFF/IXANY
    so that no 0x11/0x13 is ever inserted or swallowed.
    """
    iflag, oflag, cflag, lflag, ispeed, ospeed, cc = termios.tcgetattr(fd)
    iflag &= ~(termios.IGNBRK | termios.BRKINT | termios.PARMRK | termios.ISTRIP | termios.INLCR
               | termios.IGNCR | termios.ICRNL | termios.IXON | termios.IXOFF | termios.IXANY)
    oflag &= ~termios.OPOST
    lflag &= ~(termios.ECHO | termios.ECHONL | termios.ICANON | termios.ISIG | termios.IEXTEN)
    cflag = (cflag & ~(termios.CSIZE | termios.PARENB)) | termios.CS8
    cc[termios.VMIN], cc[termios.VTIME] = 1, 0
    termios.tcsetattr(fd, termios.TCSANOW, [iflag, oflag, cflag, lflag, ispeed, ospeed, cc])


def open_raw_pty() -> tuple[int, int, str]:
    """A new pty in raw mode: ``(master_fd, slave_fd, slave_path)``.

    The master is non-blocking, so the emulator never stalls writing to a
    host that stopped reading. Keep ``slave_fd`` open for the pty's life:
    Linux resets a pty's settings when its last slave descriptor closes,
    which would undo the raw mode between two opens by the host.
    """
    master, slave = os.openpty()
    make_raw(slave)
    os.set_blocking(master, False)
    return master, slave, os.ttyname(slave)


def point_symlink(link: Path, target: str) -> None:
    """Make ``link`` a symlink to ``target``, replacing an old one in one step (rename)."""
    tmp = link.with_name(f".{link.name}.{os.getpid()}.tmp")
    tmp.unlink(missing_ok=True)
    os.symlink(target, tmp)
    os.replace(tmp, link)


class _Plug:
    """One pty's lifetime: its descriptors and the thread serving it."""

    def __init__(self) -> None:
        self.master, self.slave, self.slave_path = open_raw_pty()
        self.wake_r, self.wake_w = os.pipe()
        self.thread: threading.Thread | None = None

    def close(self) -> None:
        os.write(self.wake_w, b"x")
        if self.thread is not None:
            self.thread.join(timeout=2.0)
        for fd in (self.master, self.slave, self.wake_r, self.wake_w):
            os.close(fd)


class ControllerEmulator:
    """An emulated stimulus controller on a pty, reachable at ``path``.

    Parameters
    ----------
    path
        Where the port appears (a symlink to the pty's slave); its folder must exist.
    mode
        ``"binary"`` (the firmware's protocol) or ``"text"`` (line mode).
    ack
        Answer each binary TRIGGER with an ACK, as the firmware does with SEND_ACKS.
    n_channels
        TTL channels; a TRIGGER for another channel is answered REJECTED and does nothing.
    record_raw
        Keep every received byte in :attr:`raw` (for byte-transparency tests).

    Use as a context manager, or call :meth:`start` and :meth:`close`.
    Everything public may be called from any thread.
    """

    def __init__(
        self,
        path: str | Path,
        *,
        mode: Literal["binary", "text"] = "binary",
        ack: bool = True,
        n_channels: int = 4,
        record_raw: bool = False,
    ) -> None:
        if mode not in ("binary", "text"):
            raise LabpipeError(f"emulator mode must be 'binary' or 'text', got {mode!r}")
        self.path = Path(path)
        self.mode = mode
        self.ack = ack
        self.n_channels = n_channels
        self.record_raw = record_raw
        self._lock = threading.Condition()
        self._plug: _Plug | None = None
        self._messages: list[Received] = []
        self._edges: list[Edge] = []
        self._levels = [0] * n_channels
        self._pulse_end_ns: list[int | None] = [None] * n_channels
        self._raw = bytearray()
        self._decoder: Decoder | TextDecoder = self._new_decoder()
        self._past_counts: dict[str, int] = {}
        self._acks_sent = 0
        self._acks_dropped = 0
        self._tx_seq = 0

    # ---- lifetime ---------------------------------------------------------

    def start(self) -> ControllerEmulator:
        """Create the pty and the symlink, and start serving. Returns self."""
        self.replug()
        return self

    def close(self) -> None:
        """Stop serving and remove the port (idempotent)."""
        self.unplug()

    def __enter__(self) -> ControllerEmulator:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def plugged(self) -> bool:
        """True while the port exists."""
        return self._plug is not None

    def unplug(self) -> None:
        """Pull the cable: stop serving, close the pty (the host's I/O fails), remove the symlink."""
        plug, self._plug = self._plug, None
        if plug is None:
            return
        # Remove the path first: a host retrying to open must find nothing,
        # not a dead pty.
        self.path.unlink(missing_ok=True)
        plug.close()

    def replug(self) -> None:
        """Plug the cable back: a new pty behind the same path, a freshly reset parser."""
        if self._plug is not None:
            return
        plug = _Plug()
        with self._lock:
            # A real board resets on replug; a frame cut by the unplug must
            # not be glued to the first bytes after it.
            for k, v in self._decoder.counts().items():
                self._past_counts[k] = self._past_counts.get(k, 0) + v
            self._decoder = self._new_decoder()
        plug.thread = threading.Thread(target=self._serve, args=(plug,), name="labpipe-emulator", daemon=True)
        plug.thread.start()
        point_symlink(self.path, plug.slave_path)
        self._plug = plug

    # ---- what the host sees ---------------------------------------------

    def write(self, data: bytes) -> int:
        """Send raw bytes to the host (e.g. garbage); the number the pty took (0 when unplugged)."""
        plug = self._plug
        if plug is None:
            return 0
        try:
            return os.write(plug.master, data)
        except (BlockingIOError, OSError):
            return 0

    # ---- what the emulated controller got -------------------------------

    @property
    def messages(self) -> list[Received]:
        """Every message received so far, in order (a copy)."""
        with self._lock:
            return list(self._messages)

    def triggers(self) -> list[Received]:
        """The TRIGGER messages received so far."""
        return [r for r in self.messages if r.message.kind is MsgType.TRIGGER]

    def wait_for(self, n: int, timeout: float, kind: MsgType | None = None) -> bool:
        """Wait until at least ``n`` messages (of ``kind``, if given) have arrived; False on timeout."""

        def enough() -> bool:
            return sum(1 for r in self._messages if kind is None or r.message.kind is kind) >= n

        with self._lock:
            return self._lock.wait_for(enough, timeout=timeout)

    @property
    def edges(self) -> list[Edge]:
        """Every change of a TTL output so far, in time order (a copy)."""
        with self._lock:
            return list(self._edges)

    def level(self, channel: int) -> int:
        """Current level (0/1) of TTL ``channel``."""
        with self._lock:
            return self._levels[channel]

    @property
    def raw(self) -> bytes:
        """Every byte received (only with ``record_raw=True``)."""
        with self._lock:
            return bytes(self._raw)

    def wait_for_raw(self, n: int, timeout: float) -> bool:
        """Wait until at least ``n`` raw bytes have arrived (``record_raw=True``)."""
        with self._lock:
            return self._lock.wait_for(lambda: len(self._raw) >= n, timeout=timeout)

    def stats(self) -> dict[str, int]:
        """Decoder counters over all plugs (``malformed``, ``bad_crc``, ``resyncs``...) and ACKs sent/dropped."""
        with self._lock:
            out = dict(self._past_counts)
            for k, v in self._decoder.counts().items():
                out[k] = out.get(k, 0) + v
            out["acks_sent"] = self._acks_sent
            out["acks_dropped"] = self._acks_dropped
            return out

    # ---- the serving thread ---------------------------------------------

    def _new_decoder(self) -> Decoder | TextDecoder:
        return Decoder() if self.mode == "binary" else TextDecoder()

    def _serve(self, plug: _Plug) -> None:
        while True:
            ready, _, _ = select.select([plug.master, plug.wake_r], [], [], self._sleep_s())
            if plug.wake_r in ready:
                return
            if plug.master in ready:
                try:
                    data = os.read(plug.master, 4096)
                except BlockingIOError:
                    data = b""
                except OSError:
                    # EIO: no slave descriptor open. We hold one, so this is
                    # transient; do not spin on it.
                    time.sleep(0.005)
                    data = b""
                if data:
                    self._receive(plug, data, time.perf_counter_ns())
            self._end_pulses(time.perf_counter_ns())

    def _sleep_s(self) -> float:
        with self._lock:
            ends = [e for e in self._pulse_end_ns if e is not None]
        if not ends:
            return _POLL_S
        return min(_POLL_S, max(0.0, (min(ends) - time.perf_counter_ns()) / 1e9))

    def _receive(self, plug: _Plug, data: bytes, t_ns: int) -> None:
        acks: list[bytes] = []
        with self._lock:
            if self.record_raw:
                self._raw += data
            for msg in self._decoder.feed(data):
                self._messages.append(Received(msg, t_ns))
                if msg.kind is MsgType.TRIGGER:
                    status = self._apply(msg, t_ns)
                    if self.ack and self.mode == "binary":
                        acks.append(encode_ack(self._tx_seq, time.perf_counter_ns() // 1000, msg.seq, status))
                        self._tx_seq += 1
            self._lock.notify_all()
        for frame in acks:
            self._send_ack(plug, frame)

    def _send_ack(self, plug: _Plug, frame: bytes) -> None:
        try:
            sent = os.write(plug.master, frame) == len(frame)
        except OSError:  # BlockingIOError included: the host is not reading
            sent = False
        with self._lock:
            if sent:
                self._acks_sent += 1
            else:
                self._acks_dropped += 1

    def _apply(self, msg: Message, t_ns: int) -> int:
        """Execute a TRIGGER on the emulated outputs (lock held); the ACK status."""
        ch = msg.channel
        if ch >= self.n_channels:
            return AckStatus.REJECTED
        if msg.action is Action.PULSE:
            self._set_level(ch, 1, t_ns)
            self._pulse_end_ns[ch] = t_ns + msg.pulse_ms * 1_000_000
        else:
            self._pulse_end_ns[ch] = None
            self._set_level(ch, 1 if msg.action is Action.ON else 0, t_ns)
        return AckStatus.DONE

    def _set_level(self, ch: int, level: int, t_ns: int) -> None:
        if self._levels[ch] != level:
            self._levels[ch] = level
            self._edges.append(Edge(t_ns, ch, level))

    def _end_pulses(self, now_ns: int) -> None:
        with self._lock:
            for ch, end in enumerate(self._pulse_end_ns):
                if end is not None and now_ns >= end:
                    self._pulse_end_ns[ch] = None
                    self._set_level(ch, 0, now_ns)
            self._lock.notify_all()
