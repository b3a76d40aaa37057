"""Batch figures: a full study, no-op rerun, one changed parameter, kill -9 + resume, scaling, overhead.

Part ``study``: 200 synthetic mouse sessions (Lie-X layout, 500 frames each)
plus every real Lie-X mouse and fish session, ingest -> clean -> fit ->
predict -> evaluate, with a constant-velocity forecaster per species that
the batch trains first; each run is a ``labpipe batch`` process, timed
from outside:

1. a full run;
2. the same command again (must do no work, in under 5 s);
3. ``--set fit.frames=reference`` (must redo fit, predict, evaluate only);
4. a fresh output folder, ``kill -9`` of the batch's process group at a
   random moment, then the command again: the session outputs must be
   byte-identical to those of run 3's parameters done without interruption.

Part ``scaling``: a CPU-bound batch (ingest, clean with a median filter,
fit; no torch) on 1 and then 2 local worker processes, and the same stage
functions called in a plain loop in this process: the speed-up, and the
batch machinery's cost per session ((1-worker wall - plain loop) / N,
worker start-up included).

    python benchmarks/bench_batch.py --wait-idle 600     # waits up to 600 s for load < 0.5
"""

from __future__ import annotations

import argparse
import hashlib
import os
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "benchmarks"))

from report import write_section  # noqa: E402

from labpipe.batch import load_batch, run_batch  # noqa: E402
from labpipe.batch.synthetic import make_sessions  # noqa: E402
from labpipe.batch.tasks import RAN  # noqa: E402

LIEX = Path("/work/shared/data/liex")
EXPERIMENTS = REPO / "benchmarks" / "experiments"


def load1() -> float:
    return os.getloadavg()[0]


def wait_idle(limit_s: float, below: float = 0.5) -> float:
    """Poll the 1-minute load until it is below ``below`` or ``limit_s`` passed; the load found."""
    t0 = time.monotonic()
    while load1() >= below and time.monotonic() - t0 < limit_s:
        time.sleep(10)
    return load1()


def tree_hashes(folder: Path) -> dict[str, str]:
    return {p.relative_to(folder).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted((folder / "sessions").rglob("*")) if p.is_file()}


def study_file(folder: Path, n: int, frames: int) -> Path:
    make_sessions(folder / "synthetic", n, frames=frames, seed=100)
    text = f'''[batch]
name = "bench_study"
output = "out"
stages = ["ingest", "clean", "fit", "predict", "evaluate"]

[[batch.sources]]
name = "syn"
glob = "synthetic/*.txt"
format = "liex"
skeleton = "liex-mouse"
model = "mouse"

[[batch.sources]]
name = "mouse"
glob = "{LIEX}/mouse/S*.txt"
format = "liex"
skeleton = "liex-mouse"
model = "mouse"

[[batch.sources]]
name = "fish"
glob = "{LIEX}/fish/S*.txt"
format = "liex"
skeleton = "liex-fish"
model = "fish"

[batch.clean]
steps = [{{ step = "interpolate", max_gap = 5 }}, {{ step = "median", window = 5 }}]

[batch.models.mouse]
experiment = "{EXPERIMENTS / 'batch_mouse_cv.toml'}"

[batch.models.fish]
experiment = "{EXPERIMENTS / 'batch_fish_cv.toml'}"

[batch.predict]
horizon_ms = 400
'''
    path = folder / "study.toml"
    path.write_text(text)
    return path


def cli(path: Path, out: Path, workers: int, *extra: str) -> tuple[float, str]:
    cmd = [sys.executable, "-m", "labpipe.cli.main", "batch", str(path), "-o", str(out), "--workers", str(workers),
           "--quiet", *extra]
    t0 = time.perf_counter()
    res = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if res.returncode != 0:
        raise SystemExit(f"batch failed:\n{res.stdout}\n{res.stderr}")
    return wall, res.stdout


def ran_per_stage(stdout: str) -> dict[str, int]:
    out = {}
    for line in stdout.splitlines():
        parts = line.split()
        if len(parts) == 7 and parts[0] in ("ingest", "clean", "fit", "train", "predict", "evaluate"):
            out[parts[0]] = int(parts[1])
    return out


def study(folder: Path, n: int, frames: int, workers: int, seed: int) -> tuple[str, bool]:
    path = study_file(folder, n, frames)
    out = folder / "out"
    loads = [load1()]
    t_full, s_full = cli(path, out, workers)
    loads.append(load1())
    t_noop, s_noop = cli(path, out, workers)
    t_param, s_param = cli(path, out, workers, "--set", "fit.frames=reference")
    loads.append(load1())
    ref = tree_hashes(out)
    # kill -9 at a random moment of a fresh run with the same parameters, then resume
    killed = folder / "killed"
    cmd = [sys.executable, "-m", "labpipe.cli.main", "batch", str(path), "-o", str(killed), "--workers", str(workers),
           "--quiet", "--set", "fit.frames=reference"]
    delay = random.Random(seed).uniform(0.3, 0.8) * t_full
    proc = subprocess.Popen(cmd, start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    time.sleep(delay)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    journal = killed / "manifest.jsonl"
    journaled = journal.read_bytes().count(b"\n") if journal.exists() else 0
    t_resume, s_resume = cli(path, killed, workers, "--set", "fit.frames=reference")
    same = tree_hashes(killed) == ref
    n_all = n + len(list(LIEX.glob("mouse/S*.txt"))) + len(list(LIEX.glob("fish/S*.txt")))
    body = f"""`python benchmarks/bench_batch.py` (part study): {n} synthetic mouse sessions of {frames} frames
plus the {n_all - n} real Lie-X sessions (mouse and fish), ingest -> clean -> fit -> predict -> evaluate,
and a constant-velocity forecaster per species trained by the batch; `labpipe batch --workers {workers}`,
each run timed from outside (process start to exit). 1-minute load average during the runs: {', '.join(f'{x:.2f}' for x in loads)}.

| run | wall s | stages that ran |
|---|---:|---|
| full | {t_full:.1f} | {ran_per_stage(s_full)} |
| again, nothing changed | {t_noop:.2f} | {ran_per_stage(s_noop)} |
| `--set fit.frames=reference` | {t_param:.1f} | {ran_per_stage(s_param)} |
| fresh run killed (`kill -9` of the process group) after {delay:.1f} s ({journaled} stage records journaled), then rerun | {t_resume:.1f} | {ran_per_stage(s_resume)} |

After the kill and the rerun, the {len(ref)} output files under `sessions/` are
**{'byte-identical' if same else 'NOT identical'}** to those of the uninterrupted runs.
"""
    return body, same


def cpu_jiffies() -> tuple[int, int]:
    """(busy, total) jiffies of all CPUs since boot, from /proc/stat."""
    fields = [int(x) for x in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]]
    idle = fields[3] + fields[4]  # idle + iowait
    return sum(fields) - idle, sum(fields)


def wait_quiet(limit_s: float, idle_at_least: float = 0.9) -> float:
    """Wait (at most ``limit_s``) for a second in which the CPUs are at least 90 % idle; the idle fraction seen."""
    t0 = time.monotonic()
    while True:
        b0, a0 = cpu_jiffies()
        time.sleep(1.0)
        b1, a1 = cpu_jiffies()
        idle = 1 - (b1 - b0) / max(1, a1 - a0)
        if idle >= idle_at_least or time.monotonic() - t0 > limit_s:
            return idle


def timed_run(path: Path, out: Path, workers: int) -> tuple[float, float, Any]:
    """Wall seconds of a batch, and the core-seconds *other* processes used meanwhile."""
    hz = os.sysconf("SC_CLK_TCK")
    b0, _ = cpu_jiffies()
    own0 = os.times()
    t0 = time.perf_counter()
    s = run_batch(load_batch(path, output=out), workers=workers)
    wall = time.perf_counter() - t0
    b1, _ = cpu_jiffies()
    own1 = os.times()
    ours = sum(own1[:4]) - sum(own0[:4])  # this process and its (reaped) workers
    return wall, max(0.0, (b1 - b0) / hz - ours), s


def scaling(folder: Path, n: int, frames: int, repeats: int, wait_s: float) -> str:
    make_sessions(folder / "cpu", n, frames=frames, seed=5)
    path = folder / "cpu.toml"
    path.write_text(f'''[batch]
name = "bench_cpu"
stages = ["ingest", "clean", "fit"]
[[batch.sources]]
glob = "cpu/*.txt"
format = "liex"
skeleton = "liex-mouse"
[batch.clean]
steps = [{{ step = "jumps", max_speed = 2000 }}, {{ step = "interpolate", max_gap = 5 }}, {{ step = "median", window = 7 }}, {{ step = "savgol", window = 9, order = 3 }}]
''')
    spec = load_batch(path, output=folder / "direct")
    direct = []
    runs: dict[int, list[tuple[float, float, float]]] = {1: [], 2: []}
    stage_sum = {}
    in_worker: list[float] = []
    for k in range(repeats):  # alternate, each after a quiet second; keep the fastest of each
        wait_quiet(wait_s)
        t0 = time.perf_counter()
        direct_loop(spec, folder / "direct")
        direct.append(time.perf_counter() - t0)
        for w in (1, 2):
            idle = wait_quiet(wait_s)
            out = folder / f"w{w}_{k}"
            wall, others, s = timed_run(path, out, w)
            assert s.counts["ok"] == n
            runs[w].append((wall, others, idle))
            stage_sum.setdefault(w, sum(d for r in s.results.values() for st, d in r.durations.items()
                                        if r.outcomes[st] == RAN))
            if w == 1:  # bookkeeping inside the worker: the task's wall time minus its stages' own
                in_worker.extend(r.wall_s - sum(r.durations.values()) for r in s.results.values())
            shutil.rmtree(out)
    # Fastest run among those other processes hardly disturbed (< 0.5 core-s), else the fastest of all.
    best = {w: min([x for x in r if x[1] < 0.5] or r) for w, r in runs.items()}
    clean = {w: any(x[1] < 0.5 for x in r) for w, r in runs.items()}
    t_direct = min(direct)
    t_start = worker_startup()
    over_ms = (best[1][0] - t_direct) / n * 1000
    net_ms = (best[1][0] - t_direct - t_start) / n * 1000
    inside_ms = (best[1][0] - stage_sum[1]) / n * 1000
    rows = "\n".join(f"| `run_batch`, {w} worker{'s' if w > 1 else ''} (run {k + 1}) | {wall:.2f} | {others:.2f} | {idle:.0%} |"
                     for w in (1, 2) for k, (wall, others, idle) in enumerate(runs[w]))
    return f"""`python benchmarks/bench_batch.py` (part scaling): {n} synthetic sessions of {frames} frames,
ingest -> clean (jumps, interpolate, median 7, Savitzky-Golay 9:3) -> fit; no torch; {os.cpu_count()} CPUs shared
with other users' jobs. Each run starts after a second in which the CPUs were at least 90 % idle (or after
{wait_s:.0f} s of waiting); "others" is the CPU time other processes took during the run (from /proc/stat).
1 worker gets both cores' threads, 2 workers one each.

| how | wall s | others, core-s | idle before |
|---|---:|---:|---:|
| the stage functions in a plain loop, this process (fastest of {', '.join(f'{d:.2f}' for d in direct)}) | {t_direct:.2f} | | |
{rows}

- speed-up 2 workers over 1 (fastest runs {'with others below 0.5 core-s' if all(clean.values()) else '(some disturbed by other jobs)'}): **{best[1][0] / best[2][0]:.2f}x** ({best[1][0]:.2f} s / {best[2][0]:.2f} s)
- batch machinery per session (fastest 1-worker run minus plain loop, over {n}; includes starting the worker): **{over_ms:.1f} ms**
- the same without the one-off worker start ({t_start:.2f} s: spawn, imports, a no-op task): **{net_ms:.1f} ms**
- the same from the batch's own stage timings (1-worker wall minus the stages' summed durations): {inside_ms:.1f} ms
- bookkeeping inside the worker alone (hashing inputs and outputs, keys, provenance stamp; task wall minus
  its stages' durations, mean over {len(in_worker)} sessions): **{1000 * sum(in_worker) / max(1, len(in_worker)):.1f} ms**
  (the three figures above are differences of runs that vary by about a second, i.e. +-20 ms a session)
"""


def _noop(x: int) -> int:
    return x


def worker_startup() -> float:
    """Seconds to start one spawned worker (with labpipe.batch imported) and run a no-op task in it."""
    from labpipe.batch.executors import LocalExecutor
    from labpipe.batch.tasks import run_session_task  # noqa: F401 - what a real worker imports

    t0 = time.perf_counter()
    with LocalExecutor(1) as ex:
        list(ex.run(_noop, [0]))
    return time.perf_counter() - t0


def direct_loop(spec, out: Path) -> None:
    """The stages' own work, without the batch: read, clean, fit, write, in one process."""
    from labpipe.batch.stages import _clean, _fit, _ingest

    out.mkdir(parents=True, exist_ok=True)
    for s in spec.sessions:
        a, b, c = out / f"{s.id}.ingest.h5", out / f"{s.id}.clean.h5", out / f"{s.id}.fit.h5"
        _ingest(s.files["input"], a, s.reader)
        _clean(a, b, spec.params["clean"]["steps"])
        _fit(b, c, spec.params["fit"]["frames"])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sessions", type=int, default=200)
    ap.add_argument("--frames", type=int, default=500)
    ap.add_argument("--scaling-sessions", type=int, default=48)
    ap.add_argument("--scaling-frames", type=int, default=6000)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=5, help="Scaling runs per worker count (fastest kept).")
    ap.add_argument("--wait-quiet", type=float, default=120.0, help="Seconds to wait for a quiet second before each scaling run.")
    ap.add_argument("--wait-idle", type=float, default=0.0, help="Seconds to wait for a load average below 0.5.")
    ap.add_argument("--part", choices=["all", "study", "scaling"], default="all")
    ap.add_argument("--seed", type=int, default=20261220)
    ap.add_argument("--docs", type=Path, default=REPO / "docs" / "benchmarks.md")
    args = ap.parse_args()
    parts = []
    ok = True
    with tempfile.TemporaryDirectory(prefix="bench_batch_") as tmp:
        folder = Path(tmp)
        if args.part in ("all", "scaling"):
            found = wait_idle(args.wait_idle)
            print(f"load {found:.2f} at the start of the scaling part", flush=True)
            parts.append(scaling(folder, args.scaling_sessions, args.scaling_frames, args.repeats, args.wait_quiet))
            print(parts[-1], flush=True)
        if args.part in ("all", "study"):
            body, ok = study(folder, args.sessions, args.frames, args.workers, args.seed)
            parts.append(body)
            print(body, flush=True)
    if args.part == "all":
        write_section(args.docs, "batch", "Batch processing (labpipe batch)", "\n\n".join(parts))
    sys.exit(0 if ok else 1)


if __name__ == "__main__":
    main()
