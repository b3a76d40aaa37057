"""Wire protocol between labpipe and the stimulus controller.

Two encodings share one set of messages (``docs/serial-protocol.md``
documents both byte by byte):

Binary (default)
    Each message is a *body* (header, payload, CRC) that is COBS-encoded
    and framed by a 0x00 byte on each side::

        0x00 | COBS( ver/type u8 | seq u16 | t_us u32 | payload | crc u16 ) | 0x00

    All multi-byte fields are little-endian (the byte order of AVR and ARM
    microcontrollers, so the firmware copies them without swapping).
    ``seq`` counts messages modulo 2**16; ``t_us`` is the sender's
    monotonic clock in microseconds modulo 2**32 (it wraps every 71.6
    minutes; receivers compare timestamps by unsigned difference). The CRC
    is CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection, no final
    xor) over every body byte before it. COBS removes every 0x00 from the
    body, so a receiver that lost or gained bytes is back in step at the
    next 0x00: at most the damaged frame is lost.

Plain text
    One ASCII line per message for sketches that use ``Serial.parseInt``:
    ``T <rule> <channel> <pulse_ms>`` (pulse), ``S <rule> <channel> <0|1>``
    (switch off/on) and ``H`` (heartbeat). Text carries no sequence number,
    timestamp, lead time, pose or ACK.

Decoding never raises on bad input: :class:`Decoder` and
:class:`TextDecoder` count what they discard and go on. Encoding raises
:class:`~labpipe.errors.LabpipeError` for a field out of range (a rule file
asking for a 70 s pulse, channel 300), since those are the user's to fix.
"""

from __future__ import annotations

import binascii
import enum
import operator
import struct
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from labpipe.errors import LabpipeError

VERSION = 1
"""Protocol version, in the high nibble of each body's first byte."""

HEADER_SIZE = 7
"""ver/type (1) + seq (2) + t_us (4) bytes."""

CRC_SIZE = 2
MIN_BODY = HEADER_SIZE + CRC_SIZE
MAX_BODY = 255
"""Largest body (header + payload + CRC) a receiver accepts; the firmware's buffer size."""

MAX_ENCODED = MAX_BODY + (MAX_BODY + 253) // 254
"""Largest COBS encoding of a MAX_BODY body (one code byte per 254 data bytes, at least one)."""

MAX_POSE_VALUES = (MAX_BODY - MIN_BODY - 2) // 4
"""Float32 values that fit in one POSE frame (61: e.g. 20 joints in 3-D)."""

MAX_TEXT_LINE = 64
"""Longest text line (without its newline) a :class:`TextDecoder` accepts."""

SEQ_MOD = 1 << 16
T_US_MOD = 1 << 32


class MsgType(enum.IntEnum):
    """Message type, the low nibble of the body's first byte."""

    TRIGGER = 1
    POSE = 2
    HEARTBEAT = 3
    ACK = 4


class Action(enum.IntEnum):
    """What a TRIGGER does to its TTL channel."""

    PULSE = 0  # high for pulse_ms, then low
    ON = 1  # high until an OFF (or, by firmware option, until heartbeats stop)
    OFF = 2  # low now


class AckStatus(enum.IntEnum):
    """Status byte of an ACK."""

    DONE = 0  # the controller executed the trigger
    REJECTED = 1  # well-formed, but the controller cannot do it (no such channel)


_HEADER = struct.Struct("<BHI")
_TRIGGER = struct.Struct("<BHIBBBHh")
_HEARTBEAT = struct.Struct("<BHIB")
_ACK = struct.Struct("<BHIHB")
_POSE_HEAD = struct.Struct("<BHIBB")
_CRC = struct.Struct("<H")

_CODE = tuple(bytes((n + 1,)) for n in range(254))  # COBS code byte for a run of n bytes

_PAYLOAD_SIZE = {MsgType.TRIGGER: 7, MsgType.HEARTBEAT: 1, MsgType.ACK: 3}


@dataclass(frozen=True, eq=False)
class Message:
    """One decoded message.

    Fields that a message type does not carry keep their defaults. Messages
    parsed from text have ``seq == t_us == -1`` (text carries neither).

    Attributes
    ----------
    kind
        Message type.
    seq
        Sender's sequence number, 0..65535 (wraps).
    t_us
        Sender's monotonic clock at encoding, microseconds, 0..2**32-1 (wraps).
    rule_id, channel, action, pulse_ms, lead_ms
        TRIGGER: the rule that fired, the TTL channel, what to do, the pulse
        length in ms (PULSE only) and how far ahead, in ms, the forecast that
        fired the rule looked (negative: the rule fired on the past).
    positions
        POSE: (J, D) float32, in the session's units; NaN = joint missing.
    status
        HEARTBEAT: sender's status byte (0 = all well). ACK: :class:`AckStatus`.
    acked_seq
        ACK: the TRIGGER sequence number acknowledged.
    """

    kind: MsgType
    seq: int
    t_us: int
    rule_id: int = 0
    channel: int = 0
    action: Action = Action.PULSE
    pulse_ms: int = 0
    lead_ms: int = 0
    positions: NDArray[np.float32] | None = field(default=None, repr=False)
    status: int = 0
    acked_seq: int = 0

    def __eq__(self, other: object) -> bool:
        # A dataclass's own __eq__ would compare the position arrays with ==,
        # which is ambiguous for arrays; compare them bitwise (NaN == NaN).
        if not isinstance(other, Message):
            return NotImplemented
        mine, theirs = self.positions, other.positions
        if (mine is None) != (theirs is None):
            return False
        if mine is not None and (mine.shape != theirs.shape or mine.tobytes() != theirs.tobytes()):
            return False
        keys = ("kind", "seq", "t_us", "rule_id", "channel", "action", "pulse_ms", "lead_ms", "status", "acked_seq")
        return all(getattr(self, k) == getattr(other, k) for k in keys)

    __hash__ = None  # type: ignore[assignment]  # mutable array inside


# --------------------------------------------------------------------------
# Checksum and framing
# --------------------------------------------------------------------------


def crc16(data: bytes) -> int:
    """CRC-16/CCITT-FALSE of ``data``: poly 0x1021, init 0xFFFF, MSB first.

    ``crc16(b"123456789") == 0x29B1`` (the catalogue's check value).
    ``binascii.crc_hqx`` is this CRC, computed in C.
    """
    return binascii.crc_hqx(data, 0xFFFF)


def cobs_encode(data: bytes) -> bytes:
    """Consistent Overhead Byte Stuffing: ``data`` with every 0x00 removed.

    Each run of up to 254 non-zero bytes is preceded by a code byte, one
    more than the run's length; a code below 0xFF stands for the run plus a
    0x00 that follows it (except at the very end). The output is 1 byte
    longer than the input per started 254 bytes, and contains no 0x00.
    """
    runs = data.split(b"\x00")
    if all(len(run) < 254 for run in runs):  # every run fits one group: all but huge poses
        return b"".join([_CODE[len(run)] + run for run in runs])
    out = bytearray()
    for run in runs:
        while len(run) >= 254:
            out.append(0xFF)
            out += run[:254]
            run = run[254:]
        out.append(len(run) + 1)
        out += run
    return bytes(out)


def cobs_decode(data: bytes) -> bytes | None:
    """Inverse of :func:`cobs_encode`; None if ``data`` is not a COBS encoding.

    ``data`` holds no delimiter. It is invalid if it contains a 0x00 or a
    code byte announces more bytes than are left.
    """
    out = bytearray()
    i, n = 0, len(data)
    while i < n:
        code = data[i]
        end = i + code
        if code == 0 or end > n:
            return None
        out += data[i + 1 : end]
        i = end
        if code != 0xFF and i < n:
            out.append(0)
    return bytes(out)


def _frame(body: bytes) -> bytes:
    """Add the CRC to ``body`` and frame it: 0x00, COBS(body + crc), 0x00.

    The leading 0x00 ends whatever partial frame the receiver holds (noise,
    a frame cut by a reconnect), so the first frame after it is never lost.
    """
    return b"\x00" + cobs_encode(body + _CRC.pack(crc16(body))) + b"\x00"


# --------------------------------------------------------------------------
# Encoding
# --------------------------------------------------------------------------


def _uint(name: str, value: Any, bits: int) -> int:
    v = operator.index(value)
    if not 0 <= v < (1 << bits):
        raise LabpipeError(f"{name} must be 0..{(1 << bits) - 1} (u{bits} on the wire), got {v}")
    return v


def _action(value: Action | int | str) -> Action:
    """An :class:`Action` from the enum, its value or its name (``"pulse"``)."""
    if type(value) is Action:
        return value  # the common case first: Action(...) on a member costs a microsecond
    if isinstance(value, str):
        try:
            return Action[value.upper()]
        except KeyError:
            raise LabpipeError(f"trigger action must be pulse, on or off, got {value!r}") from None
    try:
        return Action(operator.index(value))
    except ValueError:
        raise LabpipeError(f"trigger action must be 0 (pulse), 1 (on) or 2 (off), got {value!r}") from None


def _type_byte(kind: MsgType) -> int:
    return (VERSION << 4) | kind


def encode_trigger(
    seq: int,
    t_us: int,
    rule_id: int,
    channel: int,
    action: Action | int | str,
    pulse_ms: int,
    lead_ms: int,
) -> bytes:
    """A framed TRIGGER, ready to write to the port (19 bytes on the wire).

    Parameters
    ----------
    seq
        Sequence number; taken modulo 2**16, so a running counter may be passed.
    t_us
        Sender's monotonic clock, microseconds; taken modulo 2**32.
    rule_id
        Rule that fired, 0..255.
    channel
        TTL channel of the controller, 0..255.
    action
        :class:`Action`, its value or name ("pulse", "on", "off").
    pulse_ms
        Pulse length, 1..65535 ms for a pulse; ignored by the controller otherwise.
    lead_ms
        How far ahead the forecast looked, ms, -32768..32767.
    """
    act = _action(action)
    pulse = _uint("pulse_ms", pulse_ms, 16)
    if act is Action.PULSE and pulse == 0:
        raise LabpipeError("pulse_ms must be at least 1 for a pulse, got 0")
    lead = operator.index(lead_ms)
    if not -(1 << 15) <= lead < (1 << 15):
        raise LabpipeError(f"lead_ms must be -32768..32767 (i16 on the wire), got {lead}")
    body = _TRIGGER.pack(
        _type_byte(MsgType.TRIGGER),
        operator.index(seq) % SEQ_MOD,
        operator.index(t_us) % T_US_MOD,
        _uint("rule_id", rule_id, 8),
        _uint("channel", channel, 8),
        act,
        pulse,
        lead,
    )
    return _frame(body)


def encode_pose(seq: int, t_us: int, positions: NDArray[np.floating]) -> bytes:
    """A framed POSE: a (J, D) array of positions as little-endian float32.

    At most :data:`MAX_POSE_VALUES` (61) values fit (J * D); NaN marks a
    missing joint. Values are rounded to float32 (7 significant digits).
    """
    pos = np.asarray(positions)
    if pos.ndim != 2:
        raise LabpipeError(f"pose positions must be a (joints, dims) array, got shape {pos.shape}")
    n_joints, dims = pos.shape
    if n_joints * dims > MAX_POSE_VALUES or n_joints > 255 or dims > 255:
        raise LabpipeError(
            f"pose of {n_joints} joints x {dims} dims does not fit one frame "
            f"(at most {MAX_POSE_VALUES} values); send fewer joints"
        )
    head = _POSE_HEAD.pack(
        _type_byte(MsgType.POSE), operator.index(seq) % SEQ_MOD, operator.index(t_us) % T_US_MOD, n_joints, dims
    )
    return _frame(head + pos.astype("<f4").tobytes())


def encode_heartbeat(seq: int, t_us: int, status: int = 0) -> bytes:
    """A framed HEARTBEAT: 'the host is alive'; ``status`` 0 = all well."""
    body = _HEARTBEAT.pack(
        _type_byte(MsgType.HEARTBEAT), operator.index(seq) % SEQ_MOD, operator.index(t_us) % T_US_MOD,
        _uint("status", status, 8),
    )
    return _frame(body)


def encode_ack(seq: int, t_us: int, acked_seq: int, status: int = AckStatus.DONE) -> bytes:
    """A framed ACK, as the controller sends it for each TRIGGER it received.

    ``seq`` and ``t_us`` are the controller's own counter and clock;
    ``acked_seq`` is the TRIGGER's sequence number; ``status`` is an
    :class:`AckStatus`.
    """
    body = _ACK.pack(
        _type_byte(MsgType.ACK), operator.index(seq) % SEQ_MOD, operator.index(t_us) % T_US_MOD,
        operator.index(acked_seq) % SEQ_MOD, _uint("status", status, 8),
    )
    return _frame(body)


# --------------------------------------------------------------------------
# Decoding
# --------------------------------------------------------------------------


def parse_body(body: bytes) -> Message | None:
    """The message in a CRC-checked body (CRC excluded); None if it is not one.

    Not one: another protocol version, an unknown type, a payload of the
    wrong length for its type, or a TRIGGER action outside 0..2.
    """
    ver_type, seq, t_us = _HEADER.unpack_from(body)
    if ver_type >> 4 != VERSION:
        return None
    try:
        kind = MsgType(ver_type & 0x0F)
    except ValueError:
        return None
    payload = len(body) - HEADER_SIZE
    if kind is MsgType.POSE:
        if payload < 2:
            return None
        n_joints, dims = body[HEADER_SIZE], body[HEADER_SIZE + 1]
        if payload != 2 + 4 * n_joints * dims:
            return None
        values = np.frombuffer(body, dtype="<f4", offset=HEADER_SIZE + 2).astype(np.float32)
        return Message(kind, seq, t_us, positions=values.reshape(n_joints, dims))
    if payload != _PAYLOAD_SIZE[kind]:
        return None
    if kind is MsgType.TRIGGER:
        _, _, _, rule_id, channel, action, pulse_ms, lead_ms = _TRIGGER.unpack(body)
        if action > Action.OFF:
            return None
        return Message(kind, seq, t_us, rule_id=rule_id, channel=channel, action=Action(action),
                       pulse_ms=pulse_ms, lead_ms=lead_ms)
    if kind is MsgType.HEARTBEAT:
        return Message(kind, seq, t_us, status=body[HEADER_SIZE])
    _, _, _, acked_seq, status = _ACK.unpack(body)
    return Message(kind, seq, t_us, acked_seq=acked_seq, status=status)


class Decoder:
    """Streaming decoder of binary frames; feed it whatever the port returned.

    Bytes are split at each 0x00. Each non-empty chunk between two
    delimiters is one candidate frame and lands in exactly one counter:

    ``messages``
        decoded;
    ``resyncs``
        not frame-shaped: invalid COBS, a body shorter than 9 bytes or longer
        than :data:`MAX_BODY` (lost or inserted bytes, two frames run together
        by a lost delimiter, line noise);
    ``bad_crc``
        frame-shaped but the CRC does not match (flipped bits);
    ``malformed``
        CRC good but not a message of this protocol (version, type, payload
        length or action): a sender bug or a version mismatch.

    Bytes after the last delimiter wait for the next :meth:`feed`. The
    firmware's C parser (``rigs/controller``) classifies identically.
    """

    def __init__(self) -> None:
        self.messages = 0
        self.bad_crc = 0
        self.malformed = 0
        self.resyncs = 0
        self._pending = bytearray()
        self._overflow = False  # the pending chunk is already longer than any frame

    def feed(self, data: bytes) -> list[Message]:
        """Messages completed by ``data``, in order; never raises on content."""
        out: list[Message] = []
        chunks = bytes(data).split(b"\x00")
        for chunk in chunks[:-1]:
            self._take(chunk)
            self._finish(out)
        self._take(chunks[-1])
        return out

    def counts(self) -> dict[str, int]:
        """The four counters as a dict."""
        return {"messages": self.messages, "bad_crc": self.bad_crc, "malformed": self.malformed,
                "resyncs": self.resyncs}

    def _take(self, chunk: bytes) -> None:
        # Memory stays bounded on a stream without delimiters: once a chunk
        # cannot be a frame any more, only the fact is kept.
        if self._overflow:
            return
        self._pending += chunk
        if len(self._pending) > MAX_ENCODED:
            self._overflow = True
            self._pending.clear()

    def _finish(self, out: list[Message]) -> None:
        chunk, overflow = bytes(self._pending), self._overflow
        self._pending.clear()
        self._overflow = False
        if not chunk and not overflow:
            return  # consecutive delimiters: nothing between them
        body = None if overflow else cobs_decode(chunk)
        if body is None or not MIN_BODY <= len(body) <= MAX_BODY:
            self.resyncs += 1
            return
        if crc16(body[:-CRC_SIZE]) != _CRC.unpack_from(body, len(body) - CRC_SIZE)[0]:
            self.bad_crc += 1
            return
        msg = parse_body(body[:-CRC_SIZE])
        if msg is None:
            self.malformed += 1
            return
        self.messages += 1
        out.append(msg)


def format_message(msg: Message) -> str:
    """One line describing ``msg``; the same text as ``rigs/controller/host/host_decode``.

    POSE values are printed with 9 significant digits (enough to restore a
    float32 exactly).
    """
    head = f"seq={msg.seq} t={msg.t_us}"
    if msg.kind is MsgType.TRIGGER:
        return (f"TRIGGER {head} rule={msg.rule_id} channel={msg.channel} action={msg.action.name.lower()} "
                f"pulse={msg.pulse_ms} lead={msg.lead_ms}")
    if msg.kind is MsgType.POSE:
        assert msg.positions is not None
        j, d = msg.positions.shape
        values = ",".join("%.9g" % v for v in msg.positions.ravel().tolist())
        return f"POSE {head} joints={j} dims={d} values={values}"
    if msg.kind is MsgType.HEARTBEAT:
        return f"HEARTBEAT {head} status={msg.status}"
    return f"ACK {head} acked={msg.acked_seq} status={msg.status}"


# --------------------------------------------------------------------------
# Plain text
# --------------------------------------------------------------------------


def encode_text_trigger(rule_id: int, channel: int, action: Action | int | str, pulse_ms: int) -> bytes:
    """A text TRIGGER line: ``T <rule> <channel> <pulse_ms>\\n`` or ``S <rule> <channel> <0|1>\\n``."""
    act = _action(action)
    rule, chan = _uint("rule_id", rule_id, 8), _uint("channel", channel, 8)
    if act is Action.PULSE:
        pulse = _uint("pulse_ms", pulse_ms, 16)
        if pulse == 0:
            raise LabpipeError("pulse_ms must be at least 1 for a pulse, got 0")
        return f"T {rule} {chan} {pulse}\n".encode("ascii")
    return f"S {rule} {chan} {1 if act is Action.ON else 0}\n".encode("ascii")


def encode_text_heartbeat() -> bytes:
    """The text HEARTBEAT line, ``H\\n``."""
    return b"H\n"


def _small_int(field_text: str, bits: int) -> int | None:
    if not (field_text.isascii() and field_text.isdigit()):  # no sign, spaces or "0x"
        return None
    v = int(field_text)
    return v if v < (1 << bits) else None


def parse_text_line(line: bytes | str) -> Message | None:
    """The message on one text line (newline and a trailing CR optional); None if not one."""
    if isinstance(line, bytes):
        try:
            line = line.decode("ascii")
        except UnicodeDecodeError:
            return None
    fields = line.rstrip("\r\n").split(" ")
    if fields == ["H"]:
        return Message(MsgType.HEARTBEAT, -1, -1)
    if len(fields) != 4 or fields[0] not in ("T", "S"):
        return None
    rule, chan = _small_int(fields[1], 8), _small_int(fields[2], 8)
    value = _small_int(fields[3], 16)
    if rule is None or chan is None or value is None:
        return None
    if fields[0] == "T":
        if value == 0:
            return None
        return Message(MsgType.TRIGGER, -1, -1, rule_id=rule, channel=chan, action=Action.PULSE, pulse_ms=value)
    if value > 1:
        return None
    return Message(MsgType.TRIGGER, -1, -1, rule_id=rule, channel=chan, action=Action.ON if value else Action.OFF)


class TextDecoder:
    """Streaming decoder of text lines; counts ``messages`` and ``malformed``.

    Blank lines are skipped; a line longer than :data:`MAX_TEXT_LINE`
    characters counts once as malformed and is skipped to its newline.
    """

    def __init__(self) -> None:
        self.messages = 0
        self.malformed = 0
        self._pending = bytearray()
        self._overflow = False

    def feed(self, data: bytes) -> list[Message]:
        """Messages completed by ``data``, in order; never raises on content."""
        out: list[Message] = []
        lines = bytes(data).split(b"\n")
        for line in lines[:-1]:
            self._take(line)
            self._finish(out)
        self._take(lines[-1])
        return out

    def counts(self) -> dict[str, int]:
        """The counters as a dict."""
        return {"messages": self.messages, "malformed": self.malformed}

    def _take(self, part: bytes) -> None:
        if self._overflow:
            return
        self._pending += part
        if len(self._pending) > MAX_TEXT_LINE + 1:  # + 1 for a CR before the newline
            self._overflow = True
            self._pending.clear()

    def _finish(self, out: list[Message]) -> None:
        line, overflow = bytes(self._pending), self._overflow
        self._pending.clear()
        self._overflow = False
        if not overflow and not line.strip():
            return
        msg = None if overflow else parse_text_line(line)
        if msg is None:
            self.malformed += 1
            return
        self.messages += 1
        out.append(msg)
