"""The reader registry: format names, content sniffing, and one entry point.

Every reader is a function ``read(path, *, skeleton, fps, units) -> Session``
plus a ``sniff(head)`` predicate over the first bytes of the (decompressed)
file. ``--format auto`` asks each registered reader's sniffer in priority
order and uses the first that claims the file, so a new format is one
module and one :class:`Reader` entry in :func:`default_registry`.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any, Callable, Protocol

import h5py

from labpipe.errors import InputError, first_line
from labpipe.io.labpipe_h5 import HDF5_MAGIC
from labpipe.io.text import read_head
from labpipe.session import Session
from labpipe.skeleton import Skeleton


class ReadFunction(Protocol):
    def __call__(
        self,
        path: Path,
        *,
        skeleton: Skeleton | None = None,
        fps: float | None = None,
        units: str | None = None,
        **options: Any,
    ) -> Session: ...


@dataclass(frozen=True)
class Reader:
    """One input format.

    Attributes
    ----------
    name
        What ``--format`` takes.
    read
        The reader function.
    sniff
        ``sniff(head: bytes, path: Path) -> bool``: does this file look like
        the format? ``head`` is up to 64 KiB of the decompressed content.
    description
        One line for ``labpipe ingest --help`` and ``docs/formats.md``.
    """

    name: str
    read: ReadFunction
    sniff: Callable[[bytes, Path], bool]
    description: str


class ReaderRegistry:
    """Readers by format name, in sniffing priority order."""

    def __init__(self, readers: tuple[Reader, ...] = ()) -> None:
        self._readers: dict[str, Reader] = {}
        for r in readers:
            self._readers[r.name] = r

    def with_reader(self, reader: Reader) -> "ReaderRegistry":
        """A new registry with ``reader`` added (sniffed after the others)."""
        return ReaderRegistry((*self._readers.values(), reader))

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(self._readers)

    def get(self, name: str) -> Reader:
        if name not in self._readers:
            raise InputError(name, f"unknown format (known: auto, {', '.join(self.names)})")
        return self._readers[name]

    def detect(self, path: Path) -> Reader:
        """The first reader whose sniffer claims ``path``."""
        head = read_head(path)
        if not head.strip():
            raise InputError(path, "file is empty")
        for reader in self._readers.values():
            if reader.sniff(head, path):
                return reader
        if head.startswith(HDF5_MAGIC):
            raise InputError(path, _hdf5_problem(path))
        what = _describe_text(head)
        if what:
            raise InputError(path, f"{what}; no poses to read")
        raise InputError(path, f"cannot tell the format from the content; give --format (one of {', '.join(self.names)})")

    def read(self, path: str | Path, format: str = "auto", **options: Any) -> Session:
        """Read ``path`` into a Session with the named (or detected) reader."""
        path = Path(path)
        if not path.exists():
            raise InputError(path, "file does not exist")
        if path.is_dir():
            raise InputError(path, "is a folder, expected a file")
        reader = self.detect(path) if format == "auto" else self.get(format)
        return reader.read(path, **options)


def _hdf5_problem(path: Path) -> str:
    """Why an HDF5 file that no reader claimed cannot be read: what it looks like."""
    from labpipe.io.sleap import describe_hdf5

    try:
        with h5py.File(path, "r") as f:
            what = describe_hdf5(f)
    except OSError as exc:
        return f"HDF5 file cannot be opened (truncated or corrupt?): {first_line(exc)}"
    return f"{what}, in no layout labpipe reads poses from"


def _describe_text(head: bytes) -> str | None:
    """Name the common non-pose files labs keep beside their tracks."""
    if head.startswith(b"\xff\xd8\xff"):
        return "a JPEG image (calibration images go to labpipe calibrate)"
    if head.startswith(b"\x89PNG\r\n\x1a\n"):
        return "a PNG image (depth frames go to labpipe lift --depth, calibration images to labpipe calibrate)"
    if head[4:8] == b"ftyp" or head.startswith(b"RIFF") or head.startswith(b"\x1a\x45\xdf\xa3"):
        return "a video file (calibration videos go to labpipe calibrate; track it with a pose tracker first)"
    text = head.decode("utf-8", errors="replace")
    if text.lstrip().startswith("#") and "|" in text:
        return "a Markdown document"
    if "[cam_" in text and "matrix" in text:
        return "an Anipose camera calibration (cameras, not poses: use it as a rig file for triangulate or lift)"
    if "board_x" in text or "board_type" in text:
        return "a calibration board definition (for labpipe calibrate)"
    if "bodyparts:" in text and ("Task:" in text or "scorer:" in text):
        return "a DeepLabCut project config.yaml (project settings)"
    return None


@lru_cache(maxsize=1)
def default_registry() -> ReaderRegistry:
    """The built-in readers, most specific sniffers first."""
    from labpipe.io import anipose, arrays, deeplabcut, h36m, labpipe_h5, liex, lightning_pose, nwb, sleap

    return ReaderRegistry(
        (
            Reader("labpipe", labpipe_h5.read, labpipe_h5.sniff, "labpipe session HDF5 (this tool's own layout)"),
            Reader("nwb", nwb.read, nwb.sniff, "NWB file with ndx-pose PoseEstimation (0.1-0.4 layouts)"),
            Reader("sleap", sleap.read, sleap.sniff, "SLEAP labels/predictions .slp and analysis .h5"),
            Reader("npy", arrays.read_npy, arrays.sniff_npy, "NumPy .npy array (T, J, D) or (T, I, J, D); needs --skeleton unless the joint count is unique"),
            Reader("h36m", h36m.read, h36m.sniff, "Human3.6M exponential-map text: 99 comma-separated numbers per frame, 50 Hz"),
            # Lightning Pose shares DeepLabCut's layout, so it is asked first; anipose before plain csv
            Reader("lightning-pose", lightning_pose.read, lightning_pose.sniff, "Lightning Pose / EKS prediction CSV (DeepLabCut layout; extra coordinates kept as extras)"),
            Reader("deeplabcut", deeplabcut.read, deeplabcut.sniff, "DeepLabCut predictions: CSV (3-4 header rows) or pandas HDF5 under any key, read without unpickling"),
            Reader("anipose", anipose.read, anipose.sniff, "anipose 3-D CSV: <bodypart>_x/_y/_z/_error/_ncams/_score, M_*, center_*, fnum"),
            Reader("csv", arrays.read_csv, arrays.sniff_csv, "plain CSV: a header of <joint>_x,<joint>_y[,<joint>_z] columns, or bare numbers J x D per row"),
            Reader("liex", liex.read, liex.sniff, "Lie-X depth-tracker text: one frame per line, J x 3 whitespace-separated numbers"),
        )
    )


def read(path: str | Path, format: str = "auto", **options: Any) -> Session:
    """Read any supported file into a :class:`~labpipe.session.Session`.

    Parameters
    ----------
    path
        Input file (``.gz`` text is decompressed transparently).
    format
        A registered format name or ``"auto"`` to sniff the content.
    **options
        ``skeleton`` (name, path or Skeleton), ``fps``, ``units``, and
        reader-specific options; see each reader.
    """
    return default_registry().read(path, format, **options)
