"""Closed-loop figures: live latency through a pseudo-terminal, and trigger scores on the real mouse.

Latency (part ``latency``): the Lie-X test sessions are replayed at 100 Hz
(a 100 Hz camera's load; the session's frames are played in a loop to reach
``--frames`` poses) through ``labpipe live``'s loop: forecaster, rules, and
for every frame a POSE message (the forecast 200 ms ahead) plus each rule
firing, written to the serial link, whose far end is the controller
emulator on a pty. Latency = pose received -> serial bytes written
(``write()`` returned), from the event log. Overruns are frames whose work
(including the work ahead for the next frame: HMR's encoder) was not done
when the next frame was due. The Kalman predictor runs the same way beside
each model.

Triggers (part ``triggers``): ``labpipe live --replay S2 --evaluate`` with
``rigs/examples/mouse_region.toml`` for each given mouse bundle: the rig's
rules scored on the forecast, on a Kalman extrapolation and on the
observed pose, against what the mouse really did next.

    python benchmarks/bench_live.py --mouse runs/mouse_hmr_canonical_small_ema --fish runs/fish_hmr_canonical
"""

from __future__ import annotations

import argparse
import multiprocessing
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "benchmarks"))

from report import write_section  # noqa: E402

from labpipe.io.registry import read  # noqa: E402
from labpipe.live.app import LiveOptions, evaluate_replay, run_live  # noqa: E402
from labpipe.live.emulator import ControllerEmulator  # noqa: E402
from labpipe.live.eventlog import read_event_log, serial_latency_ms  # noqa: E402
from labpipe.session import Session, write_session  # noqa: E402

SHARED = Path(os.environ.get("LABPIPE_SHARED", REPO.parent / "shared")) / "data"
RATE_HZ = 100.0

RIGS = {
    "mouse": REPO / "rigs" / "examples" / "mouse_region.toml",
    "fish": REPO / "rigs" / "examples" / "fish_speed.toml",
}
TEST_FILES = {"mouse": SHARED / "liex" / "mouse" / "S2.txt", "fish": SHARED / "liex" / "fish" / "S6.txt"}


def machine() -> str:
    import torch

    return (f"Measured on {platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}, "
            f"torch {torch.__version__}, {time.strftime('%Y-%m-%d')}.")


def looped_session(species: str, frames: int, tmp: Path) -> Path:
    """The test subject played back to back until ``frames`` poses (written as a session)."""
    s = read(TEST_FILES[species], format="liex", skeleton=f"liex-{species}")
    reps = int(np.ceil(frames / s.n_frames))
    kp = np.concatenate([s.keypoints] * reps)[:frames]
    looped = Session(keypoints=kp, skeleton=s.skeleton, fps=s.fps, units=s.units)
    path = tmp / f"{species}_looped.h5"
    write_session(looped, path)
    return path


POSE_JOINTS = {"mouse": None, "fish": ["head", "body_10", "tail_tip"]}  # a POSE holds at most 61 numbers


def binary_rig(species: str, tmp: Path) -> Path:
    """The example rig with its serial link in binary mode (POSE messages need it)."""
    text = RIGS[species].read_text().replace('mode = "text"', 'mode = "binary"')
    path = tmp / f"{species}_rig.toml"
    path.write_text(text)
    return path


def _serve_emulator(port: str, stop) -> None:
    """The controller in its own process, as a real board would be: it must not share the loop's interpreter."""
    with ControllerEmulator(port, ack=False):
        stop.wait()


def latency_run(species: str, bundle: Path | None, predictor: str, frames: int, tmp: Path) -> dict[str, float]:
    session = looped_session(species, frames, tmp)
    port = tmp / f"tty_{species}_{predictor}"
    log = tmp / f"log_{species}_{predictor}.h5"
    ctx = multiprocessing.get_context("spawn")
    stop = ctx.Event()
    emulator = ctx.Process(target=_serve_emulator, args=(str(port), stop), daemon=True)
    emulator.start()
    try:
        t0 = time.monotonic()
        while not port.exists():
            if time.monotonic() - t0 > 30 or not emulator.is_alive():
                raise RuntimeError("the controller emulator did not start")
            time.sleep(0.05)
        opts = LiveOptions(model=bundle, predictor=predictor, replay=session, rate_hz=RATE_HZ, port=str(port),
                           log=log, pose_lead_ms=200.0, pose_joints=POSE_JOINTS[species])
        run_live(binary_rig(species, tmp), opts, echo=lambda s: None)
    finally:
        stop.set()
        emulator.join(5)
    data = read_event_log(log)
    fr = data["frames"]
    lat = serial_latency_ms(fr, data["serial"])
    proc = (fr["t_done_ns"] - fr["t_recv_ns"]) / 1e6
    ahead = (fr["t_ready_ns"] - fr["t_done_ns"]) / 1e6  # writer hand-over and the work ahead (HMR's encoder)
    return {
        "frames": len(fr), "messages": len(lat), "overruns": int(fr["overrun"].sum()),
        "forecasts": int(fr["forecast"].sum()),
        "p50": float(np.percentile(lat, 50)), "p99": float(np.percentile(lat, 99)), "max": float(lat.max()),
        "proc_p50": float(np.percentile(proc, 50)), "proc_p99": float(np.percentile(proc, 99)),
        "ahead_p50": float(np.percentile(ahead, 50)), "ahead_p99": float(np.percentile(ahead, 99)),
        "failed": int((data["serial"]["status"] == b"failed").sum()),
        "dropped": int((data["serial"]["status"] == b"dropped").sum()),
    }


def _shown(path: Path) -> str:
    """A bundle path as the docs show it: relative to the repository when inside it."""
    try:
        return str(Path(path).resolve().relative_to(REPO))
    except ValueError:
        return str(path)


def bench_latency(bundles: dict[str, Path], frames: int) -> str:
    rows = ["| species | predictor | frames | messages | overruns | p50 ms | p99 ms | max ms | loop p50 ms | loop p99 ms "
            "| ahead p50 ms | ahead p99 ms | failed / dropped |",
            "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        for species, bundle in bundles.items():
            for predictor, b in (("model", bundle), ("kalman", None)):
                r = latency_run(species, b, predictor, frames, tmp)
                name = f"hmr (`{_shown(bundle)}`)" if predictor == "model" else "kalman"
                rows.append(f"| {species} | {name} | {r['frames']} | {r['messages']} | {r['overruns']} | {r['p50']:.3f} "
                            f"| {r['p99']:.3f} | {r['max']:.2f} | {r['proc_p50']:.3f} | {r['proc_p99']:.3f} "
                            f"| {r['ahead_p50']:.3f} | {r['ahead_p99']:.3f} | {r['failed']} / {r['dropped']} |")
                print(rows[-1], flush=True)
    return "\n".join(rows)


def bench_triggers(bundles: list[Path]) -> str:
    out = []
    with tempfile.TemporaryDirectory() as d:
        s = read(TEST_FILES["mouse"], format="liex", skeleton="liex-mouse")
        path = Path(d) / "S2.h5"
        write_session(s, path)
        for b in bundles:
            table, _ = evaluate_replay(RIGS["mouse"], b, path)
            out.append(f"Model `{_shown(b)}`:\n\n{table}")
            print(out[-1], flush=True)
    return "\n".join(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--part", choices=["latency", "triggers", "all"], default="all")
    ap.add_argument("--mouse", type=Path, action="append",
                    help="mouse bundle(s); the first is timed (default: the Table 2 mouse and the travel-aware one)")
    ap.add_argument("--fish", type=Path, default=REPO / "runs" / "fish_hmr_canonical", help="fish bundle")
    ap.add_argument("--frames", type=int, default=10_000)
    ap.add_argument("--no-write", action="store_true")
    ap.add_argument("--out", type=Path, default=REPO / "docs" / "benchmarks.md")
    args = ap.parse_args()
    if not TEST_FILES["mouse"].exists():
        sys.exit(f"real data not found under {SHARED}")
    mice = args.mouse or [REPO / "runs" / "mouse_hmr_canonical_small_ema", REPO / "runs" / "mouse_sessions_hmr"]
    if args.part in ("latency", "all"):
        bundles = {"mouse": mice[0]} | ({"fish": args.fish} if args.fish else {})
        body = bench_latency(bundles, args.frames)
        text = (f"{machine()}\n\n{args.frames} poses replayed at {RATE_HZ:g} Hz through `labpipe live` to the "
                "controller emulator on a pseudo-terminal; every frame sends a POSE message (the forecast 200 ms "
                "ahead) and each rule firing a TRIGGER; the emulator runs in its own process, as a board would. "
                "Latency: pose received -> serial bytes written, per message; loop: pose received -> rules done; "
                "ahead: rules done -> ready for the next pose (waiting for the serial writer, then the work "
                "ahead: HMR's encoder for the next window). Overruns: frames whose work, the work ahead included, "
                "was not done when the next frame was due (none is skipped). "
                "`python benchmarks/bench_live.py --part latency`.\n\n" + body)
        if not args.no_write:
            write_section(args.out, "live-latency", "Closed loop: latency", text)
    if args.part in ("triggers", "all"):
        body = bench_triggers(mice)
        text = (f"{machine()}\n\nLie-X mouse S2 (the test subject), rules of `rigs/examples/mouse_region.toml`, "
                "scored by `labpipe live --replay S2.h5 --evaluate` (definitions in docs/rigs.md): events are the "
                "onsets of each rule's condition on the observed pose; a firing is a hit when an event follows "
                "within the window (twice the lead plus a frame) or preceded it by at most a frame; lead = event "
                "time - firing time.\n\n" + body)
        if not args.no_write:
            write_section(args.out, "live-triggers", "Closed loop: trigger rules on the mouse test subject", text)


if __name__ == "__main__":
    main()
