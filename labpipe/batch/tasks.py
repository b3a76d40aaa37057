"""The unit of work an executor runs: one session's stages (or one model's training).

:func:`run_session_task` walks the session's stages in order. A stage is
*up to date* when the manifest holds an ``ok`` record with the same key
(sha256 of its parameters, input file hashes and the labpipe version) and
its outputs are still the files recorded; it is then skipped. Otherwise it
runs, and because the next stage's key includes the hash of this stage's
output, whatever depends on a changed result runs too. A failed stage
stops its session: later stages are *blocked*, other sessions go on.

The same walk with ``dry=True`` answers, without running or reading more
than file metadata, whether a session has anything to do, so a rerun of a
finished batch costs a few ``stat`` calls per file.
"""

from __future__ import annotations

import datetime as dt
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from labpipe import __version__
from labpipe.batch.manifest import FileRecord, StageRecord, stage_key
from labpipe.batch.stages import FileRef, StagePlan, ref, session_plans, train_plan
from labpipe.session import provenance_time
from labpipe.errors import InputError, LabpipeError

RAN, SKIPPED, FAILED, BLOCKED = "ran", "skipped", "failed", "blocked"


@dataclass(frozen=True)
class SessionTask:
    """Everything a worker needs for one session; plain data, picklable for processes and Dask."""

    session: Any  # labpipe.batch.spec.SessionSpec
    stages: tuple[str, ...]
    params: dict[str, dict[str, Any]]
    root: Path
    prior: dict[str, StageRecord]
    stamp: str
    bundle: FileRef | None = None
    retry_failed: bool = False
    threads: int | None = None
    model_error: str | None = None  # the session's model could not be trained in this run

    @property
    def id(self) -> str:
        return self.session.id

    def plans(self) -> list[StagePlan]:
        plans = session_plans(self.session, self.stages, self.params, self.root, self.bundle, self.threads)
        if self.model_error is None:
            return plans
        message = f"model {self.session.model!r} could not be trained: {self.model_error}"
        return [StagePlan(p.stage, {"session": p.inputs["session"]}, p.outputs, p.params, _raiser(message))
                if p.stage == "predict" else p for p in plans]


@dataclass(frozen=True)
class ModelTask:
    """Training one model of ``[batch.models]`` given as an experiment."""

    model: Any  # labpipe.batch.spec.ModelSpec
    params: dict[str, Any]
    root: Path
    prior: dict[str, StageRecord]
    stamp: str
    retry_failed: bool = False
    threads: int | None = None

    @property
    def id(self) -> str:
        return model_record_id(self.model.name)

    def plans(self) -> list[StagePlan]:
        return [train_plan(self.model, self.params, self.root, self.threads)]


def _raiser(message: str) -> Any:
    def run() -> None:
        raise LabpipeError(message)

    return run


def model_record_id(name: str) -> str:
    """The manifest's session name for a trained model."""
    return f"@model:{name}"


@dataclass
class SessionResult:
    """What a worker sends back: new manifest records and what happened to each stage."""

    id: str
    records: list[StageRecord] = field(default_factory=list)
    outcomes: dict[str, str] = field(default_factory=dict)
    durations: dict[str, float] = field(default_factory=dict)
    error: str | None = None  # "stage: message" of the first failure
    wall_s: float = 0.0

    @property
    def failed(self) -> bool:
        return self.error is not None

    @property
    def did_work(self) -> bool:
        return any(o in (RAN, FAILED) for o in self.outcomes.values())


def one_line(exc: BaseException) -> str:
    """An error as one line: library errors as they are, others with their type and where they came from."""
    if isinstance(exc, LabpipeError):
        return str(exc).splitlines()[0] if str(exc) else type(exc).__name__
    if isinstance(exc, OSError) and exc.filename:
        return f"{exc.filename}: {exc.strerror or exc}"
    first = (str(exc).splitlines() or [""])[0][:300]
    tb = traceback.extract_tb(exc.__traceback__)
    at = f" (at {Path(tb[-1].filename).name}:{tb[-1].lineno})" if tb else ""
    return f"{type(exc).__name__}: {first}{at}"


def _cache(prior: dict[str, StageRecord]) -> dict[str, FileRecord]:
    """Known hashes by shown name, from every earlier record of this session."""
    cache: dict[str, FileRecord] = {}
    for r in prior.values():
        cache.update({f.path: f for f in r.inputs.values()})
        cache.update({f.path: f for f in r.outputs.values()})
    return cache


def _hash_inputs(plan: StagePlan, cache: dict[str, FileRecord]) -> dict[str, FileRecord]:
    out = {}
    for role, f in plan.inputs.items():
        if not f.path.exists():
            raise InputError(f.path, f"{plan.stage} input '{role}' does not exist")
        out[role] = _file_record(f, cache)
    return out


def _file_record(f: FileRef, cache: dict[str, FileRecord] | None) -> FileRecord:
    if f.path.is_dir():  # a folder of depth PNGs: hash of its files' hashes
        import hashlib

        files = sorted(p for p in f.path.rglob("*") if p.is_file())
        recs = [FileRecord.of(p, p.relative_to(f.path).as_posix()) for p in files]
        h = hashlib.sha256("".join(f"{r.path}\0{r.sha256}\n" for r in recs).encode()).hexdigest()
        return FileRecord(f.shown, h, sum(r.size for r in recs), max((r.mtime_ns for r in recs), default=0))
    return FileRecord.of(f.path, f.shown, cache)


def _up_to_date(prior: StageRecord | None, key: str, plan: StagePlan) -> bool:
    if prior is None or prior.status != "ok" or prior.key != key:
        return False
    return all(role in prior.outputs and prior.outputs[role].unchanged(f.path) for role, f in plan.outputs.items())


def _now() -> str:
    return dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds")


def run_session_task(task: SessionTask | ModelTask, dry: bool = False) -> SessionResult:
    """Bring one session's (or model's) stages up to date; with ``dry``, only find whether any must run.

    Never raises for a problem of the session itself: it ends up in the
    result (``error``, a ``failed`` record), so one bad session cannot stop
    the batch.
    """
    t0 = time.perf_counter()
    result = SessionResult(task.id)
    try:
        plans = task.plans()
    except Exception as exc:  # noqa: BLE001 - e.g. an experiment file that does not parse
        stage = "train" if isinstance(task, ModelTask) else task.stages[0]
        result.error = f"{stage}: {one_line(exc)}"
        result.outcomes[stage] = FAILED
        if not dry:
            result.records.append(StageRecord(task.id, stage, "failed", "", {}, labpipe_version=__version__,
                                              finished=_now(), error=one_line(exc)))
        return result
    cache = _cache(task.prior)
    blocked = False
    for plan in plans:
        if blocked:
            result.outcomes[plan.stage] = BLOCKED
            continue
        prior = task.prior.get(plan.stage)
        if dry and prior is None:
            result.outcomes[plan.stage] = RAN  # would run
            return result
        try:
            inputs = _hash_inputs(plan, cache)
        except Exception as exc:  # noqa: BLE001
            if dry:
                result.outcomes[plan.stage] = RAN
                return result
            _fail(result, task, plan, "", {}, exc, 0.0)
            blocked = True
            continue
        key = stage_key(plan.stage, plan.params, {r: f.sha256 for r, f in inputs.items()}, __version__)
        if _up_to_date(prior, key, plan):
            result.outcomes[plan.stage] = SKIPPED
            cache.update({f.path: f for f in prior.outputs.values()})
            continue
        if prior is not None and prior.status == "failed" and prior.key == key and not task.retry_failed:
            result.outcomes[plan.stage] = FAILED  # failed before on these very inputs; --retry-failed retries
            result.error = result.error or f"{plan.stage}: {prior.error} (failed before; --retry-failed retries)"
            blocked = True
            continue
        if dry:
            result.outcomes[plan.stage] = RAN
            return result
        for f in plan.outputs.values():
            f.path.parent.mkdir(parents=True, exist_ok=True)
        s0 = time.perf_counter()
        try:
            with provenance_time(task.stamp):
                plan.run()
            outputs = {role: _file_record(f, None) for role, f in plan.outputs.items()}
        except Exception as exc:  # noqa: BLE001 - any failure of a stage is that session's alone
            _fail(result, task, plan, key, inputs, exc, time.perf_counter() - s0)
            blocked = True
            continue
        took = time.perf_counter() - s0
        result.durations[plan.stage] = took
        result.outcomes[plan.stage] = RAN
        result.records.append(StageRecord(task.id, plan.stage, "ok", key, plan.params, inputs, outputs,
                                          __version__, round(took, 4), _now()))
        cache.update({f.path: f for f in outputs.values()})
    result.wall_s = time.perf_counter() - t0
    return result


def _fail(result: SessionResult, task: Any, plan: StagePlan, key: str, inputs: dict[str, FileRecord],
          exc: Exception, took: float) -> None:
    msg = one_line(exc)
    result.outcomes[plan.stage] = FAILED
    result.durations[plan.stage] = took
    result.error = result.error or f"{plan.stage}: {msg}"
    result.records.append(StageRecord(task.id, plan.stage, "failed", key, plan.params, inputs, {}, __version__,
                                      round(took, 4), _now(), msg))


def bundle_ref(model: Any, root: Path) -> FileRef:
    """Where a model's bundle is: the one given, or ``models/NAME`` for one the batch trains."""
    return ref(model.bundle if model.bundle is not None else root / "models" / model.name, root)
