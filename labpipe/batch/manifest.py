"""The batch manifest: what ran, on what, with which parameters, and how it went.

One record per session and stage (and per trained model) holds the stage's
status (``ok`` or ``failed``), its inputs and outputs as :class:`FileRecord`
(path, sha256, size, modification time), its parameters, the labpipe
version, a *key* (sha256 of all of these; equal keys mean the stage would
compute the same thing), its duration, when it finished and its error.

On disk (``docs/formats.md``, "batch manifest") the manifest is two files
in the output folder:

``manifest.jsonl``
    the journal: one JSON record per line, appended (and fsynced) as each
    session finishes. A crash can at worst leave a partial last line,
    which loading ignores; nothing already journaled is lost.
``manifest.json``
    a snapshot of all current records, rewritten atomically at the end of
    every run, after which the journal is emptied. Loading reads the
    snapshot and replays the journal over it (a later record of the same
    session and stage wins), so a crash between the two steps is harmless.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Iterable

from labpipe.errors import InputError
from labpipe.session import atomic_write, sha256_of

SNAPSHOT = "manifest.json"
JOURNAL = "manifest.jsonl"
MANIFEST_FORMAT = "labpipe-batch-manifest"
MANIFEST_VERSION = 1


@dataclass(frozen=True)
class FileRecord:
    """A file as a stage saw it; ``size`` and ``mtime_ns`` let a rerun trust ``sha256`` without rereading."""

    path: str
    sha256: str
    size: int
    mtime_ns: int

    @classmethod
    def of(cls, path: Path, shown_as: str, cache: "dict[str, FileRecord] | None" = None) -> "FileRecord":
        """Hash ``path`` (recorded under the name ``shown_as``), reusing a cached hash if size and mtime match."""
        st = path.stat()
        known = (cache or {}).get(shown_as)
        if known is not None and known.size == st.st_size and known.mtime_ns == st.st_mtime_ns:
            return known
        return cls(shown_as, sha256_of(path), st.st_size, st.st_mtime_ns)

    def unchanged(self, path: Path) -> bool:
        """Does ``path`` still hold what this record says (by size and mtime; by hash if those moved)?"""
        try:
            st = path.stat()
        except OSError:
            return False
        if st.st_size != self.size:
            return False
        return st.st_mtime_ns == self.mtime_ns or sha256_of(path) == self.sha256


@dataclass
class StageRecord:
    """One stage of one session (or one trained model), as the manifest keeps it."""

    session: str
    stage: str
    status: str  # "ok" | "failed"
    key: str
    params: dict[str, Any]
    inputs: dict[str, FileRecord] = field(default_factory=dict)
    outputs: dict[str, FileRecord] = field(default_factory=dict)
    labpipe_version: str = ""
    duration_s: float = 0.0
    finished: str = ""
    error: str | None = None

    def to_json(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> "StageRecord":
        d = dict(d)
        d["inputs"] = {k: FileRecord(**v) for k, v in d.get("inputs", {}).items()}
        d["outputs"] = {k: FileRecord(**v) for k, v in d.get("outputs", {}).items()}
        return cls(**d)


def stage_key(stage: str, params: dict[str, Any], inputs: dict[str, str], version: str) -> str:
    """sha256 over what determines a stage's result: its name, parameters, input hashes, labpipe version."""
    blob = json.dumps({"stage": stage, "params": params, "inputs": inputs, "labpipe_version": version},
                      sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()


class Manifest:
    """Records by (session, stage), loaded from and saved to one output folder.

    Only the process that runs the batch writes the manifest; workers return
    records to it.
    """

    def __init__(self, folder: Path, records: dict[tuple[str, str], StageRecord] | None = None,
                 sessions: dict[str, dict[str, Any]] | None = None) -> None:
        self.folder = folder
        self.records = records or {}
        self.sessions = sessions or {}  # id -> sources and metadata, for the reader of the manifest

    # ---------------------------------------------------------------- load
    @classmethod
    def load(cls, folder: Path) -> "Manifest":
        """The manifest of ``folder``: snapshot plus journal; empty if neither exists."""
        records: dict[tuple[str, str], StageRecord] = {}
        sessions: dict[str, dict[str, Any]] = {}
        snap = folder / SNAPSHOT
        if snap.exists():
            try:
                data = json.loads(snap.read_text(encoding="utf-8"))
            except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
                raise InputError(snap, f"batch manifest is not readable JSON ({exc}); move it away to start afresh") from None
            if data.get("format") != MANIFEST_FORMAT:
                raise InputError(snap, f"not a labpipe batch manifest (format {data.get('format')!r})")
            if data.get("version", 0) > MANIFEST_VERSION:
                raise InputError(snap, f"batch manifest version {data.get('version')} is newer than this labpipe reads")
            sessions = dict(data.get("sessions", {}))
            for d in data.get("records", []):
                r = StageRecord.from_json(d)
                records[(r.session, r.stage)] = r
        for r in _replay(folder / JOURNAL):
            records[(r.session, r.stage)] = r
        return cls(folder, records, sessions)

    def get(self, session: str, stage: str) -> StageRecord | None:
        return self.records.get((session, stage))

    def of_session(self, session: str) -> dict[str, StageRecord]:
        return {st: r for (s, st), r in self.records.items() if s == session}

    # --------------------------------------------------------------- write
    def append(self, records: Iterable[StageRecord]) -> None:
        """Journal ``records`` durably (one line each, fsynced) and apply them."""
        records = list(records)
        if not records:
            return
        text = "".join(json.dumps(r.to_json(), sort_keys=True) + "\n" for r in records)
        # One write of whole lines in append mode: a crash leaves at most a
        # partial last line, which _replay skips.
        fd = os.open(self.folder / JOURNAL, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o666)
        try:
            os.write(fd, text.encode())
            os.fsync(fd)
        finally:
            os.close(fd)
        for r in records:
            self.records[(r.session, r.stage)] = r

    def save(self) -> Path:
        """Write the snapshot atomically, then empty the journal it now contains."""
        data = {
            "format": MANIFEST_FORMAT,
            "version": MANIFEST_VERSION,
            "sessions": self.sessions,
            "records": [self.records[k].to_json() for k in sorted(self.records)],
        }
        path = atomic_write(self.folder / SNAPSHOT,
                            lambda tmp: tmp.write_text(json.dumps(data, indent=1, sort_keys=True), encoding="utf-8"))
        journal = self.folder / JOURNAL
        if journal.exists():
            atomic_write(journal, lambda tmp: None)
        return path


def _replay(journal: Path) -> Iterable[StageRecord]:
    if not journal.exists():
        return
    with open(journal, "rb") as f:
        lines = f.read().split(b"\n")
    for line in lines:
        if not line.strip():
            continue
        try:
            yield StageRecord.from_json(json.loads(line))
        except (json.JSONDecodeError, UnicodeDecodeError, TypeError):
            continue  # a line cut short by a crash: that session is simply redone
