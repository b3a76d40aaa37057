"""The Session: one recording's keypoints in memory, and its HDF5 layout.

Every reader returns a :class:`Session`; every later stage (clean, lift,
fit, train, predict, live, render) reads one. On disk a session is one HDF5
file in the layout documented in ``docs/formats.md`` (schema version
:data:`SCHEMA_VERSION`), written atomically: to a temporary file in the same
folder, flushed, then renamed over the final name, so a crash or an error
never leaves a half-written file under the name a user asked for.

Axes
----
``keypoints`` is ``(T, I, J, D)``: frames, individuals (tracks; 1 for most
recordings), joints in skeleton order, and 2 or 3 coordinates in the
session's ``units``. Missing points are NaN, never 0. ``confidence`` is
``(T, I, J)`` in the source tool's own scale (DeepLabCut likelihood 0-1,
SLEAP scores may exceed 1), NaN where the source gives none.
``timestamps`` are seconds from the first frame, float64.
"""

from __future__ import annotations

import contextlib
import contextvars
import datetime as _dt
import hashlib
import json
import os
import secrets
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Callable, Iterator

import h5py
import numpy as np
from numpy.typing import NDArray

from labpipe import __version__
from labpipe.errors import InputError, LabpipeError, first_line
from labpipe.skeleton import Skeleton

SCHEMA_VERSION = 1
FORMAT_NAME = "labpipe-session"
_STR = h5py.string_dtype("utf-8")


@dataclass
class FitResult:
    """What ``labpipe fit`` adds: the skeleton-constrained Lie parameters.

    Attributes
    ----------
    bone_lengths : (I, J)
        Fixed length of each joint's bone per individual (0 for roots), in
        session units, estimated robustly from the data (median over frames).
    lie_params : (T, I, J, 6)
        Per joint ``(w, t)``: so(3) rotation of the joint's frame relative
        to its parent's (radians) and translation, ``(l, 0, 0)`` for bones,
        the root position for roots (see :mod:`labpipe.kinematics`).
    residual : (T, I, J)
        Distance between the fitted (FK) and recorded joint, session units;
        NaN where the joint was missing.
    frames : str
        The twist convention used (``"transport"`` or ``"reference"``).
    """

    bone_lengths: NDArray[np.float64]
    lie_params: NDArray[np.float64]
    residual: NDArray[np.float64]
    frames: str = "transport"


@dataclass
class Session:
    """One recording: keypoints over time on a skeleton, with provenance.

    Attributes
    ----------
    keypoints : (T, I, J, D) float64
        Positions in ``units``; NaN for missing.
    skeleton
        Defines the joint axis (``skeleton.joints[j]`` is joint ``j``).
    fps
        Nominal frame rate in Hz.
    units
        ``"mm"``, ``"cm"``, ``"m"``, ``"px"`` or ``"au"`` (arbitrary).
    confidence : (T, I, J) float32
        Source-tool confidence, NaN where none was given.
    timestamps : (T,) float64
        Seconds since the first frame.
    individuals
        One name per track along axis 1.
    provenance
        Ordered steps, each a JSON-serialisable dict with at least
        ``"step"``; the first is the ingest with the source file's sha256.
    extras
        Named arrays from the source that stages may need, each with frames
        on axis 0 (e.g. the Human3.6M exponential maps, ``(T, I, 99)``).
    fit
        Set by :func:`labpipe.fit.fit_session`.
    """

    keypoints: NDArray[np.float64]
    skeleton: Skeleton
    fps: float
    units: str
    confidence: NDArray[np.float32] | None = None
    timestamps: NDArray[np.float64] | None = None
    individuals: tuple[str, ...] = ()
    provenance: list[dict[str, Any]] = field(default_factory=list)
    extras: dict[str, NDArray[Any]] = field(default_factory=dict)
    fit: FitResult | None = None

    def __post_init__(self) -> None:
        kp = np.asarray(self.keypoints, dtype=np.float64)
        if kp.ndim == 3:  # (T, J, D): a single individual
            kp = kp[:, None]
        if kp.ndim != 4 or kp.shape[-1] not in (2, 3):
            raise ValueError(f"keypoints must be (T, I, J, D) with D in (2, 3), got shape {kp.shape}")
        t, i, j, _ = kp.shape
        if j != self.skeleton.n_joints:
            raise ValueError(
                f"keypoints have {j} joints but skeleton {self.skeleton.name!r} has {self.skeleton.n_joints}"
            )
        self.keypoints = kp
        if self.confidence is None:
            self.confidence = np.full((t, i, j), np.nan, dtype=np.float32)
        else:
            conf = np.asarray(self.confidence, dtype=np.float32)
            self.confidence = conf.reshape(t, i, j) if conf.size == t * i * j else conf
            if self.confidence.shape != (t, i, j):
                raise ValueError(f"confidence must be {(t, i, j)}, got {conf.shape}")
        if self.timestamps is None:
            self.timestamps = np.arange(t, dtype=np.float64) / float(self.fps)
        else:
            self.timestamps = np.asarray(self.timestamps, dtype=np.float64)
            if self.timestamps.shape != (t,):
                raise ValueError(f"timestamps must be ({t},), got {self.timestamps.shape}")
        if not self.individuals:
            self.individuals = tuple(f"individual_{k}" for k in range(i)) if i > 1 else ("individual_0",)
        self.individuals = tuple(self.individuals)
        if len(self.individuals) != i:
            raise ValueError(f"{len(self.individuals)} individual names for {i} tracks")
        if not (np.isfinite(self.fps) and self.fps > 0):
            raise ValueError(f"fps must be positive, got {self.fps}")

    # ------------------------------------------------------------- shape
    @property
    def n_frames(self) -> int:
        return self.keypoints.shape[0]

    @property
    def n_individuals(self) -> int:
        return self.keypoints.shape[1]

    @property
    def n_joints(self) -> int:
        return self.keypoints.shape[2]

    @property
    def n_dims(self) -> int:
        return self.keypoints.shape[3]

    @property
    def duration(self) -> float:
        """Seconds from the first to one frame past the last frame."""
        return self.n_frames / self.fps

    def with_step(self, step: str, **params: Any) -> "Session":
        """A copy with one more provenance entry (arrays are shared, not copied)."""
        entry = {"step": step, "time": _now(), "labpipe_version": __version__, **params}
        return replace(self, provenance=[*self.provenance, entry])

    def select_individual(self, name: str) -> "Session":
        """A session holding only track ``name`` (fit results are dropped)."""
        if name not in self.individuals:
            raise LabpipeError(f"no individual {name!r}; this session has {', '.join(self.individuals)}")
        k = self.individuals.index(name)
        return replace(
            self,
            keypoints=self.keypoints[:, k : k + 1],
            confidence=self.confidence[:, k : k + 1],
            individuals=(name,),
            extras={key: v[:, k : k + 1] if v.ndim > 1 and v.shape[1] == self.n_individuals else v
                    for key, v in self.extras.items()},
            fit=None,
        ).with_step("select_individual", individual=name)


# The time written into files (provenance steps, ``created``). Reproducible
# pipelines (labpipe batch) fix it per task with provenance_time(); a
# context variable keeps that local to the thread or task that set it.
_STAMP: contextvars.ContextVar[str | None] = contextvars.ContextVar("labpipe_provenance_time", default=None)


def _now() -> str:
    stamp = _STAMP.get()
    return stamp if stamp is not None else _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")


@contextlib.contextmanager
def provenance_time(stamp: str) -> Iterator[None]:
    """Within the block, files this thread writes record ``stamp`` (ISO 8601) instead of the wall clock.

    Two runs on the same inputs then write the same bytes; the wall-clock
    time a step really ran belongs in the caller's own log (the batch
    manifest).
    """
    token = _STAMP.set(stamp)
    try:
        yield
    finally:
        _STAMP.reset(token)


def sha256_of(path: str | Path, chunk: int = 1 << 20) -> str:
    """Hex sha256 of a file's bytes, for provenance."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(chunk), b""):
            h.update(block)
    return h.hexdigest()


# -------------------------------------------------------------- atomic I/O
def atomic_write(path: str | Path, writer: Callable[[Path], None]) -> Path:
    """Run ``writer(tmp_path)`` then rename ``tmp_path`` onto ``path``.

    The temporary file lives in the destination folder (so the rename is
    atomic on one filesystem) and is removed if ``writer`` raises; ``path``
    is then untouched: an existing file keeps its old content.
    """
    path = Path(path)
    folder = path.parent if str(path.parent) else Path(".")
    if not folder.is_dir():
        raise LabpipeError(f"{path}: output folder {folder} does not exist")
    # Not mkstemp: its 0600 mode would survive the rename; this respects the umask.
    tmp_path = folder / f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp"
    os.close(os.open(tmp_path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o666))
    try:
        writer(tmp_path)
        with open(tmp_path, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp_path, path)
    except BaseException:
        tmp_path.unlink(missing_ok=True)
        raise
    return path


def write_session(session: Session, path: str | Path) -> Path:
    """Write ``session`` to ``path`` in the labpipe HDF5 layout, atomically."""
    return atomic_write(path, lambda tmp: _write_h5(session, tmp))


def _write_h5(s: Session, path: Path) -> None:
    with h5py.File(path, "w") as f:
        f.attrs["format"] = FORMAT_NAME
        f.attrs["schema_version"] = SCHEMA_VERSION
        f.attrs["labpipe_version"] = __version__
        f.attrs["fps"] = float(s.fps)
        f.attrs["units"] = s.units
        f.attrs["created"] = _now()
        kp = f.create_dataset("keypoints", data=s.keypoints, compression="gzip", compression_opts=1, shuffle=True)
        kp.attrs["axes"] = "time,individual,joint,space"
        kp.attrs["units"] = s.units
        cf = f.create_dataset("confidence", data=s.confidence, compression="gzip", compression_opts=1, shuffle=True)
        cf.attrs["axes"] = "time,individual,joint"
        ts = f.create_dataset("timestamps", data=s.timestamps)
        ts.attrs["units"] = "s"
        f.create_dataset("individuals", data=np.array(s.individuals, dtype=object), dtype=_STR)
        f.create_dataset("joints", data=np.array(s.skeleton.joint_names, dtype=object), dtype=_STR)
        f.create_dataset("parents", data=s.skeleton.parents.astype(np.int32))
        f.create_dataset("skeleton", data=s.skeleton.to_toml(), dtype=_STR)
        f.create_dataset(
            "provenance", data=np.array([json.dumps(p, sort_keys=True) for p in s.provenance], dtype=object), dtype=_STR
        )
        ex = f.create_group("extras")
        for name, arr in s.extras.items():
            ex.create_dataset(name, data=arr, compression="gzip", compression_opts=1)
        if s.fit is not None:
            g = f.create_group("fit")
            g.attrs["frames"] = s.fit.frames
            g.create_dataset("bone_lengths", data=s.fit.bone_lengths).attrs["axes"] = "individual,joint"
            lp = g.create_dataset("lie_params", data=s.fit.lie_params, compression="gzip", compression_opts=1)
            lp.attrs["axes"] = "time,individual,joint,param"
            lp.attrs["params"] = "wx,wy,wz,tx,ty,tz"
            res = g.create_dataset("residual", data=s.fit.residual, compression="gzip", compression_opts=1)
            res.attrs["axes"] = "time,individual,joint"
            res.attrs["units"] = s.units


def is_session_file(path: str | Path) -> bool:
    """True if ``path`` is an HDF5 file that says it is a labpipe session."""
    try:
        with h5py.File(path, "r") as f:
            return f.attrs.get("format") == FORMAT_NAME
    except (OSError, ValueError):
        return False


def read_session(path: str | Path) -> Session:
    """Read a session written by :func:`write_session`.

    Raises :class:`~labpipe.errors.InputError` naming the file (and dataset)
    for anything that is not a complete labpipe session of a known schema.
    """
    path = Path(path)
    with open_hdf5(path) as f:
        fmt = f.attrs.get("format")
        if fmt != FORMAT_NAME:
            raise InputError(
                path, f"HDF5 file is not a labpipe session (attribute 'format' is {fmt!r}, expected {FORMAT_NAME!r})"
            )
        version = int(f.attrs.get("schema_version", -1))
        if version > SCHEMA_VERSION or version < 1:
            raise InputError(path, f"session schema version {version} is not supported (this labpipe reads 1..{SCHEMA_VERSION})")
        try:
            skeleton = Skeleton.from_toml(_read_str(f, "skeleton", path), f"{path}:/skeleton")
            session = Session(
                keypoints=_read(f, "keypoints", path),
                skeleton=skeleton,
                fps=float(f.attrs["fps"]),
                units=str(f.attrs["units"]),
                confidence=_read(f, "confidence", path),
                timestamps=_read(f, "timestamps", path),
                individuals=tuple(x.decode() if isinstance(x, bytes) else str(x) for x in _read(f, "individuals", path)),
                provenance=[json.loads(x) for x in _read_strs(f, "provenance", path)],
                extras={k: _read(f, f"extras/{k}", path) for k in f.get("extras", {})},
            )
            if "fit" in f:
                session.fit = FitResult(
                    bone_lengths=_read(f, "fit/bone_lengths", path),
                    lie_params=_read(f, "fit/lie_params", path),
                    residual=_read(f, "fit/residual", path),
                    frames=str(f["fit"].attrs.get("frames", "transport")),
                )
        except KeyError as exc:
            raise InputError(path, f"missing attribute {exc}") from None
        except (ValueError, json.JSONDecodeError) as exc:
            raise InputError(path, f"inconsistent session: {exc}") from None
    return session


def open_hdf5(path: str | Path) -> h5py.File:
    """Open an HDF5 file for reading; an :class:`InputError` naming it if it is absent or unreadable."""
    path = Path(path)
    if not path.exists():
        raise InputError(path, "file does not exist")
    try:
        return h5py.File(path, "r")
    except OSError as exc:
        raise InputError(path, f"not a readable HDF5 file (truncated or corrupt?): {first_line(exc)}") from None




def _read(f: h5py.File, name: str, path: Path) -> NDArray[Any]:
    if name not in f:
        raise InputError(path, "required dataset is missing", f"/{name}")
    try:
        return f[name][()]
    except (OSError, ValueError, TypeError) as exc:
        raise InputError(path, f"cannot read dataset (truncated file?): {first_line(exc)}", f"/{name}") from None


def _read_strs(f: h5py.File, name: str, path: Path) -> Iterator[str]:
    for x in _read(f, name, path):
        yield x.decode() if isinstance(x, bytes) else str(x)


def _read_str(f: h5py.File, name: str, path: Path) -> str:
    x = _read(f, name, path)
    return x.decode() if isinstance(x, bytes) else str(x)
