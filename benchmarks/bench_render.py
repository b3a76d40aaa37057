"""Rendering speed: overlay of one 15-joint animal on a 1280x1024 video, against plain decode + encode.

Writes section ``render`` of ``docs/benchmarks.md``. From the repository root::

    python benchmarks/bench_render.py            # 300 frames, 9 alternating rounds
    python benchmarks/bench_render.py --frames 150 --rounds 3 --no-write

Both pipelines are the same code (:func:`labpipe.render.render_overlay`):
decode and draw (or not) on a helper thread, encode mp4v on the main one,
atomic rename. The
overlay draws the observed skeleton, a 10-frame constant-velocity forecast
(5 fading steps) and a rig's regions (a polygon and a circle) on every
frame. Rounds alternate baseline and overlay so both see the same machine
load; the overhead is reported between each pipeline's fastest round (the
least disturbed by other processes: they only ever add time) and between
the medians, with every round listed.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

import cv2

from labpipe.live.rules import CircleRegion, PolygonRegion
from labpipe.render import PixelView, baseline_prediction, render_overlay
from labpipe.render.synthetic import synthetic_session, write_synthetic_video

sys.path.insert(0, str(Path(__file__).resolve().parent))
from report import write_section  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
DOC = REPO / "docs" / "benchmarks.md"
SIZE = (1280, 1024)


def load() -> str:
    one, five, _ = os.getloadavg()
    return f"{one:.2f} (1 min), {five:.2f} (5 min)"


def run(frames: int, rounds: int) -> dict:
    session = synthetic_session(frames, SIZE)
    pred = baseline_prediction(session, "constant_velocity", 10)
    regions = (PolygonRegion("wall", [[40.0, 40.0], [240.0, 40.0], [240.0, 980.0], [40.0, 980.0]]),
               CircleRegion("corner", [1100.0, 150.0], 80.0))
    view = PixelView(SIZE)
    times: dict[str, list[float]] = {"baseline": [], "overlay": []}
    cpu: dict[str, list[float]] = {"baseline": [], "overlay": []}  # both threads' CPU seconds: load-insensitive
    draw_s: list[float] = []
    load_before = load()
    with tempfile.TemporaryDirectory() as tmp:
        video = write_synthetic_video(Path(tmp) / "animal.mp4", session, SIZE)
        out = Path(tmp) / "out.mp4"
        render_overlay(session, out, view, video=video, draw=False)  # warm-up: page cache, codec init
        for _ in range(rounds):
            for name in ("baseline", "overlay"):
                t, c = time.perf_counter(), time.process_time()
                res = render_overlay(session, out, view, prediction=pred, video=video, regions=regions,
                                     draw=name == "overlay")
                times[name].append(time.perf_counter() - t)
                cpu[name].append(time.process_time() - c)
                assert res.n_frames == frames
                if name == "overlay":
                    draw_s.append(res.draw_seconds)
    base, over = statistics.median(times["baseline"]), statistics.median(times["overlay"])
    return {"frames": frames, "rounds": rounds, "baseline_s": base, "overlay_s": over,
            "baseline_fps": frames / base, "overlay_fps": frames / over, "overhead": over / base - 1.0,
            "best_overhead": min(times["overlay"]) / min(times["baseline"]) - 1.0,
            "best_overlay_fps": frames / min(times["overlay"]),
            "cpu_baseline_ms": 1000 * statistics.median(cpu["baseline"]) / frames,
            "cpu_overlay_ms": 1000 * statistics.median(cpu["overlay"]) / frames,
            "draw_ms_per_frame": 1000.0 * statistics.median(draw_s) / frames,
            "all": times, "load_before": load_before, "load_after": load()}


def body(r: dict) -> str:
    rows = [
        "| pipeline | fastest s | median s | frames/s (median) | rounds (s) |", "|---|---|---|---|---|",
        f"| decode + encode (baseline) | {min(r['all']['baseline']):.2f} | {r['baseline_s']:.2f} | {r['baseline_fps']:.0f} | "
        + ", ".join(f"{v:.2f}" for v in r["all"]["baseline"]) + " |",
        f"| decode + draw + encode (overlay) | {min(r['all']['overlay']):.2f} | {r['overlay_s']:.2f} | {r['overlay_fps']:.0f} | "
        + ", ".join(f"{v:.2f}" for v in r["all"]["overlay"]) + " |",
    ]
    return "\n".join([
        f"Measured on {platform.machine()} ({os.cpu_count()} cores, shared), Python {platform.python_version()}, "
        f"OpenCV {cv2.__version__}, {time.strftime('%Y-%m-%d')}; load average {r['load_before']} before, "
        f"{r['load_after']} after. Command: `python benchmarks/bench_render.py`.",
        "",
        f"A synthetic {SIZE[0]}x{SIZE[1]} mp4v video of {r['frames']} frames (one 15-joint animal, "
        "`labpipe.render.synthetic`) rendered with its pixel keypoints, a 10-frame constant-velocity forecast "
        "drawn as 5 fading steps, and two regions; the baseline decodes and re-encodes the same video through "
        f"the same code with drawing switched off. {r['rounds']} alternating rounds:",
        "",
        *rows,
        "",
        f"Drawing adds **{100 * r['best_overhead']:.1f} %** to decode + encode, fastest round against fastest round "
        f"({100 * r['overhead']:.1f} % between the medians; target at most 25 %: other processes on the shared "
        "machine only ever add time, so the fastest rounds are the least disturbed); the overlay runs at "
        f"**{r['best_overlay_fps']:.0f} frames/s** in its fastest round, {r['overlay_fps']:.0f} in the median one, "
        f"end to end (target at least 100). Drawing alone takes {r['draw_ms_per_frame']:.2f} ms of CPU per frame, "
        f"{100 * r['draw_ms_per_frame'] / (1000 * r['baseline_s'] / r['frames']):.0f} % of the baseline's "
        f"{1000 * r['baseline_s'] / r['frames']:.2f} ms: what it would add if nothing overlapped it (drawing runs "
        "with decoding on a helper thread while the main thread encodes, the slowest stage, so on two cores it "
        "hides behind the encoder). In CPU time of both threads (which also counts encoding the drawn lines, extra "
        f"detail for the codec): {r['cpu_baseline_ms']:.2f} ms per frame plain, {r['cpu_overlay_ms']:.2f} ms "
        f"with the overlay, {100 * (r['cpu_overlay_ms'] / r['cpu_baseline_ms'] - 1):.1f} % more.",
    ])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--rounds", type=int, default=9)
    ap.add_argument("--no-write", action="store_true", help="print only; leave docs/benchmarks.md as it is")
    args = ap.parse_args()
    r = run(args.frames, args.rounds)
    text = body(r)
    print(text)
    if not args.no_write:
        write_section(DOC, "render", "Rendering: overlay videos", text)


if __name__ == "__main__":
    main()
