"""Where the tasks run: in this process, in local worker processes, or on a Dask cluster.

Each executor takes a function and a list of tasks and yields
``(task, result)`` pairs as the tasks finish, in any order; a task whose
worker died yields the exception instead of a result. The core never
imports Dask: :class:`DaskExecutor` does so when it is created, and says
how to install it when it is missing.

Threads. A batch is parallel over sessions, so each worker gets its share
of the cores (``cores // workers``, at least 1) and numerical libraries
must not start a thread per core in every worker: the local workers start
with ``OMP_NUM_THREADS`` (and the MKL/OpenBLAS equivalents) set to that
share, before they import numpy or torch, and the stages that use torch
call ``torch.set_num_threads`` with it. On a Dask cluster the workers'
environment is the cluster's (see ``docs/batch.md``).
"""

from __future__ import annotations

import contextlib
import multiprocessing
import os
import sys
import uuid
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from typing import Any, Callable, Iterator, Sequence

from labpipe.errors import LabpipeError

THREAD_VARS = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "NUMEXPR_NUM_THREADS",
               "VECLIB_MAXIMUM_THREADS")

Outcome = tuple[Any, Any]  # (task, result or exception)


def available_cores() -> int:
    """Cores this process may use (its CPU affinity where the OS tells, else the CPU count)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - macOS, Windows
        return os.cpu_count() or 1


def threads_per_worker(workers: int, cores: int | None = None) -> int:
    """Each worker's share of the cores, at least one."""
    return max(1, (cores or available_cores()) // max(1, workers))


class InlineExecutor:
    """Runs tasks one after the other in this process (debugging, tiny batches, tests)."""

    name = "inline"

    def __enter__(self) -> "InlineExecutor":
        return self

    def __exit__(self, *exc: Any) -> None:
        return None

    def run(self, fn: Callable[[Any], Any], tasks: Sequence[Any]) -> Iterator[Outcome]:
        for task in tasks:
            try:
                yield task, fn(task)
            except Exception as exc:  # noqa: BLE001 - reported as that task's failure
                yield task, exc


@contextlib.contextmanager
def _thread_env(threads: int) -> Iterator[None]:
    """Set the thread variables while worker processes start (they inherit the environment), then restore."""
    old = {k: os.environ.get(k) for k in THREAD_VARS}
    os.environ.update({k: str(threads) for k in THREAD_VARS})
    try:
        yield
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _init_worker(threads: int) -> None:
    os.environ.update({k: str(threads) for k in THREAD_VARS})
    if "torch" in sys.modules:  # imported by the parent's main module before this ran
        sys.modules["torch"].set_num_threads(threads)


class LocalExecutor:
    """A pool of ``workers`` fresh processes on this machine.

    Processes are *spawned*, not forked, so that each imports numpy and
    torch itself, after its thread limits are in its environment, and
    inherits no locks or threads of the parent.
    """

    name = "local"

    def __init__(self, workers: int, threads: int | None = None) -> None:
        self.workers = max(1, workers)
        self.threads = threads or threads_per_worker(self.workers)
        self._pool: ProcessPoolExecutor | None = None

    def __enter__(self) -> "LocalExecutor":
        with _thread_env(self.threads):
            self._pool = ProcessPoolExecutor(self.workers, mp_context=multiprocessing.get_context("spawn"),
                                             initializer=_init_worker, initargs=(self.threads,))
        return self

    def __exit__(self, *exc: Any) -> None:
        if self._pool is not None:
            # On an interrupt, drop what has not started; running sessions finish or die with us.
            self._pool.shutdown(wait=exc[0] is None, cancel_futures=True)
            self._pool = None

    def run(self, fn: Callable[[Any], Any], tasks: Sequence[Any]) -> Iterator[Outcome]:
        assert self._pool is not None, "use the executor in a with block"
        with _thread_env(self.threads):  # processes start on submit and inherit this environment
            pending = {self._pool.submit(fn, t): t for t in tasks}
        while pending:
            done, _ = wait(pending, return_when=FIRST_COMPLETED)
            for fut in done:
                task = pending.pop(fut)
                try:
                    yield task, fut.result()
                except Exception as exc:  # noqa: BLE001 - BrokenProcessPool when a worker was killed
                    yield task, exc


class DaskExecutor:
    """The same tasks on a Dask distributed cluster (``pip install labpipe[cluster]``).

    Parameters
    ----------
    scheduler
        The scheduler's address (``tcp://host:8786``), or a
        ``distributed.Client`` or cluster object (``LocalCluster``,
        dask-jobqueue's ``SLURMCluster``) to connect to.
    """

    name = "dask"

    def __init__(self, scheduler: Any) -> None:
        try:
            import distributed
        except ImportError:
            raise LabpipeError("--scheduler needs Dask: pip install 'labpipe[cluster]' "
                               "(or pip install 'dask[distributed]')") from None
        self._distributed = distributed
        self._scheduler = scheduler
        self._client: Any = None
        self._own_client = False

    def __enter__(self) -> "DaskExecutor":
        d = self._distributed
        if isinstance(self._scheduler, d.Client):
            self._client = self._scheduler
        else:
            try:
                self._client = d.Client(self._scheduler, timeout="30s")
            except (OSError, TimeoutError) as exc:
                raise LabpipeError(f"cannot reach the Dask scheduler {self._scheduler}: {exc}") from None
            self._own_client = True
        return self

    @property
    def workers(self) -> int:
        """Worker processes the scheduler knows of now."""
        return len(self._client.scheduler_info().get("workers", {})) if self._client is not None else 0

    def __exit__(self, *exc: Any) -> None:
        if self._own_client and self._client is not None:
            self._client.close()
        self._client = None

    def run(self, fn: Callable[[Any], Any], tasks: Sequence[Any]) -> Iterator[Outcome]:
        d = self._distributed
        futures = {self._client.submit(fn, t, pure=False, key=f"labpipe-batch-{t.id}-{uuid.uuid4().hex[:8]}"): t
                   for t in tasks}
        for fut in d.as_completed(list(futures)):
            task = futures[fut]
            try:
                yield task, fut.result()
            except Exception as exc:  # noqa: BLE001 - a worker lost or the task could not be unpickled
                yield task, exc


def make_executor(workers: int | None, scheduler: Any | None, inline: bool = False) -> Any:
    """The executor the options ask for: Dask when given a scheduler, else local processes (or inline)."""
    if scheduler is not None:
        return DaskExecutor(scheduler)
    if inline:
        return InlineExecutor()
    return LocalExecutor(workers or available_cores())
