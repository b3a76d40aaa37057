"""The live loop's event log: every frame, firing, serial message and input problem, in HDF5.

Layout (``docs/formats.md``, "event log"); all times are
``time.perf_counter_ns()`` of the recording machine, in ns, so differences
are latencies and absolute values only order events::

    /                 attrs: format = "labpipe-eventlog", schema_version,
                      labpipe_version, started (ISO time), rig, model,
                      source, predictor, fps, rules (JSON: rule_id -> name)
    /frames           one row per pose: index, t_recv_ns (pose received),
                      t_forecast_ns (forecast ready), t_done_ns (rules
                      evaluated, messages queued), t_ready_ns (messages
                      written and the work ahead for the next frame done;
                      schema 2), forecast (1 if there was one), overrun (1
                      if still busy when the next frame was due), n_firings
    /firings          one row per rule firing: index, t_ns, rule_id,
                      lead_ms, channel, action, pulse_ms, seq (serial
                      sequence number, -1 if not sent)
    /serial           one row per serial event: seq, kind, status,
                      t_enqueued_ns, t_written_ns (0 if never written),
                      frame, detail
    /problems         one row per input problem: t_ns, where, problem,
                      dropped_frames

Crash safety: the file is written in HDF5's single-writer/multiple-reader
mode (SWMR). Rows are buffered in memory and appended by a background
thread every ``flush_s`` (0.5 s by default) followed by a flush, so a crash
or ``kill -9`` loses at most the rows of the last ``flush_s``, and the file
stays readable (also while the loop runs, by ``labpipe info`` with SWMR
read). The loop thread only appends to Python lists: no HDF5 call runs on
the latency path.
"""

from __future__ import annotations

import datetime as _dt
import json
import threading
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from labpipe import __version__
from labpipe.errors import InputError

__all__ = ["EventLog", "read_event_log", "summarize_event_log", "serial_latency_ms", "is_event_log", "EVENTLOG_FORMAT"]

EVENTLOG_FORMAT = "labpipe-eventlog"
SCHEMA_VERSION = 2  # 2: frames gained t_ready_ns

_DTYPES: dict[str, np.dtype] = {
    "frames": np.dtype([("index", "<i8"), ("t_recv_ns", "<i8"), ("t_forecast_ns", "<i8"), ("t_done_ns", "<i8"),
                        ("t_ready_ns", "<i8"), ("forecast", "u1"), ("overrun", "u1"), ("n_firings", "u1")]),
    "firings": np.dtype([("index", "<i8"), ("t_ns", "<i8"), ("rule_id", "u1"), ("lead_ms", "<f4"),
                         ("channel", "u1"), ("action", "S5"), ("pulse_ms", "<u2"), ("seq", "<i4")]),
    "serial": np.dtype([("seq", "<i4"), ("kind", "S10"), ("status", "S14"), ("t_enqueued_ns", "<i8"),
                        ("t_written_ns", "<i8"), ("frame", "<i8"), ("detail", "S96")]),
    "problems": np.dtype([("t_ns", "<i8"), ("where", "S32"), ("problem", "S160"), ("dropped_frames", "<i4")]),
}


def _clip(s: Any, n: int) -> bytes:
    return str(s).encode("utf-8", "replace")[:n]


class EventLog:
    """Append-only, crash-safe log of one live run (module docstring).

    Parameters
    ----------
    path
        Output file; an existing file is refused (a log is evidence: never
        overwritten).
    meta
        Plain attributes to record (rig, model, source, predictor, fps, rules).
    flush_s
        Longest time a row waits in memory.
    """

    def __init__(self, path: str | Path, meta: dict[str, Any] | None = None, flush_s: float = 0.5) -> None:
        self.path = Path(path)
        if self.path.exists():
            raise InputError(self.path, "event log already exists; choose another --log path")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._rows: dict[str, list[tuple]] = {k: [] for k in _DTYPES}
        self._lock = threading.Lock()
        self._write_lock = threading.Lock()
        self._file = h5py.File(self.path, "w", libver="latest")
        f = self._file
        f.attrs["format"] = EVENTLOG_FORMAT
        f.attrs["schema_version"] = SCHEMA_VERSION
        f.attrs["labpipe_version"] = __version__
        f.attrs["started"] = _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")
        for k, v in (meta or {}).items():
            f.attrs[k] = v if isinstance(v, (int, float, str)) else json.dumps(v)
        for name, dt in _DTYPES.items():
            f.create_dataset(name, shape=(0,), maxshape=(None,), dtype=dt, chunks=(1024,))
        f.swmr_mode = True
        f.flush()
        self.flush_s = float(flush_s)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="labpipe-eventlog", daemon=True)
        self._thread.start()

    # -- called from the loop and the serial threads: list appends only
    def frame(self, index: int, t_recv_ns: int, t_forecast_ns: int, t_done_ns: int, t_ready_ns: int, forecast: bool,
              overrun: bool, n_firings: int) -> None:
        self._rows["frames"].append((index, t_recv_ns, t_forecast_ns, t_done_ns, t_ready_ns, forecast, overrun,
                                     min(n_firings, 255)))

    def firing(self, index: int, t_ns: int, rule_id: int, lead_ms: float, channel: int, action: str,
               pulse_ms: int, seq: int) -> None:
        self._rows["firings"].append((index, t_ns, rule_id, lead_ms, channel, _clip(action, 5), pulse_ms, seq))

    def serial(self, seq: int, kind: str, status: str, t_enqueued_ns: int, t_written_ns: int, frame: int,
               detail: str = "") -> None:
        self._rows["serial"].append((seq, _clip(kind, 10), _clip(status, 14), t_enqueued_ns, t_written_ns, frame,
                                     _clip(detail, 96)))

    def problem(self, t_ns: int, where: str, problem: str, dropped_frames: int = 0) -> None:
        self._rows["problems"].append((t_ns, _clip(where, 32), _clip(problem, 160), dropped_frames))

    def attrs_update(self, values: dict[str, Any]) -> None:
        """Record more run attributes (plain values; others as JSON)."""
        with self._write_lock:
            if self._file is None:
                return
            for k, v in values.items():
                self._file.attrs[k] = v if isinstance(v, (int, float, str)) else json.dumps(v)

    # -- background writer
    def _run(self) -> None:
        while not self._stop.wait(self.flush_s):
            self.flush()

    def flush(self) -> None:
        """Append the buffered rows and flush the file (thread-safe)."""
        with self._write_lock:
            if self._file is None:
                return
            wrote = False
            for name, dt in _DTYPES.items():
                with self._lock:
                    rows, self._rows[name] = self._rows[name], []
                if not rows:
                    continue
                ds = self._file[name]
                n = ds.shape[0]
                ds.resize((n + len(rows),))
                ds[n:] = np.array(rows, dtype=dt)
                wrote = True
            if wrote:
                self._file.flush()

    def close(self, summary: dict[str, Any] | None = None) -> None:
        """Write what is left, record ``summary`` (JSON attribute) and close."""
        self._stop.set()
        self._thread.join()
        self.flush()
        with self._write_lock:
            if self._file is None:
                return
            if summary is not None:
                self._file.attrs["summary"] = json.dumps(summary)
            self._file.close()
            self._file = None

    def __enter__(self) -> "EventLog":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def is_event_log(path: str | Path) -> bool:
    try:
        with h5py.File(path, "r", libver="latest", swmr=True) as f:
            return f.attrs.get("format") == EVENTLOG_FORMAT
    except (OSError, ValueError):
        return False


def read_event_log(path: str | Path) -> dict[str, Any]:
    """All tables (structured arrays) and attributes of an event log, also while it is being written."""
    path = Path(path)
    try:
        f = h5py.File(path, "r", libver="latest", swmr=True)
    except (OSError, ValueError) as exc:
        raise InputError(path, f"cannot read as an event log ({exc})") from None
    with f:
        if f.attrs.get("format") != EVENTLOG_FORMAT:
            raise InputError(path, "not a labpipe event log")
        if int(f.attrs.get("schema_version", 0)) > SCHEMA_VERSION:
            raise InputError(path, f"event log schema {f.attrs['schema_version']} is newer than this labpipe reads")
        out: dict[str, Any] = {"attrs": {k: (v.decode() if isinstance(v, bytes) else v) for k, v in f.attrs.items()}}
        for name in _DTYPES:
            if name not in f:
                raise InputError(path, f"event log lacks its {name!r} table")
            out[name] = f[name][()]
    return out


def _pct(a: np.ndarray, q: float) -> float:
    return float(np.percentile(a, q)) if len(a) else float("nan")


def serial_latency_ms(frames: np.ndarray, serial: np.ndarray) -> np.ndarray:
    """Pose received -> serial bytes written (ms), one value per written message caused by a frame."""
    written = serial[(serial["t_written_ns"] > 0) & (serial["frame"] >= 0)]
    order = np.argsort(frames["index"], kind="stable")
    idx = frames["index"][order]
    pos = np.searchsorted(idx, written["frame"])
    ok = (pos < len(idx)) & (idx[np.minimum(pos, len(idx) - 1)] == written["frame"])
    recv = frames["t_recv_ns"][order][pos[ok]]
    return (written["t_written_ns"][ok] - recv) / 1e6


def summarize_event_log(log: dict[str, Any]) -> list[str]:
    """Human-readable lines: frames, latencies, overruns, firings per rule, serial statuses, problems."""
    fr, fi, se, pr = log["frames"], log["firings"], log["serial"], log["problems"]
    a = log["attrs"]
    lines = [f"event log: {a.get('source', '?')} -> {a.get('predictor', '?')} ({a.get('started', '?')})"]
    if len(fr):
        dur = (fr["t_recv_ns"][-1] - fr["t_recv_ns"][0]) / 1e9
        proc = (fr["t_done_ns"] - fr["t_recv_ns"]) / 1e6
        lines.append(f"frames: {len(fr)} over {dur:.1f} s, {int(fr['forecast'].sum())} with a forecast, "
                     f"{int(fr['overrun'].sum())} overruns")
        lines.append(f"pose received -> rules done: p50 {_pct(proc, 50):.3f} ms, p99 {_pct(proc, 99):.3f} ms, "
                     f"max {proc.max():.3f} ms")
        if "t_ready_ns" in fr.dtype.names:  # schema 2
            ahead = (fr["t_ready_ns"] - fr["t_done_ns"]) / 1e6
            lines.append(f"rules done -> ready for the next pose (writer, work ahead): p50 {_pct(ahead, 50):.3f} ms, "
                         f"p99 {_pct(ahead, 99):.3f} ms")
        lat = serial_latency_ms(fr, se)
        if len(lat):
            lines.append(f"pose received -> serial bytes written: p50 {_pct(lat, 50):.3f} ms, "
                             f"p99 {_pct(lat, 99):.3f} ms ({len(lat)} messages)")
    else:
        lines.append("frames: 0")
    rules = json.loads(a.get("rules", "{}")) if isinstance(a.get("rules"), str) else {}
    if len(fi):
        ids, counts = np.unique(fi["rule_id"], return_counts=True)
        lines.append("firings: " + ", ".join(f"{rules.get(str(i), i)} {c}" for i, c in zip(ids.tolist(), counts.tolist())))
    else:
        lines.append("firings: 0")
    if len(se):
        st, counts = np.unique(se["status"], return_counts=True)
        lines.append("serial: " + ", ".join(f"{s.decode()} {c}" for s, c in zip(st, counts.tolist())))
    if len(pr):
        dropped = int(pr["dropped_frames"].sum())
        lines.append(f"input problems: {len(pr)} ({dropped} frames missing); first: "
                     f"{pr['where'][0].decode()}: {pr['problem'][0].decode()}")
    else:
        lines.append("input problems: 0")
    if "summary" in a:
        link = json.loads(a["summary"]).get("serial", {})
        shown = {k: v for k, v in link.items() if v and k not in ("submitted",)}
        if shown:
            lines.append("serial link: " + ", ".join(f"{k} {v}" for k, v in shown.items()))
    return lines
