"""Where live poses come from: a session replay, a UDP socket on localhost, or stdin lines.

Every source yields :class:`Frame` objects, one pose per frame, stamped
with the moment it was *received* (``time.perf_counter_ns()``: the start of
the latency the loop measures), and reports anything it could not use as
an :class:`InputProblem` to a callback: a malformed or truncated message is
counted, logged and skipped; the stream goes on.

Message format (UDP datagrams and stdin lines)
----------------------------------------------
One JSON object per datagram or per line, UTF-8::

    {"frame": 1234, "time": 12.34, "pose": [[x, y, z], [x, y, z], ...]}

``pose``
    one row per skeleton joint, in skeleton order, ``D`` numbers each (the
    model's dimensions: 2 for image-plane models, 3 otherwise) in the
    session's units; ``null`` for a lost joint. A row of ``D + 1`` numbers
    is read as DeepLabCut-Live's ``(x, y[, z], likelihood)``: joints whose
    likelihood is below the source's ``min_confidence`` become missing.
``poses``
    instead of ``pose``, one such array per animal (multi-animal trackers).
``frame`` (optional)
    the tracker's frame counter. A jump forward counts the frames between
    as dropped (the loop feeds them to the forecaster as missing, so its
    window stays aligned in time); a repeated or backward number is a
    malformed message. Without it frames are numbered on arrival.
``time`` (optional)
    the tracker's timestamp in seconds, logged as is.

stdin also takes plain number lines, the Lie-X text layout: ``J x D``
numbers (or ``J x (D + 1)`` with likelihoods) separated by spaces, tabs or
commas, for one animal.

A DeepLabCut-Live processor sends the first form with a few lines::

    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.sendto(json.dumps({"frame": n, "pose": pose.tolist()}).encode(), ("127.0.0.1", 9870))
"""

from __future__ import annotations

import ipaddress
import json
import math
import socket
import time
from dataclasses import dataclass
from typing import Callable, Iterator, TextIO

import numpy as np
from numpy.typing import NDArray

from labpipe.errors import LabpipeError
from labpipe.session import Session

__all__ = ["Frame", "InputProblem", "ReplaySource", "UdpSource", "StdinSource", "parse_message", "DEFAULT_UDP_PORT"]

DEFAULT_UDP_PORT = 9870
_MAX_DATAGRAM = 65507


@dataclass
class Frame:
    """One pose as it reached labpipe.

    Attributes
    ----------
    index : int
        Frame number (the tracker's counter, or the replayed session frame).
    pose : (I, J, D) float64
        Joint positions in the session's units, NaN for missing joints.
    t_recv_ns : int
        ``time.perf_counter_ns()`` when the pose was received.
    t_source : float
        The sender's timestamp in seconds (NaN if it gave none).
    due_ns : int
        For a paced replay, when the frame was due (``t_recv_ns`` otherwise);
        the loop counts an overrun when it is still busy at the next due time.
    """

    index: int
    pose: NDArray[np.float64]
    t_recv_ns: int
    t_source: float = math.nan
    due_ns: int = 0


@dataclass
class InputProblem:
    """A message the loop could not use, or frames that never came."""

    t_ns: int
    where: str
    problem: str
    dropped_frames: int = 0


ProblemSink = Callable[[InputProblem], None]


def _ignore(_: InputProblem) -> None:
    pass


def _rows_to_pose(rows: object, n_joints: int, dims: int, min_confidence: float) -> NDArray[np.float64]:
    """One animal's ``pose`` rows -> (J, D); raises ValueError with the reason."""
    if not isinstance(rows, list) or len(rows) != n_joints:
        got = len(rows) if isinstance(rows, list) else type(rows).__name__
        raise ValueError(f"expected {n_joints} joint rows, found {got}")
    out = np.full((n_joints, dims), np.nan)
    for j, row in enumerate(rows):
        if row is None:
            continue
        if not isinstance(row, list) or len(row) not in (dims, dims + 1):
            raise ValueError(f"joint {j}: expected {dims} numbers (or {dims + 1} with a likelihood), found {row!r:.40}")
        try:
            vals = [math.nan if v is None else float(v) for v in row]
        except (TypeError, ValueError):
            raise ValueError(f"joint {j}: not a number in {row!r:.40}") from None
        if len(vals) == dims + 1 and not vals[dims] >= min_confidence:
            continue
        out[j] = vals[:dims]
    return out


def parse_message(text: str, n_individuals: int, n_joints: int, dims: int,
                  min_confidence: float = 0.0) -> tuple[NDArray[np.float64], int | None, float]:
    """Decode one message (module docstring) -> pose (I, J, D), frame or None, time or NaN.

    Raises
    ------
    ValueError
        With a short reason, for anything that is not a well-formed pose.
    """
    text = text.strip()
    if not text:
        raise ValueError("empty message")
    if text[0] != "{":
        return _number_line(text, n_individuals, n_joints, dims, min_confidence), None, math.nan
    try:
        msg = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ValueError(f"not JSON ({exc.msg} at char {exc.pos})") from None
    if not isinstance(msg, dict):
        raise ValueError("expected a JSON object")
    if "poses" in msg:
        poses = msg["poses"]
        if not isinstance(poses, list) or len(poses) != n_individuals:
            raise ValueError(f"'poses' must hold {n_individuals} animals")
        pose = np.stack([_rows_to_pose(p, n_joints, dims, min_confidence) for p in poses])
    elif "pose" in msg:
        if n_individuals != 1:
            raise ValueError(f"'pose' holds one animal; this stream has {n_individuals}: send 'poses'")
        pose = _rows_to_pose(msg["pose"], n_joints, dims, min_confidence)[None]
    else:
        raise ValueError("no 'pose' or 'poses' field")
    frame = msg.get("frame")
    if frame is not None and (not isinstance(frame, int) or isinstance(frame, bool) or frame < 0):
        raise ValueError(f"'frame' must be a non-negative integer, found {frame!r:.20}")
    t = msg.get("time", math.nan)
    try:
        t = float(t)
    except (TypeError, ValueError):
        raise ValueError(f"'time' must be a number, found {t!r:.20}") from None
    return pose, frame, t


def _number_line(text: str, n_individuals: int, n_joints: int, dims: int, min_confidence: float) -> NDArray[np.float64]:
    if n_individuals != 1:
        raise ValueError("number lines hold one animal; send JSON 'poses' for several")
    try:
        vals = np.array([float(v) for v in text.replace(",", " ").split()])
    except ValueError:
        raise ValueError(f"not a number line: {text:.40}") from None
    if vals.size == n_joints * dims:
        return vals.reshape(1, n_joints, dims)
    if vals.size == n_joints * (dims + 1):
        rows = vals.reshape(n_joints, dims + 1)
        pose = rows[:, :dims].copy()
        pose[~(rows[:, dims] >= min_confidence)] = np.nan
        return pose[None]
    raise ValueError(f"expected {n_joints * dims} numbers ({n_joints} joints x {dims}), found {vals.size}")


class _Numbering:
    """Frame numbers of a stream: checks order, counts gaps."""

    def __init__(self) -> None:
        self.last: int | None = None

    def next(self, given: int | None) -> tuple[int, int]:
        """-> (frame index, frames missing before it); ValueError for a repeat or a step back."""
        if given is None:
            idx = 0 if self.last is None else self.last + 1
            self.last = idx
            return idx, 0
        if self.last is not None and given <= self.last:
            raise ValueError(f"frame {given} after frame {self.last} (repeated or out of order)")
        gap = 0 if self.last is None else given - self.last - 1
        self.last = given
        return given, gap


class ReplaySource:
    """A session's frames, at a fixed rate or as fast as the loop takes them.

    Parameters
    ----------
    session : Session
        Poses ``(T, I, J, D)``; every frame is delivered, none skipped.
    rate_hz : float or None
        Frames per second to pace the replay at (the session's own ``fps``
        for real time; more to load the loop as a faster camera would);
        ``None``: as fast as possible, each frame when the loop asks.
    start, stop : int
        Frame range to play.
    """

    def __init__(self, session: Session, rate_hz: float | None, start: int = 0, stop: int | None = None) -> None:
        if rate_hz is not None and not rate_hz > 0:
            raise LabpipeError(f"replay rate must be > 0 frames/s, got {rate_hz}")
        self.keypoints = session.keypoints
        self.rate_hz = rate_hz
        self.start = int(start)
        self.stop = session.n_frames if stop is None else min(int(stop), session.n_frames)
        self.period_ns = 0 if rate_hz is None else int(round(1e9 / rate_hz))

    def __iter__(self) -> Iterator[Frame]:
        t0 = time.perf_counter_ns()
        for k, idx in enumerate(range(self.start, self.stop)):
            if self.period_ns:
                due = t0 + k * self.period_ns
                _wait_until(due)
                now = time.perf_counter_ns()
            else:
                now = due = time.perf_counter_ns()
            yield Frame(index=idx, pose=self.keypoints[idx], t_recv_ns=now, due_ns=due)

    def close(self) -> None:
        pass


def _wait_until(t_ns: int) -> None:
    """Sleep until ``t_ns`` (perf_counter), spinning for the last 0.3 ms for sub-ms accuracy."""
    while True:
        left = t_ns - time.perf_counter_ns()
        if left <= 0:
            return
        if left > 300_000:
            time.sleep((left - 300_000) / 1e9)


def _is_loopback(host: str) -> bool:
    if host in ("localhost",):
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


class UdpSource:
    """Poses in UDP datagrams (module docstring), bound to localhost unless asked otherwise.

    Parameters
    ----------
    host, port
        Address to bind. Anything but a loopback address needs
        ``allow_remote=True`` (``labpipe live --allow-remote``): a closed
        loop should not take poses from the network by accident.
    n_individuals, n_joints, dims
        Shape every pose must have.
    on_problem
        Called with every malformed datagram and every frame gap.
    min_confidence
        Likelihood below which a joint counts as missing.
    idle_timeout_s
        Stop after this long without a datagram (``None``: wait forever,
        until :meth:`close`).
    """

    def __init__(self, host: str, port: int, n_individuals: int, n_joints: int, dims: int,
                 on_problem: ProblemSink = _ignore, min_confidence: float = 0.0,
                 allow_remote: bool = False, idle_timeout_s: float | None = None) -> None:
        if not allow_remote and not _is_loopback(host):
            raise LabpipeError(
                f"udp {host}:{port}: not a localhost address; pass --allow-remote to take poses from the network"
            )
        self.shape = (n_individuals, n_joints, dims)
        self.on_problem = on_problem
        self.min_confidence = float(min_confidence)
        self.idle_timeout_s = idle_timeout_s
        self.sock = socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self.sock.bind((host, int(port)))
        except OSError as exc:
            self.sock.close()
            raise LabpipeError(f"udp {host}:{port}: cannot bind ({exc.strerror or exc})") from None
        self.address = self.sock.getsockname()
        self.sock.settimeout(0.1)  # wake up to notice close() and the idle timeout
        self._closed = False

    def __iter__(self) -> Iterator[Frame]:
        numbering = _Numbering()
        last_rx = time.monotonic()
        while not self._closed:
            try:
                data = self.sock.recv(_MAX_DATAGRAM)
            except socket.timeout:
                if self.idle_timeout_s is not None and time.monotonic() - last_rx > self.idle_timeout_s:
                    return
                continue
            except OSError:
                return  # closed under us
            now = time.perf_counter_ns()
            last_rx = time.monotonic()
            frame = _decode(data, self.shape, self.min_confidence, numbering, now, self.on_problem, "udp")
            if frame is not None:
                yield frame

    def close(self) -> None:
        self._closed = True
        self.sock.close()


def _decode(data: bytes | str, shape: tuple[int, int, int], min_conf: float, numbering: _Numbering,
            now: int, on_problem: ProblemSink, where: str) -> Frame | None:
    try:
        text = data.decode("utf-8") if isinstance(data, bytes) else data
        pose, given, t_src = parse_message(text, *shape, min_confidence=min_conf)
        idx, gap = numbering.next(given)
    except (UnicodeDecodeError, ValueError) as exc:
        on_problem(InputProblem(now, where, f"skipped message: {exc}"))
        return None
    if gap:
        on_problem(InputProblem(now, where, f"{gap} frame(s) missing before frame {idx}", dropped_frames=gap))
    return Frame(index=idx, pose=pose, t_recv_ns=now, t_source=t_src, due_ns=now)


class StdinSource:
    """Poses as lines of text (module docstring), e.g. piped from a tracker script."""

    def __init__(self, stream: TextIO, n_individuals: int, n_joints: int, dims: int,
                 on_problem: ProblemSink = _ignore, min_confidence: float = 0.0) -> None:
        self.stream = stream
        self.shape = (n_individuals, n_joints, dims)
        self.on_problem = on_problem
        self.min_confidence = float(min_confidence)

    def __iter__(self) -> Iterator[Frame]:
        numbering = _Numbering()
        for n, line in enumerate(self.stream, start=1):
            if not line.strip() or line.lstrip().startswith("#"):
                continue
            now = time.perf_counter_ns()
            frame = _decode(line, self.shape, self.min_confidence, numbering, now, self.on_problem, f"stdin:{n}")
            if frame is not None:
                yield frame

    def close(self) -> None:
        pass
