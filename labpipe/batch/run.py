"""``run_batch``: a batch file's sessions through their stages, resumable, on any executor.

Order of work:

1. load the manifest of the output folder (journal replayed) and take an
   exclusive lock on the folder, so two runs never write one tree;
2. train the models given as experiments (stage ``train``), if any are
   out of date;
3. find, in this process and from file metadata only, the sessions with
   something to do; hand just those to the executor;
4. journal each session's records as it comes back, so a crash loses no
   finished session; count failures live for the progress line;
5. write the manifest snapshot and ``report.md``.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import time
from pathlib import Path
from typing import Any, Callable, Iterator

from labpipe.batch.executors import available_cores, make_executor
from labpipe.batch.manifest import Manifest
from labpipe.batch.report import BatchSummary, write_report
from labpipe.batch.spec import BatchSpec, provenance_stamp
from labpipe.batch.tasks import (FAILED, ModelTask, SessionResult, SessionTask, bundle_ref, model_record_id,
                                 one_line, run_session_task)
from labpipe.errors import LabpipeError

# progress(done, total, failed, session id, error or None)
Progress = Callable[[int, int, int, str, "str | None"], None]
LOCK = ".batch.lock"


@contextlib.contextmanager
def _locked(folder: Path) -> Iterator[None]:
    fd = os.open(folder / LOCK, os.O_CREAT | os.O_RDWR, 0o666)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise LabpipeError(f"{folder}: another labpipe batch is running on this output folder") from None
        yield
    finally:
        os.close(fd)  # closing releases the lock; a killed run's lock goes with its process


def _remove_stale_temporaries(root: Path) -> None:
    """Temporary files a killed run left (atomic writes never renamed); safe to delete under the lock."""
    for p in root.rglob(".*.tmp"):
        if p.is_file():
            p.unlink(missing_ok=True)


def _failed_result(task: Any, exc: BaseException) -> SessionResult:
    """A task whose worker died (killed, out of memory) or could not run it at all."""
    msg = one_line(exc) or type(exc).__name__
    first = task.stages[0] if isinstance(task, SessionTask) else "train"
    return SessionResult(task.id, outcomes={first: FAILED}, error=f"{first}: worker failed: {msg}")


def _pick_workers(workers: int | None, spec: BatchSpec, n_tasks: int) -> int:
    wanted = workers or spec.workers or available_cores()
    return max(1, min(wanted, max(1, n_tasks)))


def run_batch(spec: BatchSpec, workers: int | None = None, scheduler: Any | None = None,
              retry_failed: bool = False, progress: Progress | None = None, inline: bool = False) -> BatchSummary:
    """Run a parsed batch (:func:`labpipe.batch.spec.load_batch`) and return what happened.

    Parameters
    ----------
    spec
        The batch.
    workers
        Local worker processes (default: the batch file's ``workers``, else
        the cores this process may use, at most one per session to run).
    scheduler
        A Dask scheduler address, ``Client`` or cluster: run there instead.
    retry_failed
        Run again stages that failed before on the same inputs and parameters.
    progress
        Called after every finished session.
    inline
        Run in this process (no workers); for debugging and small tests.

    Returns
    -------
    BatchSummary
        Per-session results of this run; ``summary.counts["failed"]`` says
        whether anything failed. Problems of single sessions never raise.
    """
    t0 = time.perf_counter()
    root = spec.output.resolve()
    root.mkdir(parents=True, exist_ok=True)
    summary = BatchSummary(stages=spec.stages)
    with _locked(root):
        _remove_stale_temporaries(root)
        manifest = Manifest.load(root)
        manifest.sessions.update({s.id: s.describe() for s in spec.sessions})
        try:
            _run(spec, root, manifest, summary, workers, scheduler, retry_failed, progress, inline)
        finally:
            summary.wall_s = time.perf_counter() - t0
            manifest.save()
            metadata = {s.id: s.metadata for s in spec.sessions}
            write_report(summary, root, spec.name, metadata)
    return summary


def _run(spec: BatchSpec, root: Path, manifest: Manifest, summary: BatchSummary, workers: int | None,
         scheduler: Any | None, retry_failed: bool, progress: Progress | None, inline: bool) -> None:
    model_tasks = []
    if "train" in spec.stages:
        for m in spec.models.values():
            if m.experiment is not None:
                stamp = provenance_stamp(spec, _pseudo_session(m.experiment))
                model_tasks.append(ModelTask(m, spec.params["train"], root, manifest.of_session(model_record_id(m.name)),
                                             stamp, retry_failed))
    todo_models = _needing_work(model_tasks, summary.models)
    # The session plans need to know which models failed, so models go first (and there are few).
    model_error: dict[str, str] = {}
    with contextlib.ExitStack() as stack:
        executors: list[Any] = []

        def executor_for(n: int) -> Any:
            if not executors:
                n_workers = _pick_workers(workers, spec, n) if scheduler is None else 0
                executors.append(stack.enter_context(make_executor(n_workers, scheduler, inline)))
                summary.executor = executors[0].name
                summary.workers = getattr(executors[0], "workers", 1 if inline else 0)
            return executors[0]

        if todo_models:
            # sized for the sessions too: the same pool runs them after training
            ex = executor_for(max(len(todo_models), len(spec.sessions)))
            for task, res in ex.run(run_session_task, [_with_threads(t, ex) for t in todo_models]):
                res = res if isinstance(res, SessionResult) else _failed_result(task, res)
                manifest.append(res.records)
                summary.models[task.id] = res
        for m in spec.models.values():
            r = summary.models.get(model_record_id(m.name))
            if r is not None and r.failed:
                model_error[m.name] = r.error.partition(": ")[2]
        tasks = [_session_task(spec, s, root, manifest, retry_failed, model_error) for s in spec.sessions]
        todo = _needing_work(tasks, summary.results)
        done, failed = len(tasks) - len(todo), sum(r.failed for r in summary.results.values())
        if progress:
            progress(done, len(tasks), failed, "", None)
        if todo:
            ex = executor_for(len(todo))
            for task, res in ex.run(run_session_task, [_with_threads(t, ex) for t in todo]):
                res = res if isinstance(res, SessionResult) else _failed_result(task, res)
                manifest.append(res.records)  # durable before we count it done
                summary.results[task.id] = res
                done += 1
                failed += res.failed
                if progress:
                    progress(done, len(tasks), failed, task.id, res.error)


def _pseudo_session(path: Path) -> Any:
    from labpipe.batch.spec import SessionSpec

    return SessionSpec(id="", files={"input": path}, reader={})


def _with_threads(task: Any, executor: Any) -> Any:
    from dataclasses import replace

    threads = getattr(executor, "threads", None)
    return replace(task, threads=threads) if threads else task


def _session_task(spec: BatchSpec, s: Any, root: Path, manifest: Manifest, retry_failed: bool,
                  model_error: dict[str, str]) -> SessionTask:
    bundle = None
    if "predict" in spec.stages and s.model is not None:
        bundle = bundle_ref(spec.models[s.model], root)
    return SessionTask(session=s, stages=spec.session_stages(), params=spec.params, root=root,
                       prior=manifest.of_session(s.id), stamp=provenance_stamp(spec, s), bundle=bundle,
                       retry_failed=retry_failed, model_error=model_error.get(s.model) if s.model else None)


def _needing_work(tasks: list[Any], results: dict[str, SessionResult]) -> list[Any]:
    """Tasks with a stage to run; the others' (dry) results go straight into ``results``."""
    todo = []
    for t in tasks:
        dry = run_session_task(t, dry=True)
        if dry.outcomes and list(dry.outcomes.values())[-1] == "ran":
            todo.append(t)
        else:
            results[t.id] = dry
    return todo
