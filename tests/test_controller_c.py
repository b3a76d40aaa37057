"""The controller's C parser agrees with the Python decoder, and the sketch's timing holds.

Builds rigs/controller's host programs with the system compilers:
``host_decode`` (the C parser behind a stdin/stdout interface) with gcc, and
``sketch_sim`` (the Arduino sketch against a simulated clock) with g++.
"""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from labpipe.live import protocol as P

RIGS = Path(__file__).resolve().parents[1] / "rigs" / "controller"
SKETCH = RIGS / "labpipe_controller"
HOST = RIGS / "host"
C_FLAGS = ["-std=c99", "-Wall", "-Wextra", "-Wpedantic", "-Werror", "-O1"]


def _compile(cmd: list[str]) -> None:
    done = subprocess.run(cmd, capture_output=True, text=True)
    assert done.returncode == 0, f"{' '.join(cmd)}\n{done.stderr}"


@pytest.fixture(scope="module")
def host_decode(tmp_path_factory) -> Path:
    if shutil.which("gcc") is None:
        pytest.skip("gcc not installed: the C parser cannot be built on this machine")
    exe = tmp_path_factory.mktemp("c") / "host_decode"
    _compile(["gcc", *C_FLAGS, f"-I{SKETCH}", str(HOST / "host_decode.c"), str(SKETCH / "lp_protocol.c"),
              "-o", str(exe)])
    return exe


@pytest.fixture(scope="module")
def sketch_sim(tmp_path_factory) -> Path:
    if shutil.which("gcc") is None or shutil.which("g++") is None:
        pytest.skip("gcc/g++ not installed: the sketch cannot be simulated on this machine")
    out = tmp_path_factory.mktemp("sim")
    obj = out / "lp_protocol.o"
    _compile(["gcc", *C_FLAGS, f"-I{SKETCH}", "-c", str(SKETCH / "lp_protocol.c"), "-o", str(obj)])
    _compile(["g++", "-std=c++11", "-Wall", "-Wextra", "-Werror", f"-I{HOST}", f"-I{SKETCH}",
              str(HOST / "sketch_sim.cpp"), str(obj), "-o", str(out / "sketch_sim")])
    return out / "sketch_sim"


def _arduino_avr_core() -> Path | None:
    """An installed Arduino AVR core (Debian's arduino-core-avr, or arduino-cli's), if any."""
    candidates = [Path("/usr/share/arduino/hardware/arduino/avr"),
                  *sorted((Path.home() / ".arduino15/packages/arduino/hardware/avr").glob("*"))]
    return next((c for c in candidates if (c / "cores/arduino/Arduino.h").exists()), None)


def test_firmware_compiles_for_an_uno(tmp_path):
    """The sketch and parser build for an ATmega328P (16-bit int) without a warning."""
    core = _arduino_avr_core()
    if shutil.which("avr-gcc") is None or shutil.which("avr-g++") is None or core is None:
        pytest.skip("avr-gcc or the Arduino AVR core is not installed (apt install gcc-avr avr-libc arduino-core-avr)")
    flags = ["-Os", "-mmcu=atmega328p", "-DF_CPU=16000000L", "-DARDUINO=10807", "-DARDUINO_AVR_UNO",
             "-DARDUINO_ARCH_AVR", f"-I{core / 'cores/arduino'}", f"-I{core / 'variants/standard'}", f"-I{SKETCH}",
             "-Wall", "-Wextra", "-Werror"]
    _compile(["avr-gcc", *flags, "-std=c99", "-Wpedantic", "-Wconversion", "-c", str(SKETCH / "lp_protocol.c"),
              "-o", str(tmp_path / "lp.o")])
    # What the Arduino IDE makes of a .ino: Arduino.h first, then the sketch.
    cpp = tmp_path / "sketch.cpp"
    cpp.write_text('#include <Arduino.h>\n#line 1 "labpipe_controller.ino"\n'
                   + (SKETCH / "labpipe_controller.ino").read_text())
    _compile(["avr-g++", *flags, "-std=gnu++11", "-fno-exceptions", "-fno-threadsafe-statics", "-c", str(cpp),
              "-o", str(tmp_path / "sketch.o")])


def c_lines(exe: Path, data: bytes) -> list[str]:
    done = subprocess.run([str(exe)], input=data, capture_output=True, check=True)
    return done.stdout.decode().splitlines()


def python_lines(data: bytes) -> list[str]:
    dec = P.Decoder()
    lines = [P.format_message(m) for m in dec.feed(data)]
    c = dec.counts()
    return lines + [f"bad_crc={c['bad_crc']} malformed={c['malformed']} resyncs={c['resyncs']} "
                    f"messages={c['messages']}"]


def random_frame(rng: np.random.Generator, seq: int) -> bytes:
    t = int(rng.integers(0, 2**32))
    kind = rng.integers(4)
    if kind == 0:
        action = int(rng.integers(3))
        pulse = int(rng.integers(1 if action == 0 else 0, 65536))
        return P.encode_trigger(seq, t, int(rng.integers(256)), int(rng.integers(256)), action, pulse,
                                int(rng.integers(-32768, 32768)))
    if kind == 1:
        j = int(rng.integers(1, 21))
        d = int(rng.integers(1, P.MAX_POSE_VALUES // j + 1))
        return P.encode_pose(seq, t, rng.normal(scale=100.0, size=(j, d)))
    if kind == 2:
        return P.encode_heartbeat(seq, t, int(rng.integers(256)))
    return P.encode_ack(seq, t, int(rng.integers(65536)), int(rng.integers(2)))


def damage(frame: bytes, how: str, rng: np.random.Generator) -> bytes:
    b = bytearray(frame)
    if how == "drop":
        for _ in range(int(rng.integers(1, 4))):
            del b[int(rng.integers(len(b)))]
    elif how == "insert":
        for _ in range(int(rng.integers(1, 6))):
            b.insert(int(rng.integers(len(b) + 1)), int(rng.integers(256)))
    elif how == "truncate":
        b = b[: int(rng.integers(1, len(b) - 1))]
    elif how == "flip":
        for _ in range(int(rng.integers(1, 4))):
            b[int(rng.integers(len(b)))] ^= 1 << int(rng.integers(8))
    return bytes(b)


def test_every_type_round_trips(host_decode):
    stream = (P.encode_trigger(65535, 2**32 - 1, 255, 3, "pulse", 65535, -32768)
              + P.encode_trigger(1, 0, 0, 0, "on", 0, 32767) + P.encode_trigger(2, 5, 1, 1, "off", 0, 0)
              + P.encode_pose(3, 6, np.array([[1.5, -2.25, 1e-30], [3e38, -0.0, 7.0]]))
              + P.encode_pose(4, 7, np.full((P.MAX_POSE_VALUES, 1), 0.1))
              + P.encode_heartbeat(5, 8, 0x81) + P.encode_ack(6, 9, 65535, 1))
    lines = c_lines(host_decode, stream)
    assert lines == python_lines(stream)
    assert lines[0] == "TRIGGER seq=65535 t=4294967295 rule=255 channel=3 action=pulse pulse=65535 lead=-32768"
    assert lines[-1] == "bad_crc=0 malformed=0 resyncs=0 messages=7"


@pytest.mark.parametrize("how", ["drop", "insert", "truncate", "flip", "mixed"])
def test_damaged_streams_decode_like_python(host_decode, how):
    rng = np.random.default_rng(["drop", "insert", "truncate", "flip", "mixed"].index(how))
    frames = [random_frame(rng, i) for i in range(300)]
    hit = set(rng.choice(len(frames), size=60, replace=False).tolist())
    kinds = ["drop", "insert", "truncate", "flip"]
    stream = b"".join(
        damage(f, kinds[int(rng.integers(4))] if how == "mixed" else how, rng) if i in hit else f
        for i, f in enumerate(frames)
    )
    c, py = c_lines(host_decode, stream), python_lines(stream)
    assert c == py
    # Every untouched frame survives its damaged neighbours, in order.
    intact = [python_lines(f)[0] for i, f in enumerate(frames) if i not in hit]
    it = iter(c[:-1])
    assert all(line in it for line in intact)
    counts = dict(kv.split("=") for kv in c[-1].split())
    assert int(counts["bad_crc"]) + int(counts["malformed"]) + int(counts["resyncs"]) > 0


@settings(max_examples=40, deadline=None)
@given(st.binary(max_size=700))
def test_garbage_is_classified_like_python(host_decode, data):
    stream = data + P.encode_heartbeat(1, 2) + data[::-1] + b"\x00"
    assert c_lines(host_decode, stream) == python_lines(stream)


def test_over_long_chunks_are_one_resync_each(host_decode):
    # 257 code bytes 0x01 decode to 256 zeros: one byte past the buffer.
    stream = b"\x00" + b"\x01" * 257 + b"\x00" + b"\x01" * 256 + b"\x00" + b"\x07" * 5000 + b"\x00"
    assert c_lines(host_decode, stream) == python_lines(stream)
    # 256 x 0x01 decode to 255 zeros: frame-shaped, so a CRC failure, not a resync.
    assert c_lines(host_decode, stream)[-1] == "bad_crc=1 malformed=0 resyncs=2 messages=0"


def test_c_encoders_decode_in_python(host_decode):
    ack = subprocess.run([str(host_decode), "--ack", "513", "4294967295", "65535", "1"], capture_output=True,
                         check=True).stdout
    hb = subprocess.run([str(host_decode), "--heartbeat", "7", "123", "2"], capture_output=True, check=True).stdout
    assert ack == P.encode_ack(513, 4294967295, 65535, 1)
    assert hb == P.encode_heartbeat(7, 123, 2)


# ---- the sketch, on a simulated clock ----------------------------------------


def run_sketch(exe: Path, data: bytes, tmp_path: Path, run_ms: int, start_us: int = 0):
    tx = tmp_path / "tx.bin"
    out = subprocess.run([str(exe), "--run-ms", str(run_ms), "--start-us", str(start_us), "--tx", str(tx)],
                         input=data, capture_output=True, check=True).stdout.decode()
    edges = [tuple(int(v) for v in m) for m in re.findall(r"EDGE t_us=(\d+) pin=(\d+) level=(\d+)", out)]
    return edges, P.Decoder().feed(tx.read_bytes())


@pytest.mark.parametrize("start_us", [0, 2**32 - 3000])  # the second crosses the micros() wrap mid-pulse
def test_sketch_pulses_switches_and_acks(sketch_sim, tmp_path, start_us):
    data = (P.encode_heartbeat(0, 0) + P.encode_trigger(1, 0, 1, 0, "pulse", 5, 0)
            + P.encode_trigger(2, 0, 1, 1, "on", 0, 0) + P.encode_trigger(3, 0, 1, 9, "pulse", 5, 0)
            + P.encode_trigger(4, 0, 1, 1, "off", 0, 0))
    edges, acks = run_sketch(sketch_sim, data, tmp_path, run_ms=50, start_us=start_us)
    ttl = [(t, pin, level) for t, pin, level in edges if pin != 13]
    # pulse on channel 0 (pin 2); on, then off, on channel 1 (pin 3) during it
    assert [e[1:] for e in ttl] == [(2, 1), (3, 1), (3, 0), (2, 0)]
    (up0, _, _), (up1, _, _), (down1, _, _), (down0, _, _) = ttl
    assert 5000 <= down0 - up0 <= 5010  # 5 ms within one 5-us loop step
    # Each TRIGGER acts when its last byte is in: 19 bytes at 87 us after the previous one.
    # (to within the 5-us loop step).
    assert abs(up1 - up0 - 19 * 87) < 5 and abs(down1 - up1 - 2 * 19 * 87) < 5
    assert [(a.acked_seq, a.status) for a in acks] == [(1, 0), (2, 0), (3, 1), (4, 0)]


def test_sketch_switches_off_and_blinks_when_the_host_goes_quiet(sketch_sim, tmp_path):
    data = P.encode_heartbeat(0, 0) + P.encode_trigger(1, 0, 1, 2, "on", 0, 0)
    edges, _ = run_sketch(sketch_sim, data, tmp_path, run_ms=4000)
    on = [t for t, pin, level in edges if pin == 4 and level == 1]
    off = [t for t, pin, level in edges if pin == 4 and level == 0]
    led = [(t, level) for t, pin, level in edges if pin == 13]
    assert len(on) == 1 and len(off) == 1
    assert 3000e3 < off[0] - on[0] < 3010e3  # HOST_TIMEOUT_MS after the last message
    assert led[0][1] == 1 and led[0][0] < 2e3  # lit once the host is heard
    blinks = [t for t, _ in led if t > off[0] + 1e3]  # after the first toggle at the loss itself
    assert len(blinks) >= 3 and all(b - a == 250e3 for a, b in zip(blinks, blinks[1:]))
