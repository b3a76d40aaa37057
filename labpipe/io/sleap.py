"""SLEAP: ``.slp`` labels/predictions files and "analysis" HDF5 exports.

Both are HDF5 and both are read here with h5py alone (no SLEAP, no
sleap-io): sleap-io would pull in video, plotting and web dependencies, it
hands coordinates back as float32 (SLEAP stores float64), and its choices
about which instance wins are a library default rather than something this
module documents and tests. Nothing is ever unpickled: the ``.slp`` metadata
is jsonpickle *text*, parsed as plain JSON, and of its ``py/...`` markers
only the integer edge type is interpreted.

Analysis HDF5 (``File > Export Analysis HDF5``, ``sleap-convert --format analysis``)
    Dense arrays. SLEAP writes them transposed for MATLAB, so h5py sees
    ``tracks`` as ``(n_tracks, 2, n_nodes, n_frames)`` (x/y on axis 1),
    ``point_scores`` as ``(n_tracks, n_nodes, n_frames)``,
    ``instance_scores`` as ``(n_tracks, n_frames)`` but -- a quirk SLEAP
    kept -- ``track_occupancy`` as ``(n_frames, n_tracks)``. Files written
    by sleap-io may carry a JSON ``dims`` attribute per dataset naming the
    axes (its ``"standard"`` preset is frames-first); that attribute wins
    when present, and a root attribute ``transpose = False`` selects SLEAP's
    untransposed ``(n_frames, n_nodes, 2, n_tracks)`` layout. The frame axis
    starts at video frame 0 and ends at the last labelled frame. A track is
    *missing* in a frame when ``track_occupancy`` is 0 there: its points are
    NaN whatever the array holds.

``.slp`` labels/predictions
    A ``metadata`` group whose ``json`` attribute holds the skeletons (each
    skeleton's ``nodes`` are indices into the file-wide ``nodes`` list, and
    its ``links`` carry edge type 1 for a bone and 2 for a left/right
    symmetry, which is not a bone), ``tracks_json`` and ``videos_json`` rows,
    and four tables: ``frames`` (video, frame index, a range of
    ``instances`` rows), ``instances`` (type 0 = user-labelled ``Instance``,
    1 = ``PredictedInstance``; track index or -1; ``from_predicted``; a
    range of rows of ``points`` for user instances or ``pred_points`` for
    predicted ones, one row per skeleton node). A point whose ``visible``
    flag is false is missing (NaN) even where coordinates were stored.
    Files of format < 1.1 put the origin at a pixel's top-left corner;
    0.5 px is subtracted so every file uses SLEAP's pixel-centre origin.
    The frame axis is the video's, from frame 0 to the last labelled frame,
    as in SLEAP's analysis export (so both files of one view agree); later
    unlabelled frames are not padded on (provenance's ``video_frames``
    gives the video's length where the file records it). A file labelling
    several videos needs ``video=`` (index or file name).

Which instance becomes a track's position in a frame
    *User beats predicted.* A predicted instance is dropped when a user
    instance in the same frame was made from it (``from_predicted``) or has
    the same track: the user's correction is the better estimate, and the
    prediction it replaced is not a second animal. In a single-instance
    project (at most one user and one predicted instance in any frame) any
    user instance replaces the frame's prediction. Two instances left on
    one track in one frame (a malformed file) keep the user one, else the
    higher-scoring one; the number dropped is recorded in provenance.

Instances without a track (untracked predictions, labelled training frames)
    are not thrown away: in each frame they fill extra tracks after the
    file's named ones, called ``untracked_0``, ``untracked_1``, ... in the
    order user instances first, then predictions by decreasing score. These
    tracks are slots, not identities: ``untracked_0`` in frame 10 and frame
    11 need not be the same animal (for a single-animal file they are, and
    ``untracked_0`` is then the animal). ``untracked="drop"`` leaves them
    out when the file has tracked instances to keep.

Named tracks without any instance in the chosen video are left
out, as SLEAP's own analysis export does; their names are in provenance.

Confidence is SLEAP's own point score: the peak value of the network's
confidence map, *not* a probability, and it may exceed 1 (the
sleap-anipose "mid" view reaches 1.099). It is NaN for user-labelled
points (a person's click has no score; ``extras["user_instance"]`` marks
them) and for missing points (SLEAP writes 0 there). Coordinates are image
pixels. Neither format stores a frame rate: it is ``fps=`` if given, else a
frame rate found in the ``.slp`` video metadata, else the skeleton's
default (30 Hz for a skeleton built from the file), and provenance says
which.
"""

from __future__ import annotations

import json
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Iterator, Sequence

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
from labpipe.io.labpipe_h5 import HDF5_MAGIC
from labpipe.session import FORMAT_NAME, Session, open_hdf5
from labpipe.skeleton import Skeleton

FORMAT = "sleap"
#: ``instance_type`` codes in ``.slp`` files.
USER, PREDICTED = 0, 1
UNTRACKED_POLICIES = ("keep", "drop")
_DEFAULT_FPS = 30.0

# Axis names of the analysis datasets, by layout (see the module docstring).
_MATLAB_DIMS = {
    "tracks": ("track", "xy", "node", "frame"),
    "track_occupancy": ("frame", "track"),
    "point_scores": ("track", "node", "frame"),
    "instance_scores": ("track", "frame"),
}
_UNTRANSPOSED_DIMS = {
    "tracks": ("frame", "node", "xy", "track"),
    "track_occupancy": ("track", "frame"),
    "point_scores": ("frame", "node", "track"),
    "instance_scores": ("frame", "track"),
}
_CANONICAL = {
    "tracks": ("frame", "track", "node", "xy"),
    "track_occupancy": ("frame", "track"),
    "point_scores": ("frame", "track", "node"),
    "instance_scores": ("frame", "track"),
}


# ---------------------------------------------------------------- sniffing
def is_hdf5_head(head: bytes) -> bool:
    """True if ``head`` holds the HDF5 signature where HDF5 looks for it.

    The superblock sits at byte 0, or after a user block at 512, 1024,
    2048, ... bytes; only offsets inside ``head`` can be checked.
    """
    if head.startswith(HDF5_MAGIC):
        return True
    offset = 512
    while offset + len(HDF5_MAGIC) <= len(head):
        if head[offset : offset + len(HDF5_MAGIC)] == HDF5_MAGIC:
            return True
        offset *= 2
    return False


def _is_slp(f: h5py.File) -> bool:
    md = f.get("metadata")
    return (
        isinstance(md, h5py.Group)
        and ("format_id" in md.attrs or "json" in md.attrs)
        and isinstance(f.get("frames"), h5py.Dataset)
        and isinstance(f.get("instances"), h5py.Dataset)
    )


def _is_analysis(f: h5py.File) -> bool:
    # DeepLabCut's multi-animal pandas files also have a top-level "tracks",
    # but as a group (a PyTables table), never a dataset next to these two.
    return (
        isinstance(f.get("tracks"), h5py.Dataset)
        and isinstance(f.get("track_occupancy"), h5py.Dataset)
        and isinstance(f.get("node_names"), h5py.Dataset)
    )


def _sniff_with(head: bytes, path: Path, test: Any) -> bool:
    if not is_hdf5_head(head):
        return False
    try:
        with h5py.File(path, "r") as f:
            return bool(test(f))
    except Exception:  # a sniffer answers, it never raises: unreadable is "not mine"
        return False


def sniff_slp(head: bytes, path: Path) -> bool:
    """A SLEAP ``.slp``: HDF5 with a ``metadata`` group (``format_id``/``json``), ``frames`` and ``instances``."""
    return _sniff_with(head, path, _is_slp)


def sniff_analysis(head: bytes, path: Path) -> bool:
    """A SLEAP analysis export: HDF5 with datasets ``tracks``, ``track_occupancy`` and ``node_names``."""
    return _sniff_with(head, path, _is_analysis)


def sniff(head: bytes, path: Path) -> bool:
    """Either SLEAP layout (``.slp`` or analysis HDF5), judged by content, not name."""
    return _sniff_with(head, path, lambda f: _is_slp(f) or _is_analysis(f))


def describe_hdf5(f: h5py.File) -> str:
    """What an HDF5 file looks like, for errors when it is not what was asked for."""
    attrs = f.attrs
    keys = list(f.keys())
    if attrs.get("format") == FORMAT_NAME:
        return "a labpipe session file (use --format labpipe)"
    if _attr_str(attrs.get("neurodata_type")) == "NWBFile" or "nwb_version" in attrs:
        return "an NWB file"
    if _is_slp(f):
        return "a SLEAP .slp labels file"
    if _is_analysis(f):
        return "a SLEAP analysis HDF5 export"
    pandas = [k for k in keys if isinstance(f[k], h5py.Group) and "pandas_type" in f[k].attrs]
    if pandas:
        return f"a pandas HDF5 table (key {pandas[0]!r}), as DeepLabCut writes its poses"
    tracks = f.get("tracks")
    if isinstance(tracks, h5py.Dataset) and tracks.ndim == 4 and tracks.shape[-1] == 3 and len(keys) == 1:
        return (f"a sleap-anipose/aniposelib triangulation (only 'tracks' {tracks.shape} = frames, tracks, "
                "nodes, xyz; no node names are stored)")
    if not keys:
        return "an empty HDF5 file"
    shown = []
    for k in keys[:8]:
        obj = f.get(k)
        shown.append(f"{k} {obj.shape}" if isinstance(obj, h5py.Dataset) else f"{k}/")
    return "an HDF5 file holding " + ", ".join(shown) + (", ..." if len(keys) > 8 else "")


# ------------------------------------------------------------------ reading
def read(
    path: Path,
    *,
    skeleton: Skeleton | str | Path | None = None,
    fps: float | None = None,
    units: str | None = None,
    individual: str | None = None,
    unknown: str | None = None,
    **options: Any,
) -> Session:
    """Read a SLEAP ``.slp`` or analysis HDF5 file (told apart by content).

    Parameters
    ----------
    path
        The file.
    skeleton
        ``None``: a skeleton of the file's own nodes, bones from its edges
        (a spanning tree; see :func:`labpipe.io.common.skeleton_from_names`).
        Otherwise a skeleton name/path/object whose joint names and aliases
        the node names are matched to.
    fps
        Frame rate in Hz; SLEAP files store none (see the module docstring).
    units
        Coordinate units to record; default ``"px"`` (SLEAP works in pixels).
    individual
        Keep only this track (a track name, or ``untracked_<k>``).
    unknown
        With ``skeleton``: what to do with nodes it does not know
        (``"error"``, ``"keep"``, ``"drop"``); without one every node is a joint.
    **options
        ``.slp`` only: ``video`` (index or file name of the video to read
        when the file labels several) and ``untracked`` (``"keep"``, the
        default, or ``"drop"``).

    Returns
    -------
    Session
        ``(T, I, J, 2)`` pixel keypoints, ``T`` = last labelled frame + 1 (the
        frame axis is the video's, from frame 0), NaN where nothing was
        labelled or predicted; confidence = SLEAP point scores (may exceed
        1); ``extras["instance_score"]`` ``(T, I)`` and, for ``.slp``,
        ``extras["user_instance"]`` ``(T, I)`` (1 where a person labelled
        the instance).
    """
    path = Path(path)
    with open_hdf5(path) as f, corrupt_hdf5_as_input_error(path):
        if _is_slp(f):
            return _read_slp(f, path, skeleton, fps, units, individual, unknown, options)
        if _is_analysis(f):
            reject_options(path, options)
            return _read_analysis(f, path, skeleton, fps, units, individual, unknown)
        raise InputError(path, f"not a SLEAP file: it looks like {describe_hdf5(f)}")


def read_slp(path: Path, **kwargs: Any) -> Session:
    """Read a ``.slp`` file; refuses anything else (see :func:`read`)."""
    path = Path(path)
    with open_hdf5(path) as f:
        if not _is_slp(f):
            raise InputError(path, f"not a SLEAP .slp file (no metadata/frames/instances): it looks like {describe_hdf5(f)}")
    return read(path, **kwargs)


def read_analysis(path: Path, **kwargs: Any) -> Session:
    """Read a SLEAP analysis HDF5 export; refuses anything else (see :func:`read`)."""
    path = Path(path)
    with open_hdf5(path) as f:
        if not _is_analysis(f):
            raise InputError(path, f"not a SLEAP analysis HDF5 (no tracks/track_occupancy/node_names): it looks like {describe_hdf5(f)}")
    return read(path, **kwargs)


@contextmanager
def corrupt_hdf5_as_input_error(path: Path) -> Iterator[None]:
    """Turn the errors h5py raises for damaged files into one InputError naming the file.

    A truncated file fails at open; a damaged one (bad object headers,
    B-trees, heaps) fails wherever HDF5 first walks into the damage, as a
    KeyError, RuntimeError, OSError or decoding error.
    """
    try:
        yield
    except (KeyError, RuntimeError, OSError, UnicodeDecodeError) as exc:
        raise InputError(path, f"HDF5 content is damaged or unreadable ({type(exc).__name__}: {first_line(exc)})") from None


# --------------------------------------------------------- analysis HDF5
def _read_analysis(
    f: h5py.File, path: Path, skeleton: Any, fps: float | None, units: str | None,
    individual: str | None, unknown: str | None,
) -> Session:
    names = _strings(_dataset(f, "node_names", path))
    if not names:
        raise InputError(path, "no nodes", "dataset /node_names")
    track_names = _strings(_dataset(f, "track_names", path)) if "track_names" in f else []
    transposed = bool(f.attrs.get("transpose", True))
    layout = _MATLAB_DIMS if transposed else _UNTRANSPOSED_DIMS

    tracks = _canonical(f, "tracks", path, layout)  # (T, I, J, D)
    t, i, j, d = tracks.shape
    if j != len(names) or d not in (2, 3):
        raise InputError(
            path,
            f"tracks are {f['tracks'].shape}; with {len(names)} nodes expected "
            f"{_shape_for(layout['tracks'], t, i, len(names))} (axes {', '.join(layout['tracks'])})",
            "dataset /tracks",
        )
    if track_names and len(track_names) != i:
        raise InputError(path, f"{len(track_names)} track names for {i} tracks in /tracks", "dataset /track_names")
    if t == 0 or i == 0:
        raise InputError(path, f"no frames or no tracks (tracks are {f['tracks'].shape})", "dataset /tracks")

    occupancy = _canonical(f, "track_occupancy", path, layout, expect=(t, i)) != 0
    keypoints = np.asarray(tracks, dtype=np.float64)
    keypoints[~occupancy] = np.nan
    missing = np.isnan(keypoints).any(axis=-1)
    keypoints[missing] = np.nan

    confidence = np.full((t, i, j), np.nan, dtype=np.float32)
    if "point_scores" in f:
        confidence[:] = _canonical(f, "point_scores", path, layout, expect=(t, i, j))
        confidence[missing] = np.nan
    extras: dict[str, NDArray[Any]] = {}
    if "instance_scores" in f:
        score = _canonical(f, "instance_scores", path, layout, expect=(t, i)).astype(np.float32)
        score[~occupancy] = np.nan
        extras["instance_score"] = score

    edges = _analysis_edges(f, names, path)
    individuals = track_names or [f"untracked_{k}" for k in range(i)]
    params = {
        "source_software": "SLEAP",
        "sleap_file": "analysis",
        "labels_path": _scalar_str(f, "labels_path"),
        "video_path": _scalar_str(f, "video_path"),
        "layout": "dims attribute" if "dims" in f["tracks"].attrs else ("matlab (transposed)" if transposed else "untransposed"),
    }
    return assemble_session(
        path, FORMAT, names=names, edges=edges, skeleton_name=_attr_str(f.attrs.get("skeleton_name")) or "sleap",
        keypoints=keypoints,
        confidence=confidence, individuals=individuals, extras=extras, skeleton=skeleton, fps=fps,
        file_fps=None, units=units, file_units="px", individual=individual, unknown=unknown, params=params,
    )


def _canonical(
    f: h5py.File, name: str, path: Path, layout: dict[str, tuple[str, ...]], expect: tuple[int, ...] | None = None
) -> NDArray[Any]:
    """Dataset ``name`` with its axes in :data:`_CANONICAL` order."""
    ds = f[name]
    arr = _dataset(f, name, path)
    dims = _dims_attr(ds, path, name) or layout[name]
    want = _CANONICAL[name]
    if sorted(dims) != sorted(want) or arr.ndim != len(want):
        raise InputError(path, f"shape {arr.shape} with axes {dims} cannot be read as ({', '.join(want)})", f"dataset /{name}")
    out = np.transpose(arr, [dims.index(a) for a in want])
    if expect is not None and out.shape != expect:
        if out.ndim == 2 and out.T.shape == expect and "dims" not in ds.attrs:
            return out.T  # track_occupancy the other way round: the axes are unambiguous by size
        raise InputError(path, f"shape {arr.shape} does not match /tracks (expected {expect} as ({', '.join(want)}))",
                         f"dataset /{name}")
    return out


def _dims_attr(ds: h5py.Dataset, path: Path, name: str) -> tuple[str, ...] | None:
    raw = ds.attrs.get("dims")
    if raw is None:
        return None
    try:
        if isinstance(raw, (bytes, str, np.bytes_)):
            dims = json.loads(_attr_str(raw))
        else:
            dims = [_attr_str(x) for x in np.asarray(raw).ravel()]
        return tuple(str(x) for x in dims)
    except (ValueError, TypeError):
        raise InputError(path, f"attribute 'dims' is not a list of axis names: {raw!r}", f"dataset /{name}") from None


def _shape_for(dims: tuple[str, ...], t: int, i: int, j: int) -> tuple[Any, ...]:
    size = {"frame": t, "track": i, "node": j, "xy": "2|3"}
    return tuple(size[a] for a in dims)


def _analysis_edges(f: h5py.File, names: list[str], path: Path) -> list[tuple[int, int]]:
    if "edge_inds" in f:
        inds = np.asarray(_dataset(f, "edge_inds", path))
        if inds.size == 0:
            return []
        if inds.ndim != 2 or inds.shape[1] != 2:
            raise InputError(path, f"expected (n_edges, 2) node indices, got shape {inds.shape}", "dataset /edge_inds")
        if inds.min() < 0 or inds.max() >= len(names):
            raise InputError(path, f"edge node indices must be 0..{len(names) - 1}", "dataset /edge_inds")
        return [(int(a), int(b)) for a, b in inds]
    if "edge_names" in f:
        pairs = np.asarray(_dataset(f, "edge_names", path))
        index = {n: k for k, n in enumerate(names)}
        return [(index[_attr_str(a)], index[_attr_str(b)]) for a, b in pairs.reshape(-1, 2)
                if _attr_str(a) in index and _attr_str(b) in index]
    return []


# ------------------------------------------------------------------- .slp
def _read_slp(
    f: h5py.File, path: Path, skeleton: Any, fps: float | None, units: str | None,
    individual: str | None, unknown: str | None, options: dict[str, Any],
) -> Session:
    options = dict(options)
    video_opt = options.pop("video", None)
    untracked = options.pop("untracked", None) or "keep"
    reject_options(path, options)
    if untracked not in UNTRACKED_POLICIES:
        raise InputError(path, f"untracked must be one of {', '.join(UNTRACKED_POLICIES)}, not {untracked!r}")

    md_group = f["metadata"]
    format_id = float(md_group.attrs.get("format_id", 1.0))
    md = _slp_metadata(f, path)
    skeletons = _slp_skeletons(md, path)
    track_list = _slp_tracks(f, md, path)
    videos = _slp_videos(f, md, path)

    frames = _table(f, "frames", path, ("video", "frame_idx", "instance_id_start", "instance_id_end"))
    inst = _table(f, "instances", path, ("instance_type", "skeleton", "track", "point_id_start", "point_id_end"))
    n_inst = len(inst)

    # Which frames-table row owns each instances row (frames hold row ranges).
    start = frames["instance_id_start"].astype(np.int64)
    end = frames["instance_id_end"].astype(np.int64)
    lengths = end - start
    if np.any(lengths < 0) or np.any(start < 0) or np.any(end > n_inst):
        raise InputError(path, f"instance ranges outside the {n_inst} rows of /instances", "dataset /frames")
    owner = np.full(n_inst, -1, dtype=np.int64)
    if lengths.sum():
        offsets = np.arange(lengths.sum()) - np.repeat(np.cumsum(lengths) - lengths, lengths)
        owner[np.repeat(start, lengths) + offsets] = np.repeat(np.arange(len(frames)), lengths)

    frame_video = frames["video"].astype(np.int64)
    video = _choose_video(path, video_opt, frame_video[owner[owner >= 0]], videos)
    in_video = frame_video == video
    if not in_video.any():
        raise InputError(path, f"no labelled frames for video {video}", "dataset /frames")
    n_frames = int(frames["frame_idx"][in_video].max()) + 1

    sel = np.flatnonzero(owner >= 0)
    sel = sel[frame_video[owner[sel]] == video]
    if sel.size == 0:
        raise InputError(path, f"no instances in video {video} ({_video_label(videos, video)})", "dataset /instances")
    skel_ids = np.unique(inst["skeleton"][sel].astype(np.int64))
    if skel_ids.size != 1 or not 0 <= skel_ids[0] < len(skeletons):
        raise InputError(path, f"instances use skeletons {skel_ids.tolist()} of {len(skeletons)}; labpipe reads one skeleton per file",
                         "dataset /instances")
    sk_name, names, edges = skeletons[int(skel_ids[0])]
    n_nodes = len(names)

    itype = inst["instance_type"][sel].astype(np.int64)
    bad_type = ~np.isin(itype, (USER, PREDICTED))
    if bad_type.any():
        raise InputError(path, f"unknown instance_type {int(itype[bad_type][0])} (expected 0 = user, 1 = predicted)",
                         "dataset /instances")
    track = inst["track"][sel].astype(np.int64)
    if track.size and track.max() >= len(track_list):
        raise InputError(path, f"instance on track {int(track.max())} but the file lists {len(track_list)} tracks",
                         "dataset /instances")
    fidx = frames["frame_idx"][owner[sel]].astype(np.int64)
    columns = inst.dtype.names or ()
    iid = inst["instance_id"][sel].astype(np.int64) if "instance_id" in columns else sel.astype(np.int64)
    from_pred = inst["from_predicted"][sel].astype(np.int64) if "from_predicted" in columns else np.full(sel.size, -1)
    score = inst["score"][sel].astype(np.float64) if "score" in columns else np.full(sel.size, np.nan)
    is_user = itype == USER
    is_pred = ~is_user

    # ---- user beats predicted (module docstring)
    linked = is_pred & np.isin(iid, from_pred[is_user & (from_pred >= 0)])
    key = fidx * (len(track_list) + 1) + track
    same_track = is_pred & (track >= 0) & np.isin(key, key[is_user & (track >= 0)])
    single = max(_max_per_frame(fidx[is_user]), _max_per_frame(fidx[is_pred])) <= 1
    single_sup = is_pred & np.isin(fidx, fidx[is_user]) if single else np.zeros(sel.size, bool)
    superseded = linked | same_track | single_sup
    keep = ~superseded
    rank_score = np.where(np.isfinite(score), score, -np.inf)

    # ---- tracked: one instance per (frame, track)
    tr = np.flatnonzero(keep & (track >= 0))
    order = tr[np.lexsort((tr, -rank_score[tr], is_pred[tr], key[tr]))]
    _, first = np.unique(key[order], return_index=True)
    tracked = order[first]
    duplicates = int(tr.size - tracked.size)

    # ---- untracked: slots by order within the frame
    un = np.flatnonzero(keep & (track < 0))
    dropped_untracked = 0
    if untracked == "drop" and un.size:
        if tracked.size == 0:
            raise InputError(path, "every instance is untracked; untracked='drop' would leave nothing (use 'keep')")
        dropped_untracked, un = int(un.size), un[:0]
    un = un[np.lexsort((un, -rank_score[un], is_pred[un], fidx[un]))]
    if un.size:
        _, first_of_frame, counts = np.unique(fidx[un], return_index=True, return_counts=True)
        slot_rank = np.arange(un.size) - np.repeat(first_of_frame, counts)
    else:
        slot_rank = np.zeros(0, dtype=np.int64)

    used_tracks = np.unique(track[tracked])
    n_slots = int(slot_rank.max()) + 1 if slot_rank.size else 0
    individuals = [track_list[k] for k in used_tracks] + [f"untracked_{r}" for r in range(n_slots)]
    rows = np.concatenate([tracked, un])
    slot = np.concatenate([np.searchsorted(used_tracks, track[tracked]), used_tracks.size + slot_rank]).astype(np.int64)
    empty_tracks = [nm for k, nm in enumerate(track_list) if k not in set(used_tracks.tolist())]

    # ---- gather points (vectorised: one fancy index per table)
    pid0 = inst["point_id_start"][sel].astype(np.int64)
    pid1 = inst["point_id_end"][sel].astype(np.int64)
    wrong = rows[(pid1[rows] - pid0[rows]) != n_nodes]
    if wrong.size:
        k = wrong[0]
        raise InputError(path, f"instance row {int(sel[k])} has {int(pid1[k] - pid0[k])} points but skeleton "
                         f"{sk_name!r} has {n_nodes} nodes", "dataset /instances")
    xy = np.full((rows.size, n_nodes, 2), np.nan)
    pscore = np.full((rows.size, n_nodes), np.nan)
    for kind, table_name in ((USER, "points"), (PREDICTED, "pred_points")):
        mine = np.flatnonzero(itype[rows] == kind)
        if not mine.size:
            continue
        table = _table(f, table_name, path, ("x", "y"))
        fields = table.dtype.names or ()
        idx = pid0[rows[mine]][:, None] + np.arange(n_nodes)[None, :]
        if idx.max() >= len(table):
            raise InputError(path, f"point rows up to {int(idx.max())} but the table has {len(table)}", f"dataset /{table_name}")
        pts = table[idx]
        xy[mine, :, 0] = pts["x"]
        xy[mine, :, 1] = pts["y"]
        if "visible" in fields:
            xy[mine] = np.where(pts["visible"][..., None], xy[mine], np.nan)
        if kind == PREDICTED and "score" in fields:
            pscore[mine] = pts["score"]
    if format_id < 1.1:
        xy -= 0.5  # legacy origin: top-left corner of the pixel -> its centre
    missing = ~np.isfinite(xy).all(axis=-1)
    xy[missing] = np.nan
    pscore[missing] = np.nan

    n_ind = len(individuals)
    keypoints = np.full((n_frames, n_ind, n_nodes, 2), np.nan)
    confidence = np.full((n_frames, n_ind, n_nodes), np.nan, dtype=np.float32)
    inst_score = np.full((n_frames, n_ind), np.nan, dtype=np.float32)
    user_flag = np.zeros((n_frames, n_ind), dtype=np.uint8)
    fr = fidx[rows]
    keypoints[fr, slot] = xy
    confidence[fr, slot] = pscore
    inst_score[fr, slot] = np.where(is_pred[rows], score[rows], np.nan)
    user_flag[fr, slot] = is_user[rows]

    vmeta = videos[video] if 0 <= video < len(videos) else {}
    params = {
        "source_software": "SLEAP",
        "sleap_file": "slp",
        "sleap_format_id": format_id,
        "video": video,
        "video_path": vmeta.get("filename", ""),
        "video_frames": vmeta.get("frames"),
        "sleap_skeleton": sk_name,
        "instances_user": int(is_user.sum()),
        "instances_predicted": int(is_pred.sum()),
        "predicted_superseded_by_user": int(superseded.sum()),
        "duplicate_instances_dropped": duplicates,
        "untracked_instances": int(un.size),
        "untracked_dropped": dropped_untracked,
        "empty_tracks": empty_tracks,
    }
    return assemble_session(
        path, FORMAT, names=names, edges=edges, skeleton_name=sk_name or "sleap", keypoints=keypoints,
        confidence=confidence, individuals=individuals,
        extras={"instance_score": inst_score, "user_instance": user_flag}, skeleton=skeleton, fps=fps,
        file_fps=vmeta.get("fps"), units=units, file_units="px", individual=individual, unknown=unknown, params=params,
    )


def _max_per_frame(fidx: NDArray[np.int64]) -> int:
    return int(np.unique(fidx, return_counts=True)[1].max()) if fidx.size else 0


def _slp_metadata(f: h5py.File, path: Path) -> dict[str, Any]:
    raw = f["metadata"].attrs.get("json")
    if raw is None:
        raise InputError(path, "no 'json' attribute: the skeleton and node names are missing", "group /metadata")
    try:
        text = raw.tobytes().decode() if isinstance(raw, np.ndarray) else _attr_str(raw)
        md = json.loads(text)
    except (ValueError, UnicodeDecodeError) as exc:
        raise InputError(path, f"attribute 'json' is not valid JSON ({exc})", "group /metadata") from None
    if not isinstance(md, dict) or "nodes" not in md or "skeletons" not in md:
        raise InputError(path, "metadata JSON has no 'nodes'/'skeletons'", "group /metadata")
    return md


def _slp_skeletons(md: dict[str, Any], path: Path) -> list[tuple[str, list[str], list[tuple[int, int]]]]:
    """``(name, node names, bone edges)`` per skeleton, node order as in the instances' points."""
    where = "group /metadata (attribute json)"
    try:
        all_nodes = [str(n["name"]) for n in md["nodes"]]
        out = []
        for k, skel in enumerate(md["skeletons"]):
            graph = skel.get("nx_graph", skel)  # SLEAP >= 1.3.2 wraps the networkx graph
            ids = [n["id"] for n in graph["nodes"]]
            if not all(isinstance(i, int) and 0 <= i < len(all_nodes) for i in ids):
                raise InputError(path, f"skeleton {k}: node ids {ids[:5]} are not indices into the node list "
                                 "(a pre-1.0 SLEAP encoding labpipe does not read)", where)
            local = {g: n for n, g in enumerate(ids)}
            # jsonpickle: the first link of each edge type spells it out ("py/reduce", whose tuple holds
            # 1 = bone, 2 = symmetry); later ones refer back to it by "py/id", numbered 1, 2, ... in order.
            by_id: dict[int, int] = {}
            edges: list[tuple[int, int]] = []
            for link in graph.get("links", []):
                kind = link.get("type", {})
                if "py/reduce" in kind:
                    edge_type = int(kind["py/reduce"][1]["py/tuple"][0])
                    by_id[len(by_id) + 1] = edge_type
                elif "py/id" in kind:
                    edge_type = by_id.get(int(kind["py/id"]), int(kind["py/id"]))
                else:
                    edge_type = int(kind) if isinstance(kind, int) else 1
                s, t = link["source"], link["target"]
                if edge_type == 1 and s in local and t in local:
                    edges.append((local[s], local[t]))
            name = str(graph.get("graph", {}).get("name", f"skeleton_{k}"))
            out.append((name, [all_nodes[i] for i in ids], edges))
    except (KeyError, TypeError, IndexError, ValueError) as exc:
        raise InputError(path, f"skeleton metadata not understood ({type(exc).__name__}: {exc})", where) from None
    if not out:
        raise InputError(path, "the file defines no skeleton", where)
    return out


def _slp_tracks(f: h5py.File, md: dict[str, Any], path: Path) -> list[str]:
    if "tracks_json" in f:
        rows = [json.loads(_attr_str(r)) for r in np.asarray(_dataset(f, "tracks_json", path)).ravel()]
    else:
        rows = md.get("tracks", [])
    names = []
    for k, r in enumerate(rows):
        if isinstance(r, list) and len(r) >= 2:
            names.append(str(r[1]))
        elif isinstance(r, dict) and "name" in r:
            names.append(str(r["name"]))
        else:
            names.append(f"track_{k}")
    return names


def _slp_videos(f: h5py.File, md: dict[str, Any], path: Path) -> list[dict[str, Any]]:
    if "videos_json" in f:
        rows = [json.loads(_attr_str(r)) for r in np.asarray(_dataset(f, "videos_json", path)).ravel()]
    else:
        rows = md.get("videos", [])
    out = []
    for r in rows:
        r = r if isinstance(r, dict) else {}
        backend: dict[str, Any] = r["backend"] if isinstance(r.get("backend"), dict) else {}
        entry: dict[str, Any] = {"filename": str(backend.get("filename") or r.get("filename") or "")}
        shape = backend.get("shape")
        if isinstance(shape, list) and shape and isinstance(shape[0], int):
            entry["frames"] = shape[0]
        rate = backend.get("fps", r.get("fps"))
        if isinstance(rate, (int, float)) and not isinstance(rate, bool) and np.isfinite(rate) and rate > 0:
            entry["fps"] = float(rate)
        out.append(entry)
    return out


def _video_label(videos: list[dict[str, Any]], k: int) -> str:
    return videos[k]["filename"] if 0 <= k < len(videos) and videos[k]["filename"] else f"video {k}"


def _choose_video(path: Path, wanted: Any, used: NDArray[np.int64], videos: list[dict[str, Any]]) -> int:
    present = sorted(set(int(v) for v in np.unique(used)))
    listing = "; ".join(f"{k}: {_video_label(videos, k)}" for k in present)
    if wanted is None:
        if not present:
            raise InputError(path, "the file holds no labelled instances", "dataset /instances")
        if len(present) > 1:
            raise InputError(path, f"labels {len(present)} videos ({listing}); choose one with video=<index>")
        return present[0]
    if isinstance(wanted, str) and not wanted.strip().lstrip("-").isdigit():
        hits = [k for k in present if Path(videos[k]["filename"].replace("\\", "/")).name == wanted
                or videos[k]["filename"] == wanted] if videos else []
        if len(hits) != 1:
            raise InputError(path, f"no single video named {wanted!r}; videos with labels: {listing}")
        return hits[0]
    k = int(wanted)
    if k not in present:
        raise InputError(path, f"video {k} has no labelled instances; videos with labels: {listing}")
    return k


# ------------------------------------------------------- shared assembly
def assemble_session(
    path: Path,
    fmt: str,
    *,
    names: Sequence[str],
    edges: Sequence[tuple[int, int]] | None,
    skeleton_name: str,
    keypoints: NDArray[np.float64],
    confidence: NDArray[np.float32],
    individuals: Sequence[str],
    extras: dict[str, NDArray[Any]],
    skeleton: Skeleton | str | Path | None,
    fps: float | None,
    file_fps: float | None,
    units: str | None,
    file_units: str,
    individual: str | None,
    unknown: str | None,
    params: dict[str, Any],
    timestamps: NDArray[np.float64] | None = None,
) -> Session:
    """A Session from a pose file's bodypart-ordered arrays: one track, skeleton, provenance.

    Parameters
    ----------
    names, edges
        The file's bodyparts (order of axis 2 of ``keypoints``) and its
        edges as index pairs into ``names``.
    keypoints, confidence
        ``(T, I, J, D)`` and ``(T, I, J)``, NaN for missing.
    individuals
        One name per track along axis 1.
    extras
        Arrays with frames on axis 0 and, where per track, tracks on axis 1.
    skeleton, unknown
        As for a reader: ``None`` builds a skeleton of ``names`` (``unknown``
        then has nothing to act on); otherwise bodyparts are mapped through
        the skeleton's aliases by :func:`labpipe.io.common.map_bodyparts`.
    fps, file_fps
        The user's frame rate wins, then the file's, then the skeleton's
        default; provenance's ``fps_source`` says which was used.
    units, file_units
        The user's label wins over the file's.
    individual
        Keep only this track; an unknown name is an error listing the tracks.
    params
        Reader-specific provenance for the ingest entry.
    """
    if unknown is not None and unknown not in UNKNOWN_POLICIES:
        raise InputError(path, f"unknown-bodypart policy must be one of {', '.join(UNKNOWN_POLICIES)}, not {unknown!r}")
    individuals = list(individuals)
    if individual is not None:
        if individual not in individuals:
            raise InputError(path, f"no individual {individual!r}; this file has: {', '.join(individuals) or 'none'}")
        k = individuals.index(individual)
        n_ind = len(individuals)
        keypoints, confidence = keypoints[:, k : k + 1], confidence[:, k : k + 1]
        extras = {key: v[:, k : k + 1] if v.ndim > 1 and v.shape[1] == n_ind else v for key, v in extras.items()}
        individuals = [individual]
    report: dict[str, Any] | None = None
    units = units or file_units
    if skeleton is None:
        rate = float(fps or file_fps or _DEFAULT_FPS)
        sk = skeleton_from_names(list(names), list(edges or []), name=skeleton_name, units=units, fps=rate,
                                 source=str(path))
    else:
        base = resolve_skeleton(skeleton, None, path)
        targets, sk, report = map_bodyparts(list(names), base, unknown, path)
        src = np.array([k for k, tg in enumerate(targets) if tg is not None], dtype=np.int64)
        dst = np.array([tg for tg in targets if tg is not None], dtype=np.int64)
        t, i, _, d = keypoints.shape
        kp = np.full((t, i, sk.n_joints, d), np.nan)
        cf = np.full((t, i, sk.n_joints), np.nan, dtype=np.float32)
        kp[:, :, dst] = keypoints[:, :, src]
        cf[:, :, dst] = confidence[:, :, src]
        keypoints, confidence = kp, cf
        rate = float(fps or file_fps or sk.fps)
    fps_source = "given" if fps else ("file" if file_fps else f"default ({'skeleton ' + sk.name if skeleton is not None else 'the file stores none'})")
    entry = ingest_entry(
        path, fmt, skeleton=sk.name, fps=rate, fps_source=fps_source, units=units,
        individuals=individuals, bodyparts=list(names), **params,
    )
    if report is not None:
        entry["bodypart_mapping"] = report
    return Session(
        keypoints=keypoints,
        skeleton=sk,
        fps=rate,
        units=units,
        confidence=confidence,
        timestamps=timestamps,
        individuals=tuple(individuals),
        provenance=[entry],
        extras=extras,
    )


# ----------------------------------------------------------- small helpers
def _dataset(f: h5py.File, name: str, path: Path) -> NDArray[Any]:
    if name not in f:
        raise InputError(path, "required dataset is missing", f"dataset /{name}")
    obj = f[name]
    if not isinstance(obj, h5py.Dataset):
        raise InputError(path, "expected a dataset, found a group", f"dataset /{name}")
    try:
        return obj[()]
    except (OSError, ValueError, TypeError, KeyError) as exc:
        raise InputError(path, f"cannot read dataset (truncated file?): {first_line(exc)}", f"dataset /{name}") from None


def _table(f: h5py.File, name: str, path: Path, fields: tuple[str, ...]) -> NDArray[Any]:
    arr = np.asarray(_dataset(f, name, path))
    have = arr.dtype.names or ()
    lacking = [c for c in fields if c not in have]
    if lacking:
        raise InputError(path, f"table lacks column(s) {', '.join(lacking)} (has {', '.join(have) or 'no columns'})",
                         f"dataset /{name}")
    return arr.ravel()


def _strings(arr: Any) -> list[str]:
    return [_attr_str(x) for x in np.asarray(arr).ravel()]


def _attr_str(x: Any) -> str:
    if isinstance(x, (bytes, np.bytes_)):
        return bytes(x).decode("utf-8", errors="replace")
    if x is None:
        return ""
    return str(x)


def _scalar_str(f: h5py.File, name: str) -> str:
    try:
        return _attr_str(f[name][()]) if name in f else ""
    except (OSError, ValueError, TypeError):
        return ""


