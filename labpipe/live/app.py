"""``labpipe live``: a rig file, a model and a pose source put together.

:func:`run_live` checks everything that can be checked before the first
pose arrives (the bundle loads and matches the stream's skeleton, the
rules bind to it, the serial port opens or is waited for, the log path is
free), then runs :func:`labpipe.live.loop.run_loop` until the source ends
or the user interrupts, and closes the link and the log with a summary.

:func:`evaluate_replay` is the offline question a lab asks before it wires
a rig: on a recorded session, how much earlier do triggers on the
forecast fire than triggers on the observed pose, and how often are they
wrong? It scores every rule of the rig on the model's forecasts, on a
Kalman extrapolation and on the observed pose (:mod:`labpipe.live.score`).
"""

from __future__ import annotations

import datetime as _dt
import sys
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, TextIO

from labpipe.bundle import Bundle, check_skeleton, load_bundle
from labpipe.errors import InputError, LabpipeError
from labpipe.live.eventlog import EventLog, read_event_log, summarize_event_log
from labpipe.live.loop import LoopStats, run_loop
from labpipe.live.predictor import KalmanForecaster, ModelForecaster, ObservedForecaster
from labpipe.live.serial_link import LinkEvent, SerialLink
from labpipe.live.sources import ReplaySource, StdinSource, UdpSource
from labpipe.rig import Rig, load_rig
from labpipe.session import Session
from labpipe.skeleton import Skeleton, load_skeleton

__all__ = ["LiveOptions", "run_live", "evaluate_replay", "default_log_path", "PREDICTORS"]

PREDICTORS = ("model", "kalman", "observed")


@dataclass
class LiveOptions:
    """Everything ``labpipe live`` takes besides the rig (see ``labpipe live --help``).

    Attributes
    ----------
    model
        Bundle folder; required for ``predictor="model"``.
    predictor
        ``"model"`` (the bundle), ``"kalman"`` or ``"observed"`` (today's
        ways of triggering, for comparison runs).
    replay, rate_hz
        Session file to replay, and the pace: frames/s, ``"real"`` for the
        session's own frame rate, or ``None`` for as fast as possible.
    udp
        ``"PORT"`` or ``"HOST:PORT"`` to listen on; ``stdin`` to read lines.
    allow_remote
        Allow a UDP address other than localhost.
    individuals
        Animals per pose for UDP/stdin streams.
    port, dry_run, wait_for_port
        Serial port (overrides the rig's), run without hardware, wait for an
        absent port instead of refusing to start.
    log
        Event log path (default :func:`default_log_path`); never overwritten.
    pose_lead_ms, pose_joints
        Also send the forecast pose this far ahead every frame, of these
        joints (names; default all).
    max_frames
        Stop after this many frames.
    """

    model: Path | None = None
    predictor: str = "model"
    replay: Path | None = None
    rate_hz: float | str | None = "real"
    udp: str | None = None
    stdin: bool = False
    allow_remote: bool = False
    individuals: int = 1
    port: str | None = None
    dry_run: bool = False
    wait_for_port: bool = False
    log: Path | None = None
    pose_lead_ms: float | None = None
    pose_joints: list[str] | None = None
    max_frames: int | None = None
    min_confidence: float = 0.0
    stdin_stream: TextIO | None = None  # instead of sys.stdin (tests, embedding)


def default_log_path() -> Path:
    stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
    return Path(f"labpipe-live-{stamp}.h5")


def _stream_skeleton(rig: Rig, bundle: Bundle | None, session: Session | None) -> Skeleton:
    if session is not None:
        return session.skeleton
    if bundle is not None:
        return Skeleton.from_toml(bundle.skeleton_toml, "<bundle>")
    if rig.skeleton:
        return load_skeleton(rig.skeleton)
    raise InputError(rig.path, "no skeleton for the stream: set `skeleton` in the rig file or give --model")


def _parse_udp(spec: str) -> tuple[str, int]:
    host, _, port = spec.rpartition(":")
    try:
        return (host or "127.0.0.1").strip("[]"), int(port)
    except ValueError:
        raise LabpipeError(f"--udp {spec!r}: expected PORT or HOST:PORT") from None


def _forecaster(opts: LiveOptions, bundle: Bundle | None, skeleton: Skeleton, fps: float,
                horizon_ms: float, n_ind: int):
    if opts.predictor == "model":
        if bundle is None:
            raise LabpipeError("--predictor model needs --model BUNDLE")
        return ModelForecaster(bundle, skeleton, horizon_ms, n_ind, source=str(opts.model))
    if opts.predictor == "kalman":
        return KalmanForecaster(fps, horizon_ms)  # the offline scoring's settings
    if opts.predictor == "observed":
        return ObservedForecaster(fps, horizon_ms)
    raise LabpipeError(f"--predictor must be one of {', '.join(PREDICTORS)}, got {opts.predictor!r}")


def _read_session(path: Path) -> Session:
    from labpipe.io.registry import read

    return read(path)


def run_live(rig_path: str | Path, opts: LiveOptions, echo: Callable[[str], None] = print,
             stop: threading.Event | None = None) -> tuple[LoopStats, Path]:
    """Run the closed loop (module docstring); returns the loop's stats and the log path."""
    rig = load_rig(rig_path)
    sources = [opts.replay is not None, opts.udp is not None, opts.stdin]
    if sum(sources) != 1:
        raise LabpipeError("give exactly one pose source: --replay SESSION, --udp [HOST:]PORT or --stdin")
    bundle = load_bundle(opts.model) if opts.model is not None else None
    session = _read_session(Path(opts.replay)) if opts.replay is not None else None
    skeleton = _stream_skeleton(rig, bundle, session)
    if bundle is not None:
        check_skeleton(bundle, skeleton.to_toml(), str(opts.replay or "the stream"))
        if session is not None and abs(session.fps - bundle.fps) > 1e-6:
            raise InputError(opts.replay, f"session at {session.fps:g} fps, the model forecasts at {bundle.fps:g} fps "
                             "(one pose per model frame); resample the session first")
    fps = float(bundle.fps if bundle is not None else (rig.fps or (session.fps if session else skeleton.fps)))
    n_ind = session.n_individuals if session is not None else int(opts.individuals)
    units = session.units if session is not None else rig.units
    engine = rig.engine(skeleton, fps=fps, individuals=session.individuals if session is not None else None,
                        units=units, observed=opts.predictor == "observed")
    horizon_ms = max(rig.max_lead_ms, opts.pose_lead_ms or 0.0, 1000.0 / fps)
    forecaster = _forecaster(opts, bundle, skeleton, fps, horizon_ms, n_ind)
    dims = session.n_dims if session is not None else _model_dims(bundle)
    joints = None if opts.pose_joints is None else [skeleton.index(j) for j in opts.pose_joints]
    log_path = Path(opts.log) if opts.log is not None else default_log_path()
    if log_path.exists():
        raise InputError(log_path, "event log already exists; choose another --log path")
    port = opts.port or rig.serial.port
    dry_run = opts.dry_run or port is None
    # The source and the port are opened before the log exists, so a refusal
    # (remote address, absent port) leaves no empty log behind; what they
    # report meanwhile waits here.
    early: list[tuple[str, tuple]] = []
    sink: list[EventLog] = []

    def on_link(ev: LinkEvent) -> None:
        row = (ev.seq, ev.kind, ev.status, ev.t_enqueued_ns, ev.t_written_ns, ev.frame, ev.detail)
        sink[0].serial(*row) if sink else early.append(("serial", row))

    def on_problem(pr) -> None:
        row = (pr.t_ns, pr.where, pr.problem, pr.dropped_frames)
        sink[0].problem(*row) if sink else early.append(("problem", row))

    src, source_name = _open_source(opts, session, n_ind, skeleton, dims, on_problem, echo)
    link = SerialLink(port or "<dry-run>", rig.serial.baudrate, rig.serial.mode, rig.serial.ack,
                      on_event=on_link, wait_for_port=opts.wait_for_port, dry_run=dry_run,
                      heartbeat_s=rig.serial.heartbeat_s, queue_size=rig.serial.queue_size)
    try:
        if opts.wait_for_port and not dry_run:
            echo(f"waiting for serial port {port} ...")
        link.open()
    except BaseException:
        src.close()
        raise
    meta = {"rig": str(rig.path), "model": str(opts.model or ""), "predictor": forecaster.name,
            "source": source_name, "fps": fps, "rules": {str(r.rule_id): r.name for r in rig.rules},
            "serial_port": port or "", "dry_run": int(dry_run)}
    try:
        log = EventLog(log_path, meta)
    except BaseException:
        src.close()
        link.close()
        raise
    sink.append(log)
    for table, row in early:
        getattr(log, table)(*row)
    echo(f"live: {forecaster.name} forecasts {forecaster.horizon_s[-1] * 1000:.0f} ms ahead, "
         f"{len(rig.rules)} rule(s), serial {'dry run' if dry_run else port}, log {log_path}")
    period = src.period_ns if isinstance(src, ReplaySource) else 0
    pose_lead = None if opts.pose_lead_ms is None else opts.pose_lead_ms / 1000.0
    stats = LoopStats()
    try:
        # a replay's rules keep the recording's clock at any replay rate; a live stream's, the receive time
        clock = fps if isinstance(src, ReplaySource) else None
        stats = run_loop(src, forecaster, engine, link, log, period_ns=period, pose_lead_s=pose_lead,
                         pose_joints=joints, stop=stop, max_frames=opts.max_frames, frame_clock_hz=clock)
    except KeyboardInterrupt:
        echo("interrupted")
    finally:
        src.close()
        link.close()
    summary_link = link.stats()
    summary = stats.summary() | {"serial": summary_link}
    log.close(summary)
    for line in summarize_event_log(read_event_log(log_path)):
        echo(line)
    return stats, log_path


def _open_source(opts: LiveOptions, session: Session | None, n_ind: int, skeleton: Skeleton, dims: int,
                 on_problem, echo: Callable[[str], None]):
    """The pose source the options ask for, and its name for the log."""
    if opts.replay is not None:
        rate = session.fps if opts.rate_hz == "real" else opts.rate_hz
        return ReplaySource(session, rate), f"replay {opts.replay}"
    if opts.udp is not None:
        host, udp_port = _parse_udp(opts.udp)
        src = UdpSource(host, udp_port, n_ind, skeleton.n_joints, dims, on_problem=on_problem,
                        min_confidence=opts.min_confidence, allow_remote=opts.allow_remote)
        echo(f"listening for poses on udp {host}:{src.address[1]}")
        return src, f"udp {host}:{src.address[1]}"
    return StdinSource(opts.stdin_stream or sys.stdin, n_ind, skeleton.n_joints, dims, on_problem=on_problem,
                       min_confidence=opts.min_confidence), "stdin"


def _model_dims(bundle: Bundle | None) -> int:
    if bundle is not None and bundle.features.get("kind") == "session_lie":
        return int(bundle.features.get("dims", 3))
    return 3


def evaluate_replay(rig_path: str | Path, model_path: str | Path | None, session_path: str | Path,
                    latency_ms: float = 0.0) -> tuple[str, list]:
    """Score the rig's rules on a recorded session (module docstring); markdown table and rows."""
    from labpipe.live.score import align_prediction, compare_triggers, format_table
    from labpipe.predict import predict_session

    rig = load_rig(rig_path)
    session = _read_session(Path(session_path))
    fps = session.fps
    forecasts = {}
    if model_path is not None:
        bundle = load_bundle(model_path)
        if abs(bundle.fps - fps) > 1e-9:
            raise LabpipeError(f"{session_path}: session at {fps:g} fps, the model works at {bundle.fps:g} fps")
        lead = max(rig.max_lead_ms, 1000.0 / fps)
        pred = predict_session(bundle, session, lead, source=str(session_path))
        forecasts[bundle.kind] = align_prediction(pred.positions, pred.frame_index, pred.horizon_s, session.n_frames)
    rules = rig.bind(session.skeleton, individuals=session.individuals, units=session.units)
    rows = compare_triggers(rules, session.skeleton, session.keypoints, forecasts, fps,
                            individuals=session.individuals, latency_ms=latency_ms)
    return format_table(rows), rows
