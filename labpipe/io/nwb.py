"""NWB files with ndx-pose pose estimates: reading them, and writing sessions as them.

Reading uses h5py alone, so it works without pynwb and whatever ndx-pose
version wrote the file: the layouts of ndx-pose 0.1 to 0.4 differ in where
the skeleton lives, not in the series.

Layout read
    Every group whose ``neurodata_type`` is ``PoseEstimation`` (usually
    ``/processing/behavior/<name>``) is one track; its name is the
    individual's name (sleap-io's ``track=<name>`` prefix is taken off; the
    path inside ``/processing`` is used when two containers share a name;
    the per-camera containers inside an ndx-pose 0.4
    ``MultiCameraPoseEstimation`` are read as tracks too, so choose one with
    ``individual=``).
    Its ``PoseEstimationSeries`` children are the bodyparts, one per node:
    ``data`` ``(T, 2|3)`` multiplied by the ``conversion`` attribute plus
    ``offset`` (NWB's rule for values in ``unit``), ``confidence`` ``(T,)``
    where present, and either ``timestamps`` (possibly a link to another
    series' timestamps) or ``starting_time`` with a ``rate`` attribute.
    Node order and edges come from the container's ``Skeleton`` (ndx-pose
    0.2 and later: a linked ``Skeleton`` group with ``nodes`` and ``edges``)
    or from the container's own ``nodes``/``edges`` datasets (0.1); series
    that the skeleton does not list follow, in name order.

Time
    Series may be sparse (sleap-io writes only the frames where a node was
    found), so the frame axis is the sorted union of every series' times;
    a bodypart is NaN at the times it lacks. Session timestamps count from
    the first of them; the NWB time of that first frame (seconds after
    ``timestamps_reference_time``) is kept in provenance as
    ``nwb_first_time_s``. The frame rate is the series' ``rate`` where they
    give one, else 1 / median frame interval.

Units
    ``pixels`` is ``px``; ``mm``/``cm``/``m`` and their spelled-out names
    map to themselves; any other unit is ``au`` with the original in
    provenance.

Confidence
    is copied as the file has it. ndx-pose documents it as scaled 0-1, but
    writers store their tool's own score (a SLEAP score may exceed 1); the
    series' ``definition`` attribute, when present, is in provenance.

Writing (:func:`write_nwb`) needs pynwb and ndx-pose >= 0.2 (``pip install
pynwb ndx-pose``); without them this module still imports and reading still
works, and only writing raises :class:`~labpipe.errors.InputError` saying
what to install.
"""

from __future__ import annotations

import datetime as _dt
import json
import uuid
import warnings
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from labpipe import __version__
from labpipe.errors import InputError, first_line
from labpipe.io.common import reject_options
from labpipe.io.sleap import (
    _attr_str,
    assemble_session,
    corrupt_hdf5_as_input_error,
    describe_hdf5,
    is_hdf5_head,
)
from labpipe.session import Session, atomic_write, open_hdf5
from labpipe.skeleton import Skeleton

FORMAT = "nwb"
_UNITS = {
    "pixels": "px", "pixel": "px", "px": "px",
    "mm": "mm", "millimeter": "mm", "millimeters": "mm", "millimetre": "mm", "millimetres": "mm",
    "cm": "cm", "centimeter": "cm", "centimeters": "cm", "centimetre": "cm", "centimetres": "cm",
    "m": "m", "meter": "m", "meters": "m", "metre": "m", "metres": "m",
    "au": "au", "a.u.": "au", "arbitrary": "au", "arbitrary units": "au",
}
_NWB_UNITS = {"px": "pixels", "mm": "mm", "cm": "cm", "m": "m", "au": "a.u."}
_INSTALL = "pip install pynwb ndx-pose"


# ---------------------------------------------------------------- sniffing
def _is_nwb(f: h5py.File) -> bool:
    return _attr_str(f.attrs.get("neurodata_type")) == "NWBFile" or "nwb_version" in f.attrs


def sniff(head: bytes, path: Path) -> bool:
    """An NWB file: HDF5 whose root says ``neurodata_type = NWBFile`` (or has ``nwb_version``).

    Any NWB file is claimed, with or without ndx-pose data, so that one
    without pose estimates gets an error saying so rather than "unknown
    format".
    """
    if not is_hdf5_head(head):
        return False
    try:
        with h5py.File(path, "r") as f:
            return _is_nwb(f)
    except Exception:  # unreadable is "not mine"; the registry explains truncated HDF5
        return False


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
    """Read the ndx-pose ``PoseEstimation`` containers of an NWB file.

    Parameters
    ----------
    path
        The ``.nwb`` file (HDF5 backend).
    skeleton
        ``None``: the file's own nodes and edges. Otherwise a skeleton the
        node names are matched to through its aliases.
    fps
        Nominal frame rate; default from the file (see the module docstring).
        The timestamps are always the file's.
    units
        Override the unit label; default from the series' ``unit``.
    individual
        Keep only this container (see the module docstring for names).
    unknown
        With ``skeleton``: ``"error"``, ``"keep"`` or ``"drop"`` for nodes it
        does not know.

    Returns
    -------
    Session
        ``(T, I, J, D)``, one track per ``PoseEstimation``, NaN where a
        series has no sample.
    """
    path = Path(path)
    reject_options(path, options)
    with open_hdf5(path) as f, corrupt_hdf5_as_input_error(path):
        if not _is_nwb(f):
            raise InputError(path, f"not an NWB file (no NWBFile at the root): it looks like {describe_hdf5(f)}")
        containers = _find_typed(f, "PoseEstimation")
        if not containers:
            raise InputError(path, f"an NWB file without ndx-pose PoseEstimation data; it holds {_nwb_contents(f)}")
        names = _container_names(containers)
        if individual is not None:
            if individual not in names:
                raise InputError(path, f"no individual {individual!r}; this file has: {', '.join(names)}")
            keep = [names.index(individual)]
            containers, names = [containers[k] for k in keep], [individual]
        tracks = [_read_container(f[c], path) for c in containers]
        return _combine(path, f, containers, names, tracks, skeleton, fps, units, unknown)


def _find_typed(f: h5py.File, neurodata_type: str) -> list[str]:
    """Paths of groups of this ndx type (hard links only: a soft-linked copy is not a second one)."""
    found: list[str] = []

    def visit(name: str, obj: Any) -> None:
        if isinstance(obj, h5py.Group) and _attr_str(obj.attrs.get("neurodata_type")) == neurodata_type:
            found.append("/" + name)

    f.visititems(visit)
    return sorted(found)


def _container_names(paths: list[str]) -> list[str]:
    base = [p.rsplit("/", 1)[-1] for p in paths]
    base = [b[len("track="):] if b.startswith("track=") and len(b) > len("track=") else b for b in base]
    if len(set(base)) == len(base):
        return base
    return [p[len("/processing/"):] if p.startswith("/processing/") else p.lstrip("/") for p in paths]


def _nwb_contents(f: h5py.File) -> str:
    shown = []
    for top in ("acquisition", "processing", "analysis"):
        g = f.get(top)
        if isinstance(g, h5py.Group):
            for k in list(g.keys())[:6]:
                obj = g.get(k)
                kind = _attr_str(obj.attrs.get("neurodata_type")) if obj is not None else ""
                shown.append(f"/{top}/{k}" + (f" ({kind})" if kind else ""))
    return ", ".join(shown) or "no acquisition, processing or analysis data"


class _Track:
    """One PoseEstimation container, read: series by node name, on their own times."""

    def __init__(self) -> None:
        self.nodes: list[str] = []
        self.edges: list[tuple[str, str]] = []
        self.skeleton_name = ""
        self.series: dict[str, dict[str, Any]] = {}
        self.meta: dict[str, Any] = {}


def _read_container(g: h5py.Group, path: Path) -> _Track:
    tr = _Track()
    where = f"group {g.name}"
    skel_group = None
    devices = []
    for key in g:
        try:
            obj = g.get(key)
        except (KeyError, OSError):  # a dangling soft or external link
            obj = None
        if obj is None:
            continue
        kind = _attr_str(obj.attrs.get("neurodata_type")) if hasattr(obj, "attrs") else ""
        if kind == "Skeleton" and isinstance(obj, h5py.Group):
            skel_group = obj
        elif kind in ("Device", "CalibratedCamera"):
            devices.append(key)
        elif kind == "PoseEstimationSeries" and isinstance(obj, h5py.Group):
            tr.series[key] = _read_series(obj, path)
    if skel_group is not None:  # ndx-pose >= 0.2
        tr.skeleton_name = skel_group.name.rsplit("/", 1)[-1]
        tr.nodes = _text(skel_group, "nodes", path)
        edge_src = skel_group
    elif isinstance(g.get("nodes"), h5py.Dataset):  # ndx-pose 0.1
        tr.nodes = _text(g, "nodes", path)
        edge_src = g
    else:
        edge_src = None
    if edge_src is not None and isinstance(edge_src.get("edges"), h5py.Dataset):
        e = np.asarray(_data(edge_src, "edges", path))
        if e.size:
            if e.ndim != 2 or e.shape[1] != 2 or e.min() < 0 or e.max() >= len(tr.nodes):
                raise InputError(path, f"edges {e.shape} are not pairs of indices into the {len(tr.nodes)} nodes",
                                 f"dataset {edge_src.name}/edges")
            tr.edges = [(tr.nodes[int(a)], tr.nodes[int(b)]) for a, b in e]
    if not tr.series:
        raise InputError(path, "PoseEstimation container holds no PoseEstimationSeries", where)
    for key in ("scorer", "source_software", "description"):
        if isinstance(g.get(key), h5py.Dataset):
            tr.meta[key] = _scalar_text(g, key, path)
    if isinstance(g.get("source_software"), h5py.Dataset) and "version" in g["source_software"].attrs:
        tr.meta["source_software_version"] = _attr_str(g["source_software"].attrs["version"])
    if isinstance(g.get("original_videos"), h5py.Dataset):
        tr.meta["original_videos"] = _text(g, "original_videos", path)
    if devices:
        tr.meta["devices"] = devices
    return tr


def _read_series(g: h5py.Group, path: Path) -> dict[str, Any]:
    where = f"dataset {g.name}/data"
    data = np.asarray(_data(g, "data", path), dtype=np.float64)
    if data.ndim != 2 or data.shape[1] not in (2, 3):
        raise InputError(path, f"pose data must be (T, 2) or (T, 3), found {data.shape}", where)
    ds = g["data"]
    conversion = float(ds.attrs.get("conversion", 1.0))
    offset = float(ds.attrs.get("offset", 0.0))
    if conversion != 1.0 or offset != 0.0:
        data = data * conversion + offset
    n = len(data)
    rate = None
    if isinstance(g.get("timestamps"), h5py.Dataset):
        times = np.asarray(_data(g, "timestamps", path), dtype=np.float64).ravel()
        twhere = f"dataset {g.name}/timestamps"
    elif isinstance(g.get("starting_time"), h5py.Dataset):
        st = g["starting_time"]
        if "rate" not in st.attrs:
            raise InputError(path, "starting_time without a 'rate' attribute", f"dataset {g.name}/starting_time")
        rate = float(st.attrs["rate"])
        if not (np.isfinite(rate) and rate > 0):
            raise InputError(path, f"rate must be positive, found {rate}", f"dataset {g.name}/starting_time")
        times = float(_data(g, "starting_time", path)) + np.arange(n) / rate
        twhere = f"dataset {g.name}/starting_time"
    else:
        raise InputError(path, "series has neither timestamps nor starting_time/rate", f"group {g.name}")
    if len(times) != n:
        raise InputError(path, f"{len(times)} timestamps for {n} samples", twhere)
    if n and (not np.all(np.isfinite(times)) or np.any(np.diff(times) <= 0)):
        raise InputError(path, "timestamps must be finite and strictly increasing", twhere)
    conf = None
    definition = None
    if isinstance(g.get("confidence"), h5py.Dataset):
        conf = np.asarray(_data(g, "confidence", path), dtype=np.float32).ravel()
        if len(conf) != n:
            raise InputError(path, f"{len(conf)} confidence values for {n} samples", f"dataset {g.name}/confidence")
        if "definition" in g["confidence"].attrs:
            definition = _attr_str(g["confidence"].attrs["definition"])
    return {
        "data": data, "times": times, "rate": rate, "confidence": conf,
        "unit": _attr_str(ds.attrs.get("unit", "pixels")), "definition": definition,
        "reference_frame": _scalar_text(g, "reference_frame", path) if isinstance(g.get("reference_frame"), h5py.Dataset) else None,
    }


def _combine(
    path: Path, f: h5py.File, containers: list[str], names: list[str], tracks: list[_Track],
    skeleton: Any, fps: float | None, units: str | None, unknown: str | None,
) -> Session:
    # bodyparts: each container's skeleton order, then its unlisted series, first-seen across containers
    bodyparts: list[str] = []
    for tr in tracks:
        for n in tr.nodes + sorted(set(tr.series) - set(tr.nodes)):
            if n not in bodyparts:
                bodyparts.append(n)
    index = {n: k for k, n in enumerate(bodyparts)}
    edges: list[tuple[int, int]] = []
    for tr in tracks:
        for a, b in tr.edges:
            e = (index[a], index[b])
            if e not in edges and (e[1], e[0]) not in edges:
                edges.append(e)
    all_series = [s for tr in tracks for s in tr.series.values()]
    dims = sorted({s["data"].shape[1] for s in all_series})
    if len(dims) != 1:
        raise InputError(path, f"series mix 2-D and 3-D positions ({', '.join(map(str, dims))} coordinates)")
    d = dims[0]
    times = np.unique(np.concatenate([s["times"] for s in all_series]))
    if times.size == 0:
        raise InputError(path, "every PoseEstimationSeries is empty")
    t, i, j = times.size, len(tracks), len(bodyparts)
    keypoints = np.full((t, i, j, d), np.nan)
    confidence = np.full((t, i, j), np.nan, dtype=np.float32)
    for k, tr in enumerate(tracks):
        for name, s in tr.series.items():
            rows = np.searchsorted(times, s["times"])
            keypoints[rows, k, index[name]] = s["data"]
            if s["confidence"] is not None:
                confidence[rows, k, index[name]] = s["confidence"]
    missing = ~np.isfinite(keypoints).all(axis=-1)
    keypoints[missing] = np.nan

    unit_names = sorted({s["unit"] for s in all_series})
    file_units = _UNITS.get(unit_names[0].strip().lower(), "au") if len(unit_names) == 1 else "au"
    rates = {s["rate"] for s in all_series}
    if len(rates) == 1 and None not in rates:
        file_fps: float | None = float(next(iter(rates)))
    elif t > 1:
        file_fps = float(1.0 / np.median(np.diff(times)))
    else:
        file_fps = None
    skel_names = sorted({tr.skeleton_name for tr in tracks if tr.skeleton_name})
    definitions = sorted({s["definition"] for s in all_series if s["definition"]})
    ref_frames = sorted({s["reference_frame"] for s in all_series if s["reference_frame"]})
    params = {
        "nwb_version": _attr_str(f.attrs.get("nwb_version")),
        "ndx_pose_version": _cached_version(f, "ndx-pose"),
        "containers": containers,
        "nwb_units": unit_names,
        "nwb_first_time_s": float(times[0]),
        "confidence_definition": definitions,
        "reference_frame": ref_frames,
        "containers_meta": {nm: tr.meta for nm, tr in zip(names, tracks)},
    }
    meta0 = tracks[0].meta
    if meta0.get("source_software"):
        params["source_software"] = meta0["source_software"]
    return assemble_session(
        path, FORMAT, names=bodyparts, edges=edges, skeleton_name=skel_names[0] if len(skel_names) == 1 else "nwb",
        keypoints=keypoints, confidence=confidence, individuals=names, extras={}, skeleton=skeleton, fps=fps,
        file_fps=file_fps, units=units, file_units=file_units, individual=None, unknown=unknown, params=params,
        timestamps=times - times[0],
    )


def _cached_version(f: h5py.File, namespace: str) -> str:
    g = f.get(f"specifications/{namespace}")
    return ", ".join(sorted(g.keys())) if isinstance(g, h5py.Group) else ""


def _data(g: h5py.Group, name: str, path: Path) -> Any:
    try:
        return g[name][()]
    except (OSError, ValueError, TypeError, KeyError) as exc:
        raise InputError(path, f"cannot read dataset (truncated file?): {first_line(exc)}", f"dataset {g.name}/{name}") from None


def _text(g: h5py.Group, name: str, path: Path) -> list[str]:
    return [_attr_str(x) for x in np.asarray(_data(g, name, path)).ravel()]


def _scalar_text(g: h5py.Group, name: str, path: Path) -> str:
    v = _data(g, name, path)
    if isinstance(v, np.ndarray):
        return ", ".join(_attr_str(x) for x in v.ravel())
    return _attr_str(v)


# ------------------------------------------------------------------ writing
_FILE_KEYS = (
    "session_description", "identifier", "session_start_time", "timestamps_reference_time", "experimenter",
    "experiment_description", "session_id", "institution", "lab", "keywords", "notes", "protocol",
    "related_publications", "source_script", "source_script_file_name", "data_collection", "pharmacology",
    "surgery", "virus", "stimulus_notes", "subject",
)
_POSE_KEYS = (
    "scorer", "source_software", "source_software_version", "original_videos", "labeled_videos", "dimensions",
    "description", "reference_frame", "confidence_definition", "processing_module", "device",
)


def _import_nwb() -> tuple[Any, Any]:
    try:
        import pynwb
        import ndx_pose
    except ImportError as exc:
        raise InputError("pynwb", f"writing NWB needs pynwb and ndx-pose ({_INSTALL}); import failed: {exc}") from None
    if not hasattr(ndx_pose, "Skeleton"):
        raise InputError("ndx-pose", "writing NWB needs ndx-pose >= 0.2 (with Skeleton); upgrade: pip install -U ndx-pose")
    return pynwb, ndx_pose


def write_nwb(session: Session, path: str | Path, **metadata: Any) -> Path:
    """Write ``session`` as an NWB file with ndx-pose pose estimates, atomically.

    One ``PoseEstimation`` per individual (named after it, in processing
    module ``behavior``), one ``PoseEstimationSeries`` per joint with its
    positions (float64, NaN where missing), confidence (omitted for a
    joint with none) and time: ``starting_time`` 0 with ``rate`` = fps when
    the timestamps are exactly ``frame / fps``, else explicit timestamps
    shared by all series of the file. One ``Skeleton`` (nodes = joint names,
    edges = the skeleton's bones, parent -> child) in ``Skeletons``, linked
    from every container. Read back with :func:`read`, keypoints,
    confidence, timestamps, joint and individual names are unchanged.

    Parameters
    ----------
    session
        What to write.
    path
        Destination; written to a temporary file in the same folder, then
        renamed, so an existing file is replaced only by a complete one.
    **metadata
        NWBFile fields (``session_description``, ``identifier``,
        ``session_start_time`` -- a timezone-aware datetime; by default the
        time of writing, since a Session holds no acquisition time --,
        ``experimenter``, ``lab``, ``institution``, ``subject`` (a pynwb
        Subject or a dict of its fields), ``notes`` (default: the session's
        provenance as JSON), ...) and pose fields (``scorer``,
        ``source_software``, ``source_software_version``, ``original_videos``,
        ``labeled_videos``, ``dimensions``, ``description``,
        ``reference_frame``, ``confidence_definition``, ``processing_module``,
        ``device`` (a camera name)). Anything else is refused.

    NWB names cannot hold ``/``: an individual or joint name with one is
    written (and read back) with ``_`` in its place.

    Returns
    -------
    Path
        ``path``.
    """
    path = Path(path)
    unknown = sorted(set(metadata) - set(_FILE_KEYS) - set(_POSE_KEYS))
    if unknown:
        raise InputError(path, f"unknown NWB metadata: {', '.join(unknown)} (known: {', '.join(_FILE_KEYS + _POSE_KEYS)})")
    pynwb, ndx_pose = _import_nwb()
    names = [_nwb_name(n) for n in session.individuals]
    joints = [_nwb_name(n) for n in session.skeleton.joint_names]
    for kind, seq in (("individual", names), ("joint", joints)):
        if len(set(seq)) != len(seq):
            raise InputError(path, f"{kind} names are not unique once '/' is replaced: {', '.join(seq)}")
    if session.n_joints > 255 and session.skeleton.bones:
        raise InputError(path, f"ndx-pose stores edges as uint8: at most 256 nodes, this skeleton has {session.n_joints}")
    return atomic_write(path, lambda tmp: _write(session, tmp, metadata, names, joints, pynwb, ndx_pose))


def _nwb_name(name: str) -> str:
    return name.replace("/", "_") or "_"


def _write(
    s: Session, tmp: Path, md: dict[str, Any], names: list[str], joints: list[str], pynwb: Any, ndx_pose: Any
) -> None:
    file_kw = {k: md[k] for k in _FILE_KEYS if k in md}
    file_kw.setdefault("session_description", f"labpipe session: {s.n_individuals} x {s.n_joints} joints "
                                              f"({s.skeleton.name}), {s.n_frames} frames")
    file_kw.setdefault("identifier", str(uuid.uuid4()))
    file_kw.setdefault("session_start_time", _dt.datetime.now(_dt.timezone.utc))
    file_kw.setdefault("notes", json.dumps(s.provenance, sort_keys=True, default=str))
    if isinstance(file_kw.get("subject"), dict):
        file_kw["subject"] = pynwb.file.Subject(**file_kw["subject"])
    for key in ("experimenter", "keywords", "related_publications"):
        if isinstance(file_kw.get(key), str):
            file_kw[key] = [file_kw[key]]
    nwbfile = pynwb.NWBFile(**file_kw)
    module = nwbfile.create_processing_module(
        name=md.get("processing_module", "behavior"), description="processed behavioral data (pose estimates)")

    edges = np.array([(p, c) for p, c in s.skeleton.bones], dtype=np.uint8).reshape(-1, 2)
    nwb_skel = ndx_pose.Skeleton(name=_nwb_name(s.skeleton.name), nodes=joints, edges=edges if len(edges) else None)
    module.add(ndx_pose.Skeletons(skeletons=[nwb_skel]))

    device = nwbfile.create_device(name=str(md["device"])) if md.get("device") else None
    unit = _NWB_UNITS.get(s.units, s.units)
    ts = np.asarray(s.timestamps, dtype=np.float64)
    regular = np.array_equal(ts, np.arange(s.n_frames, dtype=np.float64) / float(s.fps))
    source = _source_software(s)
    definition = md.get("confidence_definition") or _confidence_definition(s)
    first: Any = None
    confidence = np.asarray(s.confidence)
    for k, ind in enumerate(names):
        series = []
        for j, joint in enumerate(joints):
            conf = confidence[:, k, j]
            kw: dict[str, Any] = dict(
                name=joint,
                description=f"{s.skeleton.joint_names[j]} of {s.individuals[k]}",
                data=s.keypoints[:, k, j, :],
                unit=unit,
                reference_frame=md.get("reference_frame", "(0, 0) is the origin of the source's coordinates"
                                       + (" (image top-left)" if s.units == "px" else "")),
            )
            if np.isfinite(conf).any():
                kw.update(confidence=conf.astype(np.float32), confidence_definition=definition)
            if regular:
                kw.update(starting_time=0.0, rate=float(s.fps))
            elif first is None:
                kw.update(timestamps=ts)
            else:
                kw.update(timestamps=first)  # a link to the first series' timestamps
            pes = ndx_pose.PoseEstimationSeries(**kw)
            if first is None and not regular:
                first = pes
            series.append(pes)
        pe_kw: dict[str, Any] = dict(
            name=ind,
            pose_estimation_series=series,
            description=md.get("description", f"pose of {s.individuals[k]}, written by labpipe {__version__}"),
            skeleton=nwb_skel,
            source_software=md.get("source_software", source[0]),
        )
        version = md.get("source_software_version", source[1])
        if version:
            pe_kw["source_software_version"] = str(version)
        for key in ("scorer", "original_videos", "labeled_videos", "dimensions"):
            if key in md:
                pe_kw[key] = md[key]
        if device is not None:
            pe_kw["device" if "device" in _docval_names(ndx_pose.PoseEstimation) else "devices"] = (
                device if "device" in _docval_names(ndx_pose.PoseEstimation) else [device])
        module.add(ndx_pose.PoseEstimation(**pe_kw))
    with warnings.catch_warnings():
        # the temporary name ends in .tmp, not .nwb; the final name is the caller's
        warnings.filterwarnings("ignore", message=".*does not end in '.nwb'")
        with pynwb.NWBHDF5IO(str(tmp), "w") as io:
            io.write(nwbfile)


def _docval_names(cls: Any) -> set[str]:
    return {a["name"] for a in getattr(cls.__init__, "__docval__", {}).get("args", [])}


def _source_software(s: Session) -> tuple[str, str]:
    """The tool that made the keypoints, from the ingest step: (name, version)."""
    ingest = s.provenance[0] if s.provenance else {}
    if ingest.get("source_software"):
        return str(ingest["source_software"]), ""
    fmt = ingest.get("format", "")
    known = {"sleap": "SLEAP", "dlc": "DeepLabCut", "deeplabcut": "DeepLabCut", "lightning-pose": "Lightning Pose"}
    if fmt in known:
        return known[fmt], ""
    return "labpipe", __version__


def _confidence_definition(s: Session) -> str:
    fmt = (s.provenance[0] if s.provenance else {}).get("format", "")
    if fmt == "sleap":
        return "SLEAP point score: peak value of the confidence map (not a probability; may exceed 1)"
    return "the source tool's own confidence, copied unchanged by labpipe"
