"""The ``[batch]`` table of a batch file, and finding the sessions it names.

A batch file is TOML with one table, ``[batch]`` (schema in ``docs/batch.md``)::

    [batch]
    name = "liex-nightly"
    output = "../../runs/batch_liex"   # relative to this file; -o overrides
    stages = ["ingest", "clean", "fit", "predict", "evaluate"]
    provenance_time = "inputs"          # or a fixed ISO 8601 time

    [[batch.sources]]                   # sessions by glob ...
    name = "mouse"
    glob = "../../../shared/data/liex/mouse/S*.txt"
    format = "liex"
    skeleton = "liex-mouse"
    model = "mouse"
    metadata = { species = "mouse" }

    # ... or a table a lab already keeps, one row per session:
    # session_table = "sessions.csv"    # columns: input, session, format, skeleton, fps,
    #                                   # units, depth, rig, model; any other column is metadata

    [batch.clean]
    steps = [{ step = "interpolate", max_gap = 5 }, { step = "median", window = 5 }]
    [batch.fit]
    frames = "transport"
    [batch.models.mouse]
    experiment = "batch_mouse_cv.toml"  # trained by the batch, or: bundle = "runs/mouse_hmr"
    [batch.predict]
    horizon_ms = 400
    [batch.evaluate]
    horizons_ms = [80, 160, 320, 400]

Everything here is validated when the file is loaded, so a typo fails the
batch at once with the file and key named, before any session runs. Per
session problems (a missing or corrupt input) are left to the stages: they
fail that session alone.
"""

from __future__ import annotations

import csv
import datetime as dt
import glob as globlib
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from labpipe.errors import InputError
from labpipe.tomlfile import load_toml

STAGES = ("ingest", "clean", "lift", "fit", "train", "predict", "evaluate")
SESSION_STAGES = tuple(s for s in STAGES if s != "train")
DEFAULTS: dict[str, dict[str, Any]] = {
    "ingest": {},
    "clean": {"steps": []},
    "lift": {"camera": None, "depth_camera": None, "depth_scale": 0.001, "patch": 5, "min_depth": 0.0,
             "max_depth": float("inf"), "frame": "camera", "surface_offset": 0.0, "dataset": None},
    "fit": {"frames": "transport"},
    "train": {"device": "cpu"},
    "predict": {"horizon_ms": 400.0, "device": "cpu", "batch": 256},
    "evaluate": {"horizons_ms": [80, 160, 320, 400]},
}
_BATCH_KEYS = {"name", "output", "stages", "provenance_time", "sources", "session_table", "models", "workers",
               *DEFAULTS}
_SOURCE_KEYS = {"name", "glob", "format", "skeleton", "fps", "units", "model", "depth", "rig", "metadata"}
_READER_KEYS = ("format", "skeleton", "fps", "units")
_TABLE_FIELDS = {"session", "input", "format", "skeleton", "fps", "units", "depth", "rig", "model"}


@dataclass(frozen=True)
class ModelSpec:
    """A forecaster for the predict stage: an existing bundle, or an experiment the batch trains."""

    name: str
    bundle: Path | None = None
    experiment: Path | None = None


@dataclass(frozen=True)
class SessionSpec:
    """One recording to process.

    Attributes
    ----------
    id
        Unique name, used for the session's output folder.
    files
        ``input`` (the tracker file) and, for the lift stage, ``depth`` and ``rig``.
    reader
        Options for :func:`labpipe.io.registry.read`: ``format`` and any of
        ``skeleton``, ``fps``, ``units``.
    metadata
        Whatever the lab records (animal, date, condition ...), kept in the manifest.
    model
        Name of the :class:`ModelSpec` its predictions use, if any.
    """

    id: str
    files: dict[str, Path]
    reader: dict[str, Any]
    metadata: dict[str, str] = field(default_factory=dict)
    model: str | None = None

    def describe(self) -> dict[str, Any]:
        """Plain JSON for the manifest."""
        return {"files": {k: str(v) for k, v in self.files.items()}, "reader": self.reader,
                "metadata": self.metadata, "model": self.model}


@dataclass(frozen=True)
class BatchSpec:
    """A parsed batch file (see the module docstring)."""

    path: Path
    name: str
    output: Path
    stages: tuple[str, ...]
    params: dict[str, dict[str, Any]]
    models: dict[str, ModelSpec]
    sessions: tuple[SessionSpec, ...]
    provenance_time: str = "inputs"
    workers: int | None = None

    def session_stages(self) -> tuple[str, ...]:
        return tuple(s for s in self.stages if s != "train")


def load_batch(path: str | Path, overrides: dict[str, Any] | None = None, output: Path | None = None,
               stages: tuple[str, ...] | None = None) -> BatchSpec:
    """Parse and validate a batch file and discover its sessions.

    Parameters
    ----------
    path
        The TOML file.
    overrides
        Dotted keys inside ``[batch]`` and values, e.g. ``{"fit.frames": "reference"}``.
    output
        Output folder instead of the file's ``output``.
    stages
        Run only these stages (a subset of the file's, in pipeline order).
    """
    path = Path(path).resolve()
    raw = load_toml(path)
    unknown = set(raw) - {"batch"}
    if unknown:
        raise InputError(path, f"unknown top-level tables {', '.join(sorted(unknown))}; a batch file holds only [batch]")
    batch = raw.get("batch")
    if not isinstance(batch, dict):
        raise InputError(path, "no [batch] table")
    for key, value in (overrides or {}).items():
        _set_dotted(batch, key, value, path)
    bad = set(batch) - _BATCH_KEYS
    if bad:
        raise InputError(path, f"[batch] has unknown keys: {', '.join(sorted(bad))}")
    folder = path.parent
    name = str(batch.get("name", path.stem))
    models = _models(batch.get("models", {}), folder, path)
    chosen = _stages(batch, models, path)
    if stages:
        extra = [s for s in stages if s not in chosen]
        if extra:
            raise InputError(path, f"stage(s) {', '.join(extra)} not in this batch's stages ({', '.join(chosen)})")
        chosen = tuple(s for s in chosen if s in stages)
    params = {s: _params(batch, s, path) for s in STAGES}
    if "clean" in chosen:
        _check_clean_steps(params["clean"]["steps"], path)
    sessions = _discover(batch, folder, path, models)
    if not sessions:
        raise InputError(path, "[batch] names no session (give [[batch.sources]] or session_table)")
    if "predict" in chosen:
        for s in sessions:
            if s.model is None:
                raise InputError(path, f"session {s.id}: no model for the predict stage (give model = ... "
                                       f"on its source or row, or define exactly one [batch.models.NAME])")
    out = output or (folder / batch["output"] if "output" in batch else Path("runs") / name)
    ptime = batch.get("provenance_time", "inputs")
    if ptime != "inputs":
        _check_iso(ptime, path)
    workers = batch.get("workers")
    if workers is not None and (not isinstance(workers, int) or isinstance(workers, bool) or workers < 1):
        raise InputError(path, f"[batch] workers must be a whole number >= 1, found {workers!r}")
    return BatchSpec(path=path, name=name, output=Path(out), stages=chosen, params=params, models=models,
                     sessions=tuple(sessions), provenance_time=str(ptime), workers=workers)


def _set_dotted(table: dict[str, Any], key: str, value: Any, path: Path) -> None:
    parts = key.split(".")
    node = table
    for p in parts[:-1]:
        child = node.setdefault(p, {})
        if not isinstance(child, dict):
            raise InputError(path, f"--set {key}: [batch] {p} is not a table")
        node = child
    node[parts[-1]] = value


def _stages(batch: dict[str, Any], models: dict[str, ModelSpec], path: Path) -> tuple[str, ...]:
    given = batch.get("stages")
    if given is None:
        given = ["ingest", "fit"]
        if batch.get("clean", {}).get("steps"):
            given.insert(1, "clean")
        if models:
            given += ["predict", "evaluate"]
    if not isinstance(given, list) or not all(isinstance(s, str) for s in given):
        raise InputError(path, f"[batch] stages must be a list of stage names, found {given!r}")
    bad = [s for s in given if s not in STAGES]
    if bad:
        raise InputError(path, f"[batch] stages: unknown {', '.join(map(repr, bad))}; known: {', '.join(STAGES)}")
    if "ingest" not in given:
        raise InputError(path, "[batch] stages must start with ingest (it reads each session's tracker file)")
    if "evaluate" in given and "predict" not in given:
        raise InputError(path, "[batch] stages: evaluate scores the predictions, so it needs predict")
    wanted = set(given)
    if "predict" in wanted and any(m.experiment for m in models.values()):
        wanted.add("train")  # a model given as an experiment must be trained before predicting
    return tuple(s for s in STAGES if s in wanted)


def _params(batch: dict[str, Any], stage: str, path: Path) -> dict[str, Any]:
    table = batch.get(stage, {})
    if not isinstance(table, dict):
        raise InputError(path, f"[batch.{stage}] must be a table")
    defaults = DEFAULTS[stage]
    bad = set(table) - set(defaults)
    if bad:
        known = ", ".join(defaults) or "none (reader options go on each source)"
        raise InputError(path, f"[batch.{stage}] has unknown keys: {', '.join(sorted(bad))}; known: {known}")
    return {**defaults, **table}


def _check_clean_steps(steps: Any, path: Path) -> None:
    if not isinstance(steps, list) or not steps or not all(isinstance(s, dict) and "step" in s for s in steps):
        raise InputError(path, "[batch.clean] steps must be a non-empty list of tables, each with a 'step' name")


def _models(table: Any, folder: Path, path: Path) -> dict[str, ModelSpec]:
    if not isinstance(table, dict):
        raise InputError(path, "[batch.models] must be a table of named models")
    out = {}
    for name, m in table.items():
        if not isinstance(m, dict) or set(m) - {"bundle", "experiment"} or len(m) != 1:
            raise InputError(path, f"[batch.models.{name}] must give exactly one of bundle = PATH or experiment = PATH")
        key, value = next(iter(m.items()))
        p = _resolve(folder, value)
        out[name] = ModelSpec(name, bundle=p if key == "bundle" else None, experiment=p if key == "experiment" else None)
    return out


def _resolve(folder: Path, p: str | Path) -> Path:
    p = Path(p)
    return p if p.is_absolute() else (folder / p).resolve()


def _check_iso(value: Any, path: Path) -> None:
    try:
        dt.datetime.fromisoformat(str(value))
    except ValueError:
        raise InputError(path, f"[batch] provenance_time must be 'inputs' or an ISO 8601 time, found {value!r}") from None


_SAFE = re.compile(r"[^A-Za-z0-9._-]+")


def _session_id(prefix: str | None, stem: str) -> str:
    raw = f"{prefix}_{stem}" if prefix else stem
    return _SAFE.sub("-", raw).strip(".-") or "session"


def _stem(p: Path) -> str:
    name = p.name
    for suffix in (".gz", ".bz2", ".xz"):
        name = name.removesuffix(suffix)
    return Path(name).stem


def _discover(batch: dict[str, Any], folder: Path, path: Path, models: dict[str, ModelSpec]) -> list[SessionSpec]:
    default_model = next(iter(models)) if len(models) == 1 else None
    sessions: list[SessionSpec] = []
    sources = batch.get("sources", [])
    if not isinstance(sources, list):
        raise InputError(path, "[[batch.sources]] must be an array of tables")
    for k, src in enumerate(sources, start=1):
        sessions += _from_source(src, k, folder, path, models, default_model)
    if "session_table" in batch:
        sessions += _from_table(_resolve(folder, batch["session_table"]), models, default_model)
    seen: dict[str, SessionSpec] = {}
    for s in sessions:
        if s.id in seen:
            raise InputError(path, f"two sessions are named {s.id!r}: {seen[s.id].files['input']} and "
                                   f"{s.files['input']} (give their sources different names)")
        seen[s.id] = s
    return sessions


def _reader(values: dict[str, Any], where: str, path: Path) -> dict[str, Any]:
    out: dict[str, Any] = {"format": str(values.get("format") or "auto")}
    for key in ("skeleton", "units"):
        if values.get(key) not in (None, ""):
            out[key] = str(values[key])
    if values.get("fps") not in (None, ""):
        try:
            out["fps"] = float(values["fps"])
        except (TypeError, ValueError):
            raise InputError(path, f"{where}: fps must be a number, found {values['fps']!r}") from None
    return out


def _check_model(name: Any, models: dict[str, ModelSpec], where: str, path: Path) -> None:
    if name is not None and name not in models:
        raise InputError(path, f"{where}: model {name!r} is not defined in [batch.models] ({', '.join(models) or 'none'})")


def _from_source(src: Any, k: int, folder: Path, path: Path, models: dict[str, ModelSpec],
                 default_model: str | None) -> list[SessionSpec]:
    where = f"[[batch.sources]] {k}"
    if not isinstance(src, dict) or "glob" not in src:
        raise InputError(path, f"{where}: needs glob = \"...\"")
    bad = set(src) - _SOURCE_KEYS
    if bad:
        raise InputError(path, f"{where}: unknown keys {', '.join(sorted(bad))}; known: {', '.join(sorted(_SOURCE_KEYS))}")
    pattern = str(_resolve(folder, src["glob"]))
    matched = sorted(Path(p) for p in globlib.glob(pattern))
    if not matched:
        raise InputError(path, f"{where}: glob {src['glob']!r} matches no file")
    model = src.get("model", default_model)
    _check_model(model, models, where, path)
    metadata = src.get("metadata", {})
    if not isinstance(metadata, dict):
        raise InputError(path, f"{where}: metadata must be a table")
    name = src.get("name")
    out = []
    for p in matched:
        stem = _stem(p)
        files = {"input": p}
        for role in ("depth", "rig"):
            if role in src:
                files[role] = _resolve(folder, str(src[role]).format(stem=stem, name=name or "", parent=p.parent.name))
        out.append(SessionSpec(id=_session_id(name, stem), files=files, reader=_reader(src, where, path),
                               metadata={str(a): str(b) for a, b in metadata.items()}, model=model))
    return out


def _from_table(table: Path, models: dict[str, ModelSpec], default_model: str | None) -> list[SessionSpec]:
    """Sessions from a CSV with a header row; paths relative to the CSV's folder."""
    try:
        with open(table, newline="", encoding="utf-8-sig") as f:
            rows = list(csv.DictReader(f))
            header = rows[0].keys() if rows else []
    except FileNotFoundError:
        raise InputError(table, "session table does not exist") from None
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise InputError(table, f"cannot read the session table ({exc})") from None
    if "input" not in header:
        raise InputError(table, f"session table needs an 'input' column (found: {', '.join(header) or 'no header'})")
    out = []
    for line, row in enumerate(rows, start=2):
        where = f"line {line}"
        if None in row:
            raise InputError(table, "more cells than header columns", where)
        row = {k.strip(): (v or "").strip() for k, v in row.items()}
        if not row["input"]:
            raise InputError(table, "empty 'input' cell", where)
        inp = _resolve(table.parent, row["input"])
        files = {"input": inp}
        for role in ("depth", "rig"):
            if row.get(role):
                files[role] = _resolve(table.parent, row[role])
        model = row.get("model") or default_model
        if model is not None and model not in models:
            raise InputError(table, f"model {model!r} is not defined in [batch.models] ({', '.join(models) or 'none'})", where)
        out.append(SessionSpec(
            id=_session_id(None, row.get("session") or _stem(inp)),
            files=files,
            reader=_reader(row, where, table),
            metadata={k: v for k, v in row.items() if k not in _TABLE_FIELDS},
            model=model,
        ))
    return out


def provenance_stamp(spec: BatchSpec, session: SessionSpec) -> str:
    """The time written into a session's files (set with :func:`labpipe.session.provenance_time`).

    ``provenance_time = "inputs"`` (the default): the modification time of
    the session's newest input file, UTC to the second, so a rerun on the
    same files writes the same bytes and the time still says something
    about the data. Otherwise the fixed time given.
    """
    if spec.provenance_time != "inputs":
        return dt.datetime.fromisoformat(spec.provenance_time).isoformat(timespec="seconds")
    mtimes = [p.stat().st_mtime for p in session.files.values() if p.exists()]
    t = max(mtimes) if mtimes else 0.0
    return dt.datetime.fromtimestamp(int(t), dt.timezone.utc).isoformat(timespec="seconds")
