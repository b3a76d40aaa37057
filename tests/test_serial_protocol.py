"""The wire protocol: round trips, framing recovery, and a decoder that never raises."""

from __future__ import annotations

import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from labpipe.errors import LabpipeError
from labpipe.live import protocol as P
from labpipe.live.protocol import Action, Decoder, Message, MsgType, TextDecoder


def decode_all(data: bytes) -> tuple[list[Message], Decoder]:
    dec = Decoder()
    return dec.feed(data), dec


def test_crc_is_ccitt_false():
    assert P.crc16(b"123456789") == 0x29B1
    assert P.crc16(b"") == 0xFFFF


@pytest.mark.parametrize("data", [b"", b"\x00", b"\x00\x00", b"\x11\x22\x00\x33", bytes(range(1, 255)),
                                  bytes(range(256)) * 3, b"\x01" * 254 + b"\x00" + b"\x02" * 300])
def test_cobs_round_trip_and_no_zero(data):
    enc = P.cobs_encode(data)
    assert b"\x00" not in enc
    assert P.cobs_decode(enc) == data
    assert len(enc) <= len(data) + len(data) // 254 + 1


def test_cobs_rejects_truncated_groups():
    assert P.cobs_decode(b"\x05ab") is None  # the code announces 4 bytes, 2 came
    assert P.cobs_decode(b"\x02a\x00") is None


def test_trigger_layout_byte_by_byte():
    frame = P.encode_trigger(0x1234, 0xA1B2C3D4, 7, 2, "pulse", 500, -40)
    body = P.cobs_decode(frame[1:-1])
    assert frame[0] == 0 and frame[-1] == 0 and b"\x00" not in frame[1:-1]
    assert len(frame) == 19 and len(body) == 16
    assert body[0] == 0x11  # version 1, type TRIGGER
    assert body[1:3] == b"\x34\x12"  # seq, little-endian
    assert body[3:7] == b"\xd4\xc3\xb2\xa1"  # t_us
    assert body[7:14] == bytes([7, 2, 0]) + struct.pack("<Hh", 500, -40)
    assert struct.unpack("<H", body[14:])[0] == P.crc16(body[:14])


ROUND_TRIPS = [
    (P.encode_trigger(1, 2, 3, 4, "pulse", 5, 6),
     Message(MsgType.TRIGGER, 1, 2, rule_id=3, channel=4, action=Action.PULSE, pulse_ms=5, lead_ms=6)),
    (P.encode_trigger(65535, 2**32 - 1, 255, 255, Action.ON, 65535, -32768),
     Message(MsgType.TRIGGER, 65535, 2**32 - 1, rule_id=255, channel=255, action=Action.ON, pulse_ms=65535,
             lead_ms=-32768)),
    (P.encode_trigger(0, 0, 0, 0, 2, 0, 32767),
     Message(MsgType.TRIGGER, 0, 0, action=Action.OFF, lead_ms=32767)),
    (P.encode_heartbeat(9, 10), Message(MsgType.HEARTBEAT, 9, 10)),
    (P.encode_heartbeat(9, 10, status=0x80), Message(MsgType.HEARTBEAT, 9, 10, status=0x80)),
    (P.encode_ack(11, 12, 13), Message(MsgType.ACK, 11, 12, acked_seq=13)),
    (P.encode_ack(11, 12, 65535, P.AckStatus.REJECTED), Message(MsgType.ACK, 11, 12, acked_seq=65535, status=1)),
]


@pytest.mark.parametrize("frame,expected", ROUND_TRIPS)
def test_round_trip(frame, expected):
    msgs, dec = decode_all(frame)
    assert msgs == [expected]
    assert dec.counts() == {"messages": 1, "bad_crc": 0, "malformed": 0, "resyncs": 0}


def test_seq_and_timestamp_wrap():
    msgs, _ = decode_all(P.encode_trigger(65536 + 5, 2**32 + 7, 1, 1, "pulse", 1, 0)
                         + P.encode_heartbeat(-1, -1) + P.encode_ack(70000, 2**40, 65536 * 3 + 2))
    assert [(m.seq, m.t_us) for m in msgs] == [(5, 7), (65535, 2**32 - 1), (70000 - 65536, 0)]
    assert msgs[2].acked_seq == 2


@pytest.mark.parametrize("shape", [(1, 1), (20, 3), (61, 1), (1, 61), (0, 3)])
def test_pose_round_trip(shape, rng):
    pos = rng.normal(size=shape) * 1e3
    if pos.size:
        pos.flat[0] = np.nan  # a missing joint
    (msg,), _ = decode_all(P.encode_pose(3, 4, pos))
    assert msg.kind is MsgType.POSE and (msg.seq, msg.t_us) == (3, 4)
    assert msg.positions.shape == shape and msg.positions.dtype == np.float32
    np.testing.assert_array_equal(msg.positions, pos.astype(np.float32))


def test_pose_limits():
    P.encode_pose(0, 0, np.zeros((20, 3)))  # a mouse in 3-D fits
    with pytest.raises(LabpipeError, match="does not fit one frame"):
        P.encode_pose(0, 0, np.zeros((31, 2)))
    with pytest.raises(LabpipeError, match="shape"):
        P.encode_pose(0, 0, np.zeros(6))


def test_largest_pose_is_the_largest_body():
    frame = P.encode_pose(0, 0, np.ones((P.MAX_POSE_VALUES, 1)))
    assert len(P.cobs_decode(frame[1:-1])) == P.MAX_BODY  # 7 + 2 + 61 * 4 + 2


@pytest.mark.parametrize("kwargs,match", [
    (dict(rule_id=256), "rule_id must be 0..255"),
    (dict(channel=-1), "channel must be 0..255"),
    (dict(pulse_ms=70000), "pulse_ms must be 0..65535"),
    (dict(pulse_ms=0), "at least 1 for a pulse"),
    (dict(lead_ms=40000), "lead_ms must be -32768..32767"),
    (dict(action="blink"), "pulse, on or off"),
    (dict(action=3), "0 \\(pulse\\), 1 \\(on\\) or 2 \\(off\\)"),
])
def test_encoder_refuses_out_of_range(kwargs, match):
    args = dict(seq=0, t_us=0, rule_id=1, channel=0, action="pulse", pulse_ms=10, lead_ms=0) | kwargs
    with pytest.raises(LabpipeError, match=match):
        P.encode_trigger(**args)


def test_decoder_counts_each_kind_of_damage():
    good = P.encode_trigger(1, 2, 3, 0, "pulse", 5, 0)
    flipped = bytearray(good)
    flipped[5] ^= 0x04  # a payload bit (never turns into a 0x00: that byte is 0x01)
    body = bytes([0x14]) + bytes(6) + bytes(3)  # version 1, type ACK, payload 3
    wrong_version = P._frame(bytes([0x24]) + body[1:])
    unknown_type = P._frame(bytes([0x1F]) + body[1:])
    short_payload = P._frame(bytes([0x11]) + bytes(6) + bytes(6))  # TRIGGER with 6 payload bytes
    bad_action = P._frame(bytes([0x11]) + bytes(6) + bytes([0, 0, 3, 1, 0, 0, 0]))
    stream = (b"junk" + good + bytes(flipped) + wrong_version + unknown_type + short_payload + bad_action
              + b"\x00\x03xyz\x00" + P._frame(b"\x11\x01") + b"\x01" * 300 + b"\x00" + good)
    msgs, dec = decode_all(stream)
    assert len(msgs) == 2
    # resyncs: junk; a COBS group cut short; a 4-byte body; 300 x 0x01 (decodes past MAX_BODY)
    assert dec.counts() == {"messages": 2, "bad_crc": 1, "malformed": 4, "resyncs": 4}


def test_frame_split_across_feeds():
    frame = P.encode_pose(1, 2, np.arange(12.0).reshape(4, 3))
    dec = Decoder()
    got = [m for i in range(len(frame)) for m in dec.feed(frame[i : i + 1])]
    assert len(got) == 1 and got[0].positions[3, 2] == 11.0


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=600), st.binary(max_size=600))
def test_frame_surrounded_by_garbage_is_recovered(before, after):
    frame = P.encode_trigger(77, 88, 1, 2, "on", 0, 5)
    msgs, _ = decode_all(before + frame + after)
    hits = [m for m in msgs if m.kind is MsgType.TRIGGER and m.seq == 77 and m.t_us == 88 and m.lead_ms == 5]
    assert hits  # the garbage may hold lucky frames too, but never hides this one


@settings(max_examples=300, deadline=None)
@given(st.lists(st.binary(max_size=300), max_size=8))
def test_garbage_never_raises_and_every_chunk_is_counted(pieces):
    dec = Decoder()
    data = b"".join(pieces)
    for piece in pieces:
        dec.feed(piece)
    dec.feed(b"\x00")  # close the last chunk
    chunks = [c for c in data.split(b"\x00") if c]
    assert sum(dec.counts().values()) == len(chunks)


def test_stream_without_delimiters_stays_small():
    dec = Decoder()
    for _ in range(100):
        assert dec.feed(b"\xff" * 10_000) == []
    assert len(dec._pending) <= P.MAX_ENCODED
    assert dec.feed(b"\x00") == [] and dec.resyncs == 1


def test_format_message():
    (msg,), _ = decode_all(P.encode_trigger(7, 123456, 1, 0, "pulse", 5, 40))
    assert P.format_message(msg) == "TRIGGER seq=7 t=123456 rule=1 channel=0 action=pulse pulse=5 lead=40"
    (msg,), _ = decode_all(P.encode_pose(1, 2, np.array([[0.1, -2.0]])))
    assert P.format_message(msg) == "POSE seq=1 t=2 joints=1 dims=2 values=0.100000001,-2"


# ---- plain text ------------------------------------------------------------


def test_text_encoding():
    assert P.encode_text_trigger(3, 1, "pulse", 20) == b"T 3 1 20\n"
    assert P.encode_text_trigger(3, 1, "on", 0) == b"S 3 1 1\n"
    assert P.encode_text_trigger(3, 1, Action.OFF, 0) == b"S 3 1 0\n"
    assert P.encode_text_heartbeat() == b"H\n"
    with pytest.raises(LabpipeError):
        P.encode_text_trigger(3, 256, "pulse", 20)


def test_text_round_trip_and_damage():
    lines = (P.encode_text_trigger(3, 1, "pulse", 20) + b"H\r\n" + P.encode_text_trigger(4, 2, "on", 0)
             + b"\n" + b"T 1 2\n" + b"T 1 2 -5\n" + b"X\n" + b"T 1 2 70000\n" + b"S 1 2 2\n" + b"\xff\xfe\n"
             + b"T" * 500 + b"\n" + P.encode_text_trigger(5, 0, "off", 0))
    dec = TextDecoder()
    msgs = dec.feed(lines[:7]) + dec.feed(lines[7:])
    assert [(m.kind, m.rule_id, m.channel, m.action, m.pulse_ms) for m in msgs] == [
        (MsgType.TRIGGER, 3, 1, Action.PULSE, 20),
        (MsgType.HEARTBEAT, 0, 0, Action.PULSE, 0),
        (MsgType.TRIGGER, 4, 2, Action.ON, 0),
        (MsgType.TRIGGER, 5, 0, Action.OFF, 0),
    ]
    assert all(m.seq == -1 and m.t_us == -1 for m in msgs)
    assert dec.counts() == {"messages": 4, "malformed": 7}


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=400))
def test_text_garbage_never_raises(data):
    TextDecoder().feed(data)
