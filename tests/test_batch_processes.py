"""labpipe batch across processes: worker pool, kill -9 and resume, a Dask LocalCluster.

All compare against one uninterrupted inline run of the same batch: the
outputs must be byte-identical whichever executor made them and however
often the run was interrupted.
"""

from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import pytest

from batch_helpers import tree_hashes, write_batch
from labpipe.batch import load_batch, run_batch
from labpipe.batch.executors import LocalExecutor
from labpipe.batch.manifest import JOURNAL


@pytest.fixture(scope="module")
def batch(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, str]]:
    """The batch file and the output hashes of an uninterrupted inline run."""
    folder = tmp_path_factory.mktemp("batch")
    path = write_batch(folder, n_synthetic=5, frames=300)
    ref = folder / "reference"
    summary = run_batch(load_batch(path, output=ref), inline=True)
    assert summary.counts == {"ok": 6, "skipped": 0, "failed": 0}
    return path, tree_hashes(ref)


def _probe_env(_: int) -> tuple[str | None, str | None]:
    return os.environ.get("OMP_NUM_THREADS"), os.environ.get("MKL_NUM_THREADS")


def test_worker_processes_get_their_share_of_threads() -> None:
    before = os.environ.get("OMP_NUM_THREADS")
    with LocalExecutor(2, threads=1) as ex:
        got = [res for _, res in ex.run(_probe_env, [0, 1])]
    assert got == [("1", "1"), ("1", "1")]
    assert os.environ.get("OMP_NUM_THREADS") == before  # the parent's environment is restored


def test_two_worker_processes_give_the_same_outputs(batch: tuple[Path, dict[str, str]], tmp_path: Path) -> None:
    path, reference = batch
    summary = run_batch(load_batch(path, output=tmp_path / "out"), workers=2)
    assert summary.executor == "local" and summary.workers == 2 and summary.counts["ok"] == 6
    assert tree_hashes(tmp_path / "out") == reference


def test_kill_9_then_rerun_ends_byte_identical(batch: tuple[Path, dict[str, str]], tmp_path: Path) -> None:
    path, reference = batch
    out = tmp_path / "out"
    rng = random.Random(20261220)
    cmd = [sys.executable, "-m", "labpipe.cli.main", "batch", str(path), "-o", str(out), "--workers", "1", "--quiet"]
    killed_after = rng.randrange(1, 4)  # sessions journaled before the kill
    proc = subprocess.Popen(cmd, start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    journal = out / JOURNAL
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and proc.poll() is None:
        if journal.exists() and journal.read_bytes().count(b"\n") >= killed_after * 5:  # 5 stages a session
            break
        time.sleep(0.01)
    time.sleep(rng.uniform(0.0, 0.3))  # somewhere inside the next session's stages
    os.killpg(proc.pid, signal.SIGKILL)  # the batch and its workers, like kill -9 of the job
    proc.wait()
    assert proc.returncode == -signal.SIGKILL, "the batch finished before the kill; make it longer"
    # Nothing half-written under a final name: every session file present reads as a whole.
    for p in (out / "sessions").rglob("*.h5"):
        with h5py.File(p) as f:
            assert f.attrs["format"] in ("labpipe-session", "labpipe-prediction")
            f["positions" if "positions" in f else "keypoints"][()]
    done_before = journal.read_bytes().count(b"\n") // 5
    assert done_before >= killed_after
    rerun = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert rerun.returncode == 0, rerun.stderr
    assert f"sessions: {6 - done_before} ok" in rerun.stdout or done_before == 0
    assert tree_hashes(out) == reference
    assert not list(out.rglob("*.tmp"))


def test_dask_local_cluster_gives_the_same_outputs(batch: tuple[Path, dict[str, str]], tmp_path: Path) -> None:
    distributed = pytest.importorskip("distributed")
    path, reference = batch
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None,
                                  silence_logs=40) as cluster:
        summary = run_batch(load_batch(path, output=tmp_path / "out"), scheduler=cluster.scheduler_address)
    assert summary.executor == "dask" and summary.counts["ok"] == 6
    assert tree_hashes(tmp_path / "out") == reference
