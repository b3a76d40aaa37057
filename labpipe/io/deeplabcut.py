"""DeepLabCut pose output: ``.csv`` and pandas ``.h5``, 2-D and 3-D, one or many animals.

DeepLabCut keeps a video's predictions in a pandas DataFrame, one row per
frame, whose columns carry a MultiIndex, and writes it with
``DataFrame.to_csv`` and ``DataFrame.to_hdf``. The levels are

* ``scorer``: the network that made the predictions, e.g.
  ``DLC_resnet50_openfieldAug20shuffle1_30000`` (``DeepCut_resnet50_...``
  before DeepLabCut 2.1; ``DLC_3D`` for triangulated 3-D). One value per file;
  it is recorded in provenance and otherwise carries no meaning;
* ``individuals`` (multi-animal projects only): track names such as
  ``individual1``; bodyparts that belong to no animal (the corners of an
  arena, a lever: DeepLabCut's *unique bodyparts*) sit under the pseudo
  individual ``single``;
* ``bodyparts``: the labelled points;
* ``coords``: ``x, y, likelihood`` for 2-D predictions (pixels; likelihood
  is the network's 0-1 score), ``x, y, z`` for DeepLabCut 3-D (units of the
  stereo calibration, which DeepLabCut does not record: ``au``).

CSV
    Three header rows (``scorer`` / ``bodyparts`` / ``coords``), four with
    ``individuals``, each starting with the level's name; then one row per
    frame whose first field is the frame number. A point the tracker did not
    report (multi-animal tracks that have not started, filtered outliers) is
    an *empty field*; it becomes NaN, never 0.
HDF5
    The same DataFrame, ``format="table"`` (what DeepLabCut writes) or
    ``"fixed"``, under any key (``df_with_missing``, ``tracks``,
    ``df_output``...). The column labels are pickled PyTables attributes;
    they are decoded by :mod:`labpipe.io.pytables_attrs`, which refuses any
    pickle that would import or call code. ``pandas.read_hdf`` is never used.

Mapping to a Session
--------------------
* Every individual is a track (axis 1), in the file's column order, named
  as in the file; a single-animal file has one track, ``individual_0``.
* **Unique bodyparts**: the ``single`` pseudo-individual becomes a track of
  its own named ``single``. The joint axis is the union of every track's
  bodyparts in first-appearance order, so an animal's track is NaN at the
  unique bodyparts and the ``single`` track is NaN at the animals'
  bodyparts. ``individual="single"`` keeps just the unique bodyparts;
  ``individual="individual1"`` keeps that animal with only the bodyparts it
  has columns for. Provenance lists ``unique_bodyparts``.
* Confidence is the likelihood as written (0-1); NaN for 3-D files.
* Timestamps are ``(frame - first frame) / fps``: the frame numbers of the
  index, so a gap in them stays a gap in time; ``first_frame`` is recorded.
  DeepLabCut stores no frame rate: ``fps`` defaults to 30 (or the
  skeleton's).
* Files with more than one scorer (merged comparisons), image-path indices
  (``CollectedData_*`` labelled training frames, not a recording) and the
  ``*_skeleton.csv`` bone-length tables of ``analyzeskeleton`` are refused
  with a message that says what they are.
"""

from __future__ import annotations

import csv
import io
import re
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import h5py
import numpy as np
from numpy.typing import NDArray

from labpipe.errors import InputError, first_line
from labpipe.io.common import (
    UNKNOWN_POLICIES,
    ingest_entry,
    map_bodyparts,
    reject_options,
    resolve_skeleton,
    skeleton_from_names,
)
from labpipe.io.pytables_attrs import PandasFrame, pandas_groups, read_frame
from labpipe.io.text import HEAD_BYTES, read_bytes, read_head
from labpipe.session import Session
from labpipe.skeleton import Skeleton

FORMAT = "deeplabcut"
DEFAULT_FPS = 30.0
HDF5_MAGIC = b"\x89HDF\r\n\x1a\n"
_GZIP_MAGIC = b"\x1f\x8b"

POSITION_COORDS = ("x", "y", "z")
CONFIDENCE_COORD = "likelihood"
DLC_COORDS = frozenset({"x", "y", "z", "likelihood"})
_LEVELS = ("scorer", "individuals", "bodyparts", "coords")
_SKELETON_COORDS = frozenset({"length", "orientation", "likelihood"})
#: The pseudo-individual DeepLabCut files unique bodyparts under.
UNIQUE_INDIVIDUAL = "single"


# ================================================================ sniffing
def header_rows(data: bytes, n: int = 6) -> list[list[str]]:
    """The first ``n`` lines of ``data`` split as CSV (quotes honoured), or ``[]``.

    Only those lines are decoded (the rest of a large file is not copied).
    """
    end = _line_offset(data, n)
    lines = data[:end].split(b"\n")[:n]
    text = [ln.rstrip(b"\r").decode("utf-8", errors="replace") for ln in lines]
    try:
        return [row for row in csv.reader(text)]
    except csv.Error:
        return []


def dlc_header_depth(rows: list[list[str]], strict: bool = True) -> int:
    """Header rows of a DeepLabCut-layout CSV (3 or 4), or 0 if it is not one.

    The first cells name the column levels: ``scorer``, optionally
    ``individuals``, ``bodyparts`` and last ``coords``. ``strict`` also
    requires every header row to have the same number of fields (a sniffer
    passes ``False``: its 64 KiB head may cut a long header row short).
    """
    if not rows or len(rows[0]) < 2 or rows[0][0].strip().lower() != "scorer":
        return 0
    for k in (3, 4):
        if len(rows) < k:
            return 0
        firsts = [r[0].strip().lower() if r else "" for r in rows[:k]]
        if firsts[-1] == "coords" and "bodyparts" in firsts:
            if strict and any(len(r) != len(rows[0]) for r in rows[:k]):
                return 0
            return k
    return 0


def long_scorer_row(head: bytes, rows: list[list[str]]) -> bool:
    """A head that ends inside the header: a first row ``scorer,S,S,S...`` longer than the head.

    A multi-animal project with many bodyparts repeats the scorer name in
    every column: the scorer row alone can exceed the 64 KiB a sniffer sees.
    """
    return (len(head) >= HEAD_BYTES and head.count(b"\n") < 3 and len(rows) >= 1 and len(rows[0]) > 2
            and rows[0][0].strip().lower() == "scorer" and len(set(rows[0][1:-1])) == 1)


def is_dlc_skeleton_csv(rows: list[list[str]]) -> bool:
    """DeepLabCut ``analyzeskeleton`` output: bone ``length, orientation, likelihood`` per bodypart pair."""
    if len(rows) < 2 or len(rows[0]) < 2 or rows[0][0].strip() or rows[1][0].strip():
        return False
    coords = {c.strip().lower() for c in rows[1][1:] if c.strip()}
    return bool(coords) and coords <= _SKELETON_COORDS and "length" in coords


def is_hdf5_head(head: bytes) -> bool:
    """HDF5's signature at byte 0 or after a user block (512, 1024, 2048 ... bytes)."""
    if head.startswith(HDF5_MAGIC):
        return True
    offset = 512
    while offset + len(HDF5_MAGIC) <= len(head):
        if head[offset : offset + len(HDF5_MAGIC)] == HDF5_MAGIC:
            return True
        offset *= 2
    return False


def sniff(head: bytes, path: Path) -> bool:
    """A DeepLabCut CSV (3-4 header rows scorer/[individuals]/bodyparts/coords),
    a DeepLabCut ``*_skeleton.csv`` (claimed so that reading it can say what
    it is), or an HDF5 file holding a pandas DataFrame.

    Only group attributes are looked at (``pandas_type``); no pickled
    attribute is decoded while sniffing.
    """
    if is_hdf5_head(head):
        try:
            with h5py.File(path, "r") as f:
                return bool(pandas_groups(f))
        except Exception:  # a sniffer answers, it never raises
            return False
    rows = header_rows(head)
    return dlc_header_depth(rows, strict=False) > 0 or is_dlc_skeleton_csv(rows) or long_scorer_row(head, rows)


# ============================================================ pose tables
@dataclass
class PoseTable:
    """A DeepLabCut-layout table, before it is given meaning.

    Attributes
    ----------
    columns
        One tuple of level values per data column (the index excluded).
    level_names
        Name of each level as the file gives it (``None`` where unnamed).
    index
        ``(T,)`` row index as the file gives it (frame numbers, or text).
    values
        ``(T, C)`` float64, NaN where the file has no value.
    layout
        ``"csv"``, ``"h5-table"`` or ``"h5-fixed"``.
    where
        How errors point at the column labels (``"lines 1-3"``, an HDF5 key).
    key
        The HDF5 key the frame was read from (``None`` for CSV).
    """

    columns: list[tuple[str, ...]]
    level_names: list[str | None]
    index: NDArray[Any]
    values: NDArray[np.float64]
    layout: str
    where: str
    key: str | None = None


def read_csv_table(path: Path, data: bytes | None = None) -> PoseTable:
    """Parse a DeepLabCut-layout CSV into a :class:`PoseTable` (fast path: one C parse).

    Empty fields become NaN. Errors name the line (1-based, counting the
    header) and field.
    """
    if data is None:
        data = read_bytes(path)
    if _NON_SPACE.search(data) is None:
        raise InputError(path, "file is empty (expected DeepLabCut's header rows scorer / bodyparts / coords)")
    rows = header_rows(data, 8)
    if is_dlc_skeleton_csv(rows):
        raise InputError(
            path,
            "this is a DeepLabCut skeleton file (analyzeskeleton output: bone length, orientation and likelihood "
            "per bodypart pair), not poses; ingest the pose file it was computed from "
            "(<video>DLC_<scorer>.h5 or .csv without the _skeleton suffix)",
            "lines 1-2",
        )
    depth = _header_depth_or_fail(path, rows)
    header = rows[:depth]
    ncol = len(header[0])
    if ncol < 2:
        raise InputError(path, "header has no data columns", "line 1")
    # pandas writes one more header row when the index has a name: "frame,,,,"
    skip = depth
    if len(rows) > depth and rows[depth] and not _is_number(rows[depth][0]) and rows[depth][0].strip() \
            and all(not c.strip() for c in rows[depth][1:]):
        skip += 1
    columns = [tuple(r[c].strip() for r in header) for c in range(1, ncol)]
    level_names = [r[0].strip().lower() or None for r in header]
    offset = _line_offset(data, skip)
    first = rows[skip][0].strip() if len(rows) > skip and rows[skip] else ""
    if first and not _is_number(first):
        raise InputError(
            path,
            f"rows are indexed by {first[:60]!r}, not frame numbers: this looks like "
            "labelled training images (DeepLabCut CollectedData_* / labeled-data, Lightning Pose predictions on "
            "labelled frames), not predictions for a video; labpipe ingests recordings",
            f"line {skip + 1}",
        )
    table = parse_csv_body(data, offset, skip, ncol, path)
    if len(table) == 0:
        raise InputError(path, f"no frames after the {skip} header rows")
    # values are a view (columns 1..): gathered column by column later, never copied whole
    return PoseTable(columns, level_names, table[:, 0], table[:, 1:], "csv", f"lines 1-{depth}")


def _header_depth_or_fail(path: Path, rows: list[list[str]]) -> int:
    depth = dlc_header_depth(rows)
    if depth:
        return depth
    firsts: list[str] = []
    for r in rows[:6]:
        first = r[0].strip().lower() if r else ""
        if _is_number(first):
            break
        firsts.append(first)
    expected = "expected header rows 'scorer', ['individuals',] 'bodyparts', 'coords'"
    if not firsts or firsts[0] != "scorer":
        found = firsts[0] if firsts else (rows[0][0] if rows and rows[0] else "")
        raise InputError(path, f"line 1 starts with {found!r}; {expected}", "line 1")
    shown = ", ".join(repr(f) for f in firsts)
    span = "line 1" if len(firsts) == 1 else f"lines 1-{len(firsts)}"
    for name in ("bodyparts", "coords"):
        if name not in firsts:
            raise InputError(path, f"the {name!r} header row is missing (header rows: {shown}); {expected}", span)
    depth = firsts.index("coords") + 1
    lengths = [len(r) for r in rows[:depth]]
    if len(set(lengths)) > 1:
        raise InputError(path, f"header rows have different numbers of fields ({', '.join(map(str, lengths))})",
                         f"lines 1-{depth}")
    raise InputError(path, f"header rows are {shown}; {expected}", span)


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _line_offset(data: bytes, n: int) -> int:
    pos = 0
    for _ in range(n):
        nl = data.find(b"\n", pos)
        if nl < 0:
            return len(data)
        pos = nl + 1
    return pos


_EMPTY_FIELD = re.compile(rb",(?=[,\r\n])")
_NON_SPACE = re.compile(rb"\S")


def parse_csv_body(
    data: bytes, offset: int, skipped_lines: int, ncol: int, path: Path, index_first: bool = True
) -> NDArray[np.float64]:
    """Rows of ``ncol`` comma-separated numbers from line ``skipped_lines + 1`` on; empty fields are NaN.

    ``data[offset:]`` must start at that line. The rows are parsed by
    NumPy's C ``loadtxt`` -- straight from ``data`` when no field is empty,
    else after one regular-expression pass that writes ``nan`` into the
    empty fields (a fifth to a quarter of the parse time). On failure the
    body is scanned again, in Python, only to name the first bad line
    (1-based, counting the header) and field. ``index_first``: field 1 is
    the frame number (DeepLabCut's index column), never empty.
    """
    if _NON_SPACE.search(data, offset) is None:
        return np.empty((0, ncol))
    fast = _pandas_table(data, offset, ncol)
    if fast is not None:
        return fast
    empty_inside = data.find(b",,", offset) >= 0 or data.find(b",\n", offset) >= 0 or data.find(b",\r", offset) >= 0
    empty_first = not index_first and (data.startswith(b",", offset) or data.find(b"\n,", offset) >= 0)
    empty_last = data.endswith(b",")
    if empty_inside or empty_first or empty_last:
        body = data[offset:]
        if empty_last:
            body += b"\n"  # so that the empty last field is followed by a line end
        if empty_inside or empty_last:
            body = _EMPTY_FIELD.sub(b",nan", body)
        if empty_first:
            body = (b"nan" if body.startswith(b",") else b"") + body.replace(b"\n,", b"\nnan,")
        source, skip = body, 0
    else:
        source, skip = data, skipped_lines  # BytesIO shares the bytes: no copy of a large file
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            table = np.loadtxt(io.BytesIO(source), delimiter=",", dtype=np.float64, comments=None, ndmin=2,
                               skiprows=skip)
    except (ValueError, UserWarning):
        _raise_bad_line(source[offset:] if skip else source, skipped_lines, ncol, path, index_first)
        raise InputError(path, f"cannot parse rows of {ncol} comma-separated numbers") from None
    if table.shape[1] != ncol:
        _raise_bad_line(source[offset:] if skip else source, skipped_lines, ncol, path, index_first)
        raise InputError(path, f"rows have {table.shape[1]} fields, the header {ncol}")
    return table


def _fields_per_line(body: NDArray[np.uint8]) -> NDArray[np.int64]:
    """Comma count + 1 of every non-blank line of ``body`` (bytes as uint8), vectorised."""
    newlines = np.flatnonzero(body == 10)
    ends = np.append(newlines, len(body))
    starts = np.concatenate([[0], newlines + 1])
    commas = np.flatnonzero(body == 44)
    count = np.searchsorted(commas, ends) - np.searchsorted(commas, starts) + 1
    blank = (ends - starts) <= 1  # empty or a lone carriage return
    return count[~blank]


def _pandas_table(data: bytes, offset: int, ncol: int) -> NDArray[np.float64] | None:
    """pandas' C parser on the body, when it gives exactly what loadtxt would; else ``None``.

    pandas parses DeepLabCut's 17-digit numbers about four times faster than
    ``np.loadtxt``. It is used only under guards that keep loadtxt's
    strictness: only empty fields count as missing (no "NA"/"null"
    guessing), every line must have exactly ``ncol`` fields (pandas would pad
    a short, truncated line with NaN silently), and anything it cannot parse
    as a number sends the body to the slow path, which names the bad line.
    """
    try:
        import pandas as pd
    except ImportError:
        return None
    body = np.frombuffer(data, dtype=np.uint8, offset=offset)
    if not np.all(_fields_per_line(body) == ncol):
        return None
    try:
        frame = pd.read_csv(io.BytesIO(data[offset:]), header=None, dtype=np.float64, keep_default_na=False,
                            na_values=[""], engine="c", skip_blank_lines=True)
    except (ValueError, TypeError, pd.errors.ParserError):
        return None
    table = frame.to_numpy(dtype=np.float64)
    return table if table.ndim == 2 and table.shape[1] == ncol else None


def _raise_bad_line(body: bytes, skipped: int, ncol: int, path: Path, index_first: bool) -> None:
    for k, raw in enumerate(body.split(b"\n"), start=skipped + 1):
        line = raw.rstrip(b"\r")
        if not line.strip():
            continue
        try:
            text = line.decode("utf-8")
        except UnicodeDecodeError:
            raise InputError(path, "not text (bytes that are not UTF-8)", f"line {k}") from None
        fields = text.split(",")
        if len(fields) != ncol:
            detail = f"frame number + {ncol - 1} values, " if index_first else ""
            raise InputError(path, f"expected {ncol} comma-separated fields ({detail}as in the header), "
                                   f"found {len(fields)}", f"line {k}")
        for c, f in enumerate(fields, start=1):
            if not _is_number(f):
                what = "the frame number" if c == 1 and index_first else "a number or an empty field"
                raise InputError(path, f"field {c} is {f.strip()[:30]!r}, expected {what}", f"line {k}")


def read_h5_table(path: Path, key: str | None = None) -> PoseTable:
    """The DataFrame in a pandas HDF5 file as a :class:`PoseTable` (never unpickling).

    Parameters
    ----------
    key
        The pandas key to read; needed only when the file holds several
        DataFrames (the error lists them).
    """
    with open(path, "rb") as fh:
        if fh.read(2) == _GZIP_MAGIC:
            raise InputError(path, "a gzip-compressed HDF5 file; decompress it first (HDF5 is read in place)")
    try:
        f = h5py.File(path, "r")
    except OSError as exc:
        raise InputError(path, f"HDF5 file cannot be opened (truncated or corrupt?): {first_line(exc)}") from None
    with f:
        try:
            keys = pandas_groups(f)
        except (OSError, RuntimeError, KeyError) as exc:
            raise InputError(path, f"HDF5 file cannot be walked (truncated or corrupt?): {first_line(exc)}") from None
        if key is not None:
            k = "/" + key.strip("/")
            if k not in keys:
                raise InputError(path, f"no pandas DataFrame under key {key!r}; keys: {', '.join(keys) or 'none'}")
            keys = [k]
        if not keys:
            top = ", ".join(list(f.keys())[:6]) or "nothing"
            raise InputError(path, f"HDF5 file holds no pandas DataFrame (no group with attribute pandas_type "
                                   f"'frame' or 'frame_table'; top level holds {top}); not a DeepLabCut file")
        if len(keys) > 1:
            raise InputError(path, f"HDF5 file holds {len(keys)} DataFrames ({', '.join(keys)}); choose one with the reader option key=...")
        try:
            frame = read_frame(f, keys[0], path)
        except (OSError, RuntimeError) as exc:
            raise InputError(path, f"cannot read (truncated or corrupt?): {first_line(exc)}", keys[0]) from None
    return _table_from_frame(frame, path)


def _table_from_frame(frame: PandasFrame, path: Path) -> PoseTable:
    if frame.index_kind in ("string", "multi") or frame.index.dtype.kind in "OSU":
        sample = str(frame.index[0]) if len(frame.index) else ""
        raise InputError(
            path,
            f"rows are indexed by {sample[:60]!r} ({frame.index_kind} index), not frame numbers: this looks like "
            "labelled training images (DeepLabCut CollectedData_*), not predictions for a video; labpipe ingests "
            "recordings",
            f"{frame.key}",
        )
    columns = [c if isinstance(c, tuple) else (c,) for c in frame.columns]
    bad = [c for c in columns if not all(isinstance(v, str) for v in c)]
    if bad:
        raise InputError(path, f"column label {bad[0]!r} is not made of strings", frame.key)
    return PoseTable(columns, [n.lower() if n else None for n in frame.level_names], frame.index,
                     frame.values, f"h5-{frame.layout}", frame.key, frame.key)


# ============================================================ the meaning
@dataclass
class _Columns:
    """Where each data column goes: per-column (track, bodypart, role)."""

    scorer: str
    individuals: list[str]
    bodyparts: list[str]
    dims: int
    pos: tuple[NDArray[np.intp], NDArray[np.intp], NDArray[np.intp], NDArray[np.intp]]  # col, track, bp, axis
    conf: tuple[NDArray[np.intp], NDArray[np.intp], NDArray[np.intp]]  # col, track, bp
    extra: dict[str, tuple[NDArray[np.intp], NDArray[np.intp], NDArray[np.intp]]]
    has_bodypart: NDArray[np.bool_]  # (tracks, bodyparts): does the file have columns for the pair
    multi_animal: bool


def _level_positions(names: list[str | None], depth: int, path: Path, where: str) -> dict[str, int | None]:
    lowered = [n.lower() if n else None for n in names]
    if "bodyparts" in lowered and "coords" in lowered:
        return {lv: (lowered.index(lv) if lv in lowered else None) for lv in _LEVELS}
    by_depth = {2: (None, None, 0, 1), 3: (0, None, 1, 2), 4: (0, 1, 2, 3)}
    if depth not in by_depth:
        raise InputError(path, f"column labels have {depth} levels ({', '.join(str(n) for n in names)}); expected "
                               "DeepLabCut's scorer, [individuals,] bodyparts, coords", where)
    return dict(zip(_LEVELS, by_depth[depth]))


def plan_columns(table: PoseTable, path: Path, extra_coords: bool, fmt_hint: str = "") -> _Columns:
    """Interpret a table's column labels (see the module docstring).

    ``extra_coords``: coordinates other than x, y, z, likelihood become
    extras (Lightning Pose / EKS variances) instead of an error.
    """
    depth = len(table.columns[0]) if table.columns else 0
    if any(len(c) != depth for c in table.columns):
        raise InputError(path, "column labels have different numbers of levels", table.where)
    lv = _level_positions(table.level_names, depth, path, table.where)
    scorers = list(dict.fromkeys(c[lv["scorer"]] for c in table.columns)) if lv["scorer"] is not None else [""]
    if len(scorers) > 1:
        raise InputError(path, f"columns come from {len(scorers)} scorers ({', '.join(scorers[:4])}); labpipe reads "
                               "one model's predictions per file (split the file per scorer)", table.where)
    ind_of = [c[lv["individuals"]] if lv["individuals"] is not None else "" for c in table.columns]
    bp_of = [c[lv["bodyparts"]] for c in table.columns]
    coord_of = [c[lv["coords"]].lower() for c in table.columns]
    individuals = list(dict.fromkeys(ind_of))
    bodyparts = list(dict.fromkeys(bp_of))
    for c, (bp, coord) in enumerate(zip(bp_of, coord_of)):
        if not bp or not coord:
            raise InputError(path, f"column {c + 2} {table.columns[c]!r} names no bodypart or coordinate; "
                                   "expected pose columns only", table.where)
    i_idx = {n: k for k, n in enumerate(individuals)}
    j_idx = {n: k for k, n in enumerate(bodyparts)}
    groups: dict[tuple[int, int], dict[str, int]] = {}
    for c, (ind, bp, coord) in enumerate(zip(ind_of, bp_of, coord_of)):
        g = groups.setdefault((i_idx[ind], j_idx[bp]), {})
        if coord in g:
            hint = "" if lv["individuals"] is not None else " (a multi-animal file without its 'individuals' row?)"
            raise InputError(path, f"coordinate {coord!r} of bodypart {bp!r}{_of(ind)} appears twice{hint}",
                             table.where)
        g[coord] = c
    unknown = sorted({co for co in coord_of if co not in DLC_COORDS})
    if unknown and not extra_coords:
        raise InputError(path, f"coordinate columns {', '.join(unknown[:6])} are not DeepLabCut's (x, y, "
                               f"likelihood, or x, y, z for 3-D){fmt_hint}", table.where)
    dims = 3 if "z" in coord_of else 2
    need = POSITION_COORDS[:dims]
    pos: list[tuple[int, int, int, int]] = []
    conf: list[tuple[int, int, int]] = []
    extra: dict[str, list[tuple[int, int, int]]] = {}
    has = np.zeros((len(individuals), len(bodyparts)), dtype=bool)
    for (i, j), g in groups.items():
        missing = [a for a in need if a not in g]
        if missing:
            raise InputError(path, f"bodypart {bodyparts[j]!r}{_of(individuals[i])} has coordinates "
                                   f"{', '.join(g)}; expected {', '.join(need)}", table.where)
        has[i, j] = True
        pos += [(g[a], i, j, d) for d, a in enumerate(need)]
        if CONFIDENCE_COORD in g:
            conf.append((g[CONFIDENCE_COORD], i, j))
        for co, c in g.items():
            if co not in DLC_COORDS:
                extra.setdefault(co, []).append((c, i, j))

    def arr(rows: list[tuple[int, ...]], n: int) -> tuple[NDArray[np.intp], ...]:
        a = np.array(rows, dtype=np.intp).reshape(-1, n)
        return tuple(a[:, k] for k in range(n))

    return _Columns(
        scorer=scorers[0],
        individuals=individuals if lv["individuals"] is not None else [],
        bodyparts=bodyparts,
        dims=dims,
        pos=arr(pos, 4),  # type: ignore[arg-type]
        conf=arr(conf, 3),  # type: ignore[arg-type]
        extra={k: arr(v, 3) for k, v in extra.items()},  # type: ignore[misc]
        has_bodypart=has,
        multi_animal=lv["individuals"] is not None,
    )


def _of(ind: str) -> str:
    return f" of individual {ind!r}" if ind else ""


def frame_timestamps(index: NDArray[Any], fps: float, path: Path, where: str) -> tuple[NDArray[np.float64], int]:
    """Seconds since the first frame from the frame numbers of ``index``, and the first frame number.

    Frame numbers must be whole and strictly increasing (a gap is kept as a
    gap in time).
    """
    idx = np.asarray(index, dtype=np.float64)
    bad = ~np.isfinite(idx) | (idx != np.round(idx))
    if bad.any():
        k = int(np.flatnonzero(bad)[0])
        raise InputError(path, f"frame number {index[k]!r} of row {k + 1} is not a whole number", where)
    steps = np.diff(idx)
    if (steps <= 0).any():
        k = int(np.flatnonzero(steps <= 0)[0]) + 1
        raise InputError(path, f"frame numbers must increase: row {k + 1} has frame {int(idx[k])} after "
                               f"{int(idx[k - 1])}", where)
    return (idx - idx[0]) / fps, int(idx[0]) if len(idx) else 0


def session_from_table(
    table: PoseTable,
    path: Path,
    fmt: str,
    *,
    skeleton: Skeleton | str | Path | None,
    fps: float | None,
    units: str | None,
    individual: str | None,
    unknown: str | None,
    extra_coords: bool = False,
    skeleton_name: str = "deeplabcut-bodyparts",
    fmt_hint: str = "",
    params: dict[str, Any] | None = None,
    extra_names: dict[str, str] | None = None,
    natural_units: str | None = None,
) -> Session:
    """Turn a :class:`PoseTable` into a :class:`Session` (tracks, skeleton, provenance).

    Parameters
    ----------
    skeleton, unknown
        ``None``: the skeleton is the file's bodyparts (roots, no bones:
        DeepLabCut files carry no edges). Otherwise bodyparts are matched to
        the skeleton's joints through aliases; ``unknown`` says what happens
        to the ones it lacks (``error``/``keep``/``drop``, reported in
        provenance under ``bodypart_mapping``).
    individual
        Keep only this track (a name from the file; ``individual_0`` for a
        single-animal file).
    extra_coords
        Keep coordinates other than x/y/z/likelihood as ``extras[<coord>]``,
        ``(T, I, J)`` float64 in joint order (Lightning Pose, EKS);
        ``extra_names`` renames them.
    natural_units
        The data's own units when the user gives none (default ``px`` for
        2-D, ``au`` for 3-D).
    """
    if unknown is not None and unknown not in UNKNOWN_POLICIES:
        raise InputError(path, f"unknown-bodypart policy must be one of {', '.join(UNKNOWN_POLICIES)}, not {unknown!r}")
    plan = plan_columns(table, path, extra_coords, fmt_hint)
    names = plan.individuals or ["individual_0"]
    tracks = list(range(len(names)))
    if individual is not None:
        if individual not in names:
            raise InputError(path, f"no individual {individual!r}; this file has: {', '.join(names)}")
        tracks = [names.index(individual)]
    keep_bp = np.flatnonzero(plan.has_bodypart[tracks].any(axis=0))
    bodyparts = [plan.bodyparts[j] for j in keep_bp]
    unique = []
    if UNIQUE_INDIVIDUAL in plan.individuals:
        s = plan.individuals.index(UNIQUE_INDIVIDUAL)
        animals = [i for i in range(len(plan.individuals)) if i != s]
        only_single = plan.has_bodypart[s] & ~plan.has_bodypart[animals].any(axis=0) if animals else plan.has_bodypart[s]
        unique = [plan.bodyparts[j] for j in np.flatnonzero(only_single)]
    dims = plan.dims
    units = units or natural_units or ("px" if dims == 2 else "au")
    report: dict[str, Any] | None = None
    if skeleton is None:
        rate = float(fps or DEFAULT_FPS)
        sk = skeleton_from_names(bodyparts, None, name=skeleton_name, units=units, fps=rate, source=str(path))
        joint_of = np.full(len(plan.bodyparts), -1, dtype=np.intp)
        joint_of[keep_bp] = np.arange(len(keep_bp))
    else:
        base = resolve_skeleton(skeleton, None, path)
        targets, sk, report = map_bodyparts(bodyparts, base, unknown, path)
        rate = float(fps or sk.fps)
        joint_of = np.full(len(plan.bodyparts), -1, dtype=np.intp)
        joint_of[keep_bp] = [-1 if t is None else t for t in targets]
    track_of = np.full(len(names), -1, dtype=np.intp)
    track_of[tracks] = np.arange(len(tracks))
    timestamps, first_frame = frame_timestamps(table.index, rate, path, table.where)
    t, i, j = len(table.values), len(tracks), sk.n_joints
    kp = np.full((t, i, j, dims), np.nan)
    col, tr, bp, ax = plan.pos
    tr, jt = track_of[tr], joint_of[bp]
    ok = (tr >= 0) & (jt >= 0)
    kp[:, tr[ok], jt[ok], ax[ok]] = table.values[:, col[ok]]
    cf = np.full((t, i, j), np.nan, dtype=np.float32)
    col, tr, bp = plan.conf
    tr, jt = track_of[tr], joint_of[bp]
    ok = (tr >= 0) & (jt >= 0)
    cf[:, tr[ok], jt[ok]] = table.values[:, col[ok]]
    extras: dict[str, NDArray[Any]] = {}
    for name, (col, tr, bp) in plan.extra.items():
        tr, jt = track_of[tr], joint_of[bp]
        ok = (tr >= 0) & (jt >= 0)
        ex = np.full((t, i, j), np.nan)
        ex[:, tr[ok], jt[ok]] = table.values[:, col[ok]]
        extras[(extra_names or {}).get(name, _extra_name(name))] = ex
    fps_source = "given" if fps else (f"skeleton {sk.name}" if skeleton is not None else "default (the file stores none)")
    entry = ingest_entry(
        path, fmt, skeleton=sk.name, fps=rate, fps_source=fps_source, units=units, layout=table.layout,
        individuals=[names[k] for k in tracks], bodyparts=bodyparts, first_frame=first_frame, **(params or {}),
    )
    if plan.scorer:
        entry["scorer"] = plan.scorer
    if table.key is not None:
        entry["key"] = table.key
    if plan.multi_animal:
        entry["file_individuals"] = plan.individuals
    if unique:
        entry["unique_bodyparts"] = unique
    if individual is not None:
        entry["individual"] = individual
    if extras:
        entry["extras"] = sorted(extras)
    if report is not None:
        entry["bodypart_mapping"] = report
    return Session(
        keypoints=kp,
        skeleton=sk,
        fps=rate,
        units=units,
        confidence=cf,
        timestamps=timestamps,
        individuals=tuple(names[k] for k in tracks),
        provenance=[entry],
        extras=extras,
    )


def _extra_name(coord: str) -> str:
    return re.sub(r"[^0-9A-Za-z_.-]", "_", coord)




# ================================================================ reader
def read(
    path: Path,
    *,
    skeleton: Skeleton | str | Path | None = None,
    fps: float | None = None,
    units: str | None = None,
    individual: str | None = None,
    unknown: str | None = None,
    key: str | None = None,
    **options: Any,
) -> Session:
    """Read DeepLabCut predictions (``.csv`` or ``.h5``, by content) into a Session.

    Parameters
    ----------
    path
        The ``.csv`` (optionally gzip-compressed) or ``.h5``.
    skeleton
        ``None`` to use the file's bodyparts as the skeleton, else a
        skeleton (name, path or object) whose joints the bodyparts are
        matched to through aliases.
    fps
        Frame rate (DeepLabCut files store none): default 30, or the
        skeleton's.
    units
        Default ``px`` for 2-D, ``au`` for 3-D (DeepLabCut 3-D's calibration
        has no unit).
    individual
        Keep only this track (multi-animal files; ``single`` for the unique
        bodyparts).
    unknown
        ``error`` (default), ``keep`` or ``drop`` for bodyparts the skeleton
        lacks.
    key
        HDF5 only: the pandas key, when the file holds several DataFrames.

    See the module docstring for how columns become tracks and joints.
    """
    path = Path(path)
    reject_options(path, options)
    head = read_head(path)
    if is_hdf5_head(head):
        table = read_h5_table(path, key)
    else:
        if key is not None:
            raise InputError(path, "option key applies to HDF5 files only")
        table = read_csv_table(path)
    return session_from_table(table, path, FORMAT, skeleton=skeleton, fps=fps, units=units, individual=individual,
                              unknown=unknown, extra_coords=False,
                              fmt_hint="; Lightning Pose / EKS files with extra coordinates: --format lightning-pose")
