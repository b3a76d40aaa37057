"""``labpipe`` command group: parses options and calls the library, nothing else.

Exit codes: 0 success, 1 failure (a one-line ``error:`` message on stderr
naming the file and the problem), 2 usage errors (click's own).
"""

from __future__ import annotations

import functools
import sys
from pathlib import Path
from typing import Any, Callable

import click
import numpy as np

from labpipe import __version__
from labpipe.errors import LabpipeError

def _formats() -> list[str]:
    from labpipe.io import default_registry

    return ["auto", *default_registry().names]


FORMATS = _formats()


def _fail_cleanly(fn: Callable[..., Any]) -> Callable[..., Any]:
    """Turn library errors into one line on stderr and exit status 1."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return fn(*args, **kwargs)
        except LabpipeError as exc:
            click.echo(f"error: {exc}", err=True)
            sys.exit(1)
        except OSError as exc:
            where = f"{exc.filename}: " if getattr(exc, "filename", None) else ""
            click.echo(f"error: {where}{exc.strerror or exc}", err=True)
            sys.exit(1)

    return wrapper


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="labpipe")
def main() -> None:
    """Forecast how animals (and people) move, from tracked keypoints.

    labpipe ingests tracker output into one session format (HDF5), fits it
    to a species skeleton as Lie-algebra parameters, and forecasts future
    poses. Every command prints what it did; errors name the file at fault.

    \b
    Example:
      labpipe demo
      labpipe ingest mouse.txt -o mouse.h5 --skeleton liex-mouse
      labpipe fit mouse.h5
      labpipe info mouse.h5
    """


@main.command()
@click.argument("input", type=click.Path(path_type=Path))
@click.option("-o", "--output", type=click.Path(path_type=Path), required=True, help="Session file to write (.h5).")
@click.option("--format", "fmt", type=click.Choice(FORMATS), default="auto", show_default=True,
              help="Input format; 'auto' looks at the content.")
@click.option("--skeleton", help="Skeleton name (see 'labpipe skeletons') or path to a .toml file.")
@click.option("--fps", type=click.FloatRange(min=0, min_open=True), help="Frame rate in Hz (default: the skeleton's).")
@click.option("--units", type=click.Choice(["mm", "cm", "m", "px", "au"]), help="Coordinate units (default: the skeleton's).")
@click.option("--root", type=click.Choice(["origin", "raw"]), help="Human3.6M only: body-centred positions (origin) or the file's root values as standard FK uses them (raw).")
@click.option("--individual", help="Multi-animal files: keep only this individual (track name).")
@click.option("--unknown", type=click.Choice(["error", "keep", "drop"]),
              help="Bodyparts the skeleton does not know: refuse (default), keep as extra joints, or drop (reported).")
@click.option("--force", is_flag=True, help="Overwrite OUTPUT if it exists.")
@_fail_cleanly
def ingest(input: Path, output: Path, fmt: str, skeleton: str | None, fps: float | None,
           units: str | None, root: str | None, individual: str | None, unknown: str | None, force: bool) -> None:
    """Read a tracker or dataset file into a labpipe session (HDF5).

    Formats: Lie-X text tracks, Human3.6M exponential maps (.txt/.txt.gz),
    plain CSV and NPY arrays, labpipe sessions. Nothing is written unless
    the whole input reads cleanly.

    \b
    Example:
      labpipe ingest S1.txt -o fish_S1.h5 --skeleton liex-fish --fps 25
      labpipe ingest walking_1.txt.gz -o walking.h5
    """
    from labpipe.io import read
    from labpipe.session import write_session

    if output.exists() and not force:
        raise LabpipeError(f"{output}: exists; use --force to overwrite")
    opts = {"skeleton": skeleton, "fps": fps, "units": units}
    for key, value in (("root", root), ("individual", individual), ("unknown", unknown)):
        if value is not None:
            opts[key] = value
    session = read(input, fmt, **opts)
    write_session(session, output)
    click.echo(f"{output}: {session.n_frames} frames x {session.n_individuals} x {session.n_joints} joints "
               f"x {session.n_dims}-D ({session.skeleton.name}, {session.fps:g} fps, {session.units})")


@main.command()
@click.argument("session_file", metavar="SESSION", type=click.Path(path_type=Path))
@click.option("-o", "--output", type=click.Path(path_type=Path), help="Write here instead of updating SESSION in place.")
@click.option("--frames", type=click.Choice(["transport", "reference"]), default="transport", show_default=True,
              help="Twist convention of the bone frames: parallel transport, or the HMR reference's.")
@_fail_cleanly
def fit(session_file: Path, output: Path | None, frames: str) -> None:
    """Fit a session to its skeleton: bone lengths, Lie parameters, residuals.

    Estimates one robust length per bone (median over frames), solves
    inverse kinematics with those fixed lengths (se(3) parameters, bone on
    the local x-axis), and stores per-joint residuals of the fit.

    \b
    Example:
      labpipe fit mouse.h5
      labpipe fit mouse.h5 -o mouse_fit.h5 --frames reference
    """
    from labpipe.fit import fit_session, residual_summary
    from labpipe.session import read_session, write_session

    session = fit_session(read_session(session_file), frames=frames)  # type: ignore[arg-type]
    out = output or session_file
    write_session(session, out)
    r = residual_summary(session.fit, session.units)  # type: ignore[arg-type]
    click.echo(f"{out}: fitted {session.n_frames} frames; residual mean {r.get('mean', float('nan')):.4g}, "
               f"max {r.get('max', float('nan')):.4g} {session.units}")


@main.command()
@click.argument("file", type=click.Path(path_type=Path))
@click.option("--format", "fmt", type=click.Choice(FORMATS), default="auto", show_default=True,
              help="Format of FILE if it is not a session.")
@click.option("--skeleton", help="Skeleton for inputs that need one.")
@_fail_cleanly
def info(file: Path, fmt: str, skeleton: str | None) -> None:
    """Say what a file holds: frames, skeleton, units, fit, provenance.

    Works on labpipe sessions, on any input file ingest can read (that
    file is read, not converted), on model bundles (folders) and on the
    event logs of ``labpipe live`` (also while the loop still writes them).

    \b
    Example:
      labpipe info mouse.h5
      labpipe info walking_1.txt.gz
      labpipe info runs/mouse_hmr
    """
    from labpipe.io import read
    from labpipe.summary import describe_bundle, describe_session

    from labpipe.live.eventlog import is_event_log

    if file.is_file() and is_event_log(file):
        from labpipe.live.eventlog import read_event_log, summarize_event_log

        for line in summarize_event_log(read_event_log(file)):
            click.echo(line)
        return
    if file.is_dir() and (file / "model.json").exists():
        from labpipe.bundle import load_bundle

        click.echo(describe_bundle(load_bundle(file), str(file)))
        return
    opts = {"skeleton": skeleton} if skeleton else {}
    session = read(file, fmt, **opts)
    fmt_name = session.provenance[0].get("format", "labpipe") if session.provenance else "labpipe"
    click.echo(f"format:      {fmt_name}")
    click.echo(describe_session(session, str(file)))


@main.command()
@click.argument("files", nargs=-1, type=click.Path(path_type=Path))
@click.option("--path", "extra", multiple=True, type=click.Path(path_type=Path),
              help="Extra folder of skeleton files (also $LABPIPE_SKELETON_PATH).")
@_fail_cleanly
def skeletons(files: tuple[Path, ...], extra: tuple[Path, ...]) -> None:
    """List the skeletons labpipe knows, or validate skeleton files.

    Without FILES, lists every definition on the search path (given
    folders, $LABPIPE_SKELETON_PATH, then the built-ins) and checks each.
    With FILES, validates those. Exit status 1 if any is invalid.

    \b
    Example:
      labpipe skeletons
      labpipe skeletons my_rat.toml
    """
    from labpipe.errors import SkeletonError
    from labpipe.skeleton import Skeleton, skeleton_files
    from labpipe.summary import describe_skeleton

    targets = list(files) if files else skeleton_files(extra)
    bad = 0
    for f in targets:
        try:
            sk = Skeleton.from_file(f)
        except SkeletonError as exc:
            bad += 1
            click.echo(f"INVALID {exc}")
            continue
        click.echo(f"ok      {describe_skeleton(sk)}  [{f}]")
    if bad:
        raise LabpipeError(f"{bad} of {len(targets)} skeleton files are invalid")


@main.command()
@click.option("--out", "out_dir", type=click.Path(path_type=Path), default=Path("labpipe-demo"), show_default=True,
              help="Folder for the demo's outputs.")
@_fail_cleanly
def demo(out_dir: Path) -> None:
    """Run the pipeline on the sample data shipped inside labpipe.

    Ingests a Lie-X mouse and fish recording (MIT licence, see
    labpipe/data/README.md), fits both to their skeletons, writes the
    sessions to OUT and prints a summary of each.

    \b
    Example:
      labpipe demo --out /tmp/demo
    """
    from labpipe.demo import run_demo

    for line in run_demo(out_dir):
        click.echo(line)


@main.command("clean")
@click.argument("session_file", metavar="SESSION", type=click.Path(path_type=Path))
@click.option("-o", "--output", type=click.Path(path_type=Path), help="Write here instead of updating SESSION in place.")
@click.option("--confidence", type=float, help="Drop points whose confidence is below this (in the tracker's own scale).")
@click.option("--max-speed", type=float, help="Reject points moving faster than this (session units per second).")
@click.option("--max-gap", type=int, help="Interpolate gaps of at most this many frames.")
@click.option("--median", "median_window", type=int, help="Median filter of this (odd) window, in frames.")
@click.option("--savgol", help="Savitzky-Golay filter WINDOW:ORDER, e.g. 7:2.")
@click.option("--steps", "steps_file", type=click.Path(path_type=Path),
              help="A TOML file with [[steps]] tables (step = confidence|jumps|interpolate|median|savgol, and its parameters), run in its order.")
@_fail_cleanly
def clean_cmd(session_file: Path, output: Path | None, confidence: float | None, max_speed: float | None,
              max_gap: int | None, median_window: int | None, savgol: str | None, steps_file: Path | None) -> None:
    """Clean a session: confidence threshold, jump rejection, gap filling, smoothing.

    Flags run in this order: --confidence, --max-speed, --max-gap, --median,
    --savgol. Every step and its parameters go into the session's provenance
    with the number of points it changed, which is printed too.

    \b
    Example:
      labpipe clean mouse.h5 --confidence 0.6 --max-speed 800 --max-gap 5 --median 5
      labpipe clean mouse.h5 --steps cleaning.toml -o mouse_clean.h5
    """
    import tomllib

    from labpipe.clean import clean_session
    from labpipe.session import read_session, write_session

    steps: list[dict] = []
    if steps_file is not None:
        try:
            steps = list(tomllib.loads(steps_file.read_text()).get("steps", []))
        except (OSError, tomllib.TOMLDecodeError) as exc:
            raise LabpipeError(f"{steps_file}: cannot read cleaning steps ({exc})") from None
    if confidence is not None:
        steps.append({"step": "confidence", "threshold": confidence})
    if max_speed is not None:
        steps.append({"step": "jumps", "max_speed": max_speed})
    if max_gap is not None:
        steps.append({"step": "interpolate", "max_gap": max_gap})
    if median_window is not None:
        steps.append({"step": "median", "window": median_window})
    if savgol is not None:
        window, _, order = savgol.partition(":")
        try:
            steps.append({"step": "savgol", "window": int(window), "order": int(order or 2)})
        except ValueError:
            raise click.BadParameter(f"{savgol!r}: expected WINDOW:ORDER such as 7:2", param_hint="--savgol") from None
    if not steps:
        raise click.UsageError("no cleaning step given (see --help)")
    session = read_session(session_file)
    cleaned = clean_session(session, steps)
    out = output or session_file
    write_session(cleaned, out)
    for entry in cleaned.provenance[len(session.provenance):]:
        counts = {k: v for k, v in entry.items()
                  if k.startswith("points") or k in ("reanchored", "max_change", "mean_change")}
        click.echo(f"{entry['step']}: " + ", ".join(f"{k} {v}" for k, v in counts.items()))
    click.echo(f"{out}: written")


@main.command("lift")
@click.argument("session_file", metavar="SESSION", type=click.Path(path_type=Path))
@click.option("--depth", "depth_source", required=True, type=click.Path(path_type=Path),
              help="Depth frames: a folder of 16-bit PNGs, a .npy or .h5 stack, or a depth video.")
@click.option("--rig", required=True, type=click.Path(path_type=Path), help="Rig or calibration TOML with the camera(s).")
@click.option("--camera", help="Camera of the 2-D keypoints (default: the only camera in the rig).")
@click.option("--depth-camera", help="Camera the depth is registered to, if not the keypoints' camera.")
@click.option("--depth-scale", type=float, default=0.001, show_default=True, help="Metres per stored depth unit.")
@click.option("--patch", type=int, default=5, show_default=True, help="Side of the depth patch sampled around each keypoint (px).")
@click.option("--min-depth", type=float, default=0.0, show_default=True, help="Nearer depths (mm) count as missing.")
@click.option("--max-depth", type=float, default=float("inf"), help="Farther depths (mm) count as missing.")
@click.option("--frame", "frame", type=click.Choice(["camera", "world"]), default="camera", show_default=True)
@click.option("--surface-offset", type=float, default=0.0, show_default=True, help="mm to push points behind the seen surface (about a body radius).")
@click.option("--dataset", help="Dataset name in an .h5 depth stack.")
@click.option("-o", "--output", type=click.Path(path_type=Path), required=True)
@_fail_cleanly
def lift_cmd(session_file: Path, depth_source: Path, rig: Path, camera: str | None, depth_camera: str | None,
             depth_scale: float, patch: int, min_depth: float, max_depth: float, frame: str,
             surface_offset: float, dataset: str | None, output: Path) -> None:
    """Lift 2-D keypoints to 3-D millimetres with depth frames and the camera's calibration.

    Samples depth robustly in a patch around each undistorted keypoint (0
    and out-of-range depth are missing), back-projects with the intrinsics,
    and handles depth registered to another camera when the rig gives it.

    \b
    Example:
      labpipe lift mouse2d.h5 --depth depth_pngs/ --rig rig.toml -o mouse3d.h5
    """
    from labpipe.camera import load_cameras
    from labpipe.lift import lift_with_depth
    from labpipe.session import read_session, write_session

    cams = load_cameras(rig)

    def pick(name: str | None, what: str):
        if name is None:
            if len(cams) != 1:
                raise LabpipeError(f"{rig}: holds cameras {', '.join(cams)}; choose the {what} with --{what.replace(' ', '-')}")
            return next(iter(cams.values()))
        if name not in cams:
            raise LabpipeError(f"{rig}: no camera {name!r} (it has {', '.join(cams)})")
        return cams[name]

    cam = pick(camera, "camera")
    dcam = cams[depth_camera] if depth_camera else None
    if depth_camera and depth_camera not in cams:
        raise LabpipeError(f"{rig}: no camera {depth_camera!r} (it has {', '.join(cams)})")
    lifted = lift_with_depth(read_session(session_file), depth_source, cam, depth_scale=depth_scale, patch=patch,
                             min_depth=min_depth, max_depth=max_depth, depth_camera=dcam, frame=frame,
                             surface_offset=surface_offset, dataset=dataset)
    write_session(lifted, output)
    click.echo(f"{output}: {lifted.n_frames} frames lifted to 3-D ({lifted.units}, {frame} frame)")


@main.command("export")
@click.argument("session_file", metavar="SESSION", type=click.Path(path_type=Path))
@click.option("--nwb", "nwb_out", type=click.Path(path_type=Path), required=True, help="NWB file to write (ndx-pose).")
@_fail_cleanly
def export_cmd(session_file: Path, nwb_out: Path) -> None:
    """Export a session to another tool's format (NWB with ndx-pose).

    \b
    Example:
      labpipe export mouse.h5 --nwb mouse.nwb
    """
    from labpipe.io.nwb import write_nwb
    from labpipe.session import read_session

    write_nwb(read_session(session_file), nwb_out)
    click.echo(f"{nwb_out}: written")


def _named_paths(items: tuple[str, ...], option: str) -> dict[str, Path]:
    """NAME=PATH pairs of a repeated option, in the order given."""
    out: dict[str, Path] = {}
    for item in items:
        name, sep, path = item.partition("=")
        if not sep or not name or not path:
            raise click.BadParameter(f"{item!r}: expected NAME=PATH", param_hint=option)
        if name in out:
            raise click.BadParameter(f"camera {name!r} given twice", param_hint=option)
        out[name] = Path(path)
    return out


@main.command("calibrate")
@click.option("--board", "board_file", required=True, type=click.Path(path_type=Path),
              help="Board TOML (Anipose/sleap-anipose board.toml: board_x, board_y, square_length, marker_length, marker_bits, dict_size).")
@click.option("--camera", "cameras", multiple=True, required=True, metavar="NAME=PATH",
              help="A camera and its calibration images (a folder or a list via repeated option) or video; repeat per camera.")
@click.option("-o", "--output", type=click.Path(path_type=Path), required=True, help="Calibration TOML to write (Anipose layout).")
@click.option("--reference", help="Camera whose frame is the world frame (default: the first).")
@click.option("--frame-step", type=int, default=1, show_default=True, help="Use every k-th image or video frame.")
@_fail_cleanly
def calibrate_cmd(board_file: Path, cameras: tuple[str, ...], output: Path, reference: str | None, frame_step: int) -> None:
    """Calibrate synchronised cameras from ChArUco board images or videos.

    Detects the board (OpenCV contrib's aruco), solves each camera's
    intrinsics and distortion, then all extrinsics in one world frame with a
    joint bundle adjustment. Images of different cameras are matched by the
    -<index> at the end of their file names (frame numbers for videos).
    Writes Anipose's calibration.toml layout, which rig files and Anipose read.

    \b
    Example:
      labpipe calibrate --board board.toml --camera back=back/calibration_images \\
          --camera side=side/calibration_images -o calibration.toml
    """
    from labpipe.lift.calibrate import Board, calibrate, write_calibration

    board = Board.from_toml(board_file)
    sources = _named_paths(cameras, "--camera")
    cams, report = calibrate(sources, board, reference=reference, frame_step=frame_step)
    write_calibration(cams, output, report)
    click.echo(report.summary())
    click.echo(f"{output}: {len(cams)} cameras written")


@main.command("triangulate")
@click.option("--rig", required=True, type=click.Path(path_type=Path), help="Calibration or rig TOML with the cameras.")
@click.option("--view", "views", multiple=True, required=True, metavar="CAMERA=TRACKS",
              help="2-D tracks of one camera (any format ingest reads, or a session); repeat per camera (>= 2).")
@click.option("-o", "--output", type=click.Path(path_type=Path), required=True, help="3-D session file to write.")
@click.option("--min-cameras", type=int, default=2, show_default=True, help="Fewest views a 3-D point needs.")
@click.option("--max-reprojection-px", type=float, default=15.0, show_default=True,
              help="Views whose reprojection error exceeds this are dropped from a point.")
@click.option("--min-confidence", type=float, help="Ignore 2-D points below this confidence (tracker's own scale).")
@_fail_cleanly
def triangulate_cmd(rig: Path, views: tuple[str, ...], output: Path, min_cameras: int,
                    max_reprojection_px: float, min_confidence: float | None) -> None:
    """Lift synchronised 2-D tracks of two or more calibrated cameras to 3-D (mm).

    Undistorts, triangulates linearly, drops views that do not agree, and
    keeps each point's reprojection error and number of cameras used.

    \b
    Example:
      labpipe triangulate --rig calibration.toml --view back=back.analysis.h5 \\
          --view top=top.analysis.h5 --view side=side.analysis.h5 -o mouse3d.h5
    """
    from labpipe.camera import load_cameras
    from labpipe.io import read
    from labpipe.lift.triangulate import triangulate
    from labpipe.session import write_session

    sessions = {name: read(path) for name, path in _named_paths(views, "--view").items()}
    if len(sessions) < 2:
        raise click.UsageError("give at least two --view CAMERA=TRACKS")
    result = triangulate(sessions, load_cameras(rig), min_cameras=min_cameras,
                         max_reprojection_px=max_reprojection_px, min_confidence=min_confidence)
    write_session(result, output)
    err = result.extras.get("reprojection_error")
    med = float(np.nanmedian(err)) if err is not None and np.isfinite(err).any() else float("nan")
    click.echo(f"{output}: {result.n_frames} frames x {result.n_joints} points in 3-D; median reprojection error {med:.2f} px")


def _parse_overrides(items: tuple[str, ...]) -> dict:
    """``section.key=value`` pairs, values parsed as TOML scalars."""
    import tomllib

    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or "." not in key:
            raise click.BadParameter(f"{item!r}: expected section.key=value", param_hint="--set")
        try:
            out[key.strip()] = tomllib.loads(f"v = {value}")["v"]
        except tomllib.TOMLDecodeError:
            out[key.strip()] = value
    return out


class _Bar:
    """A progress line with the running losses; silent when quiet or not on a terminal."""

    def __init__(self, quiet: bool) -> None:
        self.on = not quiet and sys.stderr.isatty()

    def __call__(self, epoch: int, it: int, total: int, train_loss: float, val: float | None) -> None:
        if not self.on:
            return
        width = 30
        done = int(width * it / total)
        v = f"{val:.4g}" if val is not None else "-"
        click.echo(f"\repoch {epoch + 1} [{'#' * done}{'.' * (width - done)}] train {train_loss:.4g}  val {v}   ",
                   err=True, nl=it == total)


@main.command("train")
@click.argument("experiment", type=click.Path(path_type=Path))
@click.option("-o", "--output", type=click.Path(path_type=Path), help="Bundle folder (default: runs/<experiment name>).")
@click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), help="Override the experiment's device.")
@click.option("--resume", is_flag=True, help="Continue an interrupted run from its last checkpoint.")
@click.option("--set", "overrides", multiple=True, metavar="SECTION.KEY=VALUE", help="Override an experiment value.")
@click.option("--quiet", is_flag=True, help="No progress bar.")
@_fail_cleanly
def train_cmd(experiment: Path, output: Path | None, device: str | None, resume: bool,
              overrides: tuple[str, ...], quiet: bool) -> None:
    """Train the forecaster an experiment file describes; write a model bundle.

    Checkpoints after every epoch; validation windows come from the
    training subjects, never the test subject. Ends by evaluating on the
    test windows and printing the error table.

    \b
    Example:
      labpipe train experiments/mouse_hmr.toml -o runs/mouse_hmr
      labpipe train experiments/mouse_hmr.toml --resume --set training.max_epochs=80
    """
    from labpipe.evaluate import format_table
    from labpipe.experiment import load_experiment
    from labpipe.runner import run_experiment

    exp = load_experiment(experiment, _parse_overrides(overrides))
    out = output or Path("runs") / exp.name
    run = run_experiment(exp, out, device=device, resume=resume, progress=_Bar(quiet))
    for metric in next(iter(run.results.values())):
        click.echo(format_table(run.results, run.data.fps, metric, title=f"{exp.name}: {metric}"))
        click.echo("")
    t = run.training
    click.echo(f"{run.bundle_path}: {exp.kind}, best epoch {t.best_epoch + 1 if t.curve else '-'}, "
               f"{t.wall_s:.1f} s, {t.windows_per_s:.0f} windows/s")


@main.command("evaluate")
@click.argument("experiment", type=click.Path(path_type=Path))
@click.option("--bundle", "bundle_dir", type=click.Path(path_type=Path), help="A trained bundle to evaluate.")
@click.option("--model", "kind", help="Instead of a bundle: a non-learned model kind (zero_velocity, constant_velocity, kalman).")
@click.option("--json", "json_out", type=click.Path(path_type=Path), help="Also write the per-frame errors as JSON.")
@click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default="cpu", show_default=True)
@_fail_cleanly
def evaluate_cmd(experiment: Path, bundle_dir: Path | None, kind: str | None, json_out: Path | None, device: str) -> None:
    """Print error tables of a model on an experiment's test windows.

    Errors at 80, 160, 320, 400, 560, 640, 720 and 1000 ms for every test
    group and metric (the protocol's and physical ones).

    \b
    Example:
      labpipe evaluate experiments/h36m.toml --model zero_velocity
      labpipe evaluate experiments/mouse_hmr.toml --bundle runs/mouse_hmr --json errors.json
    """
    import json

    from labpipe.bundle import load_bundle
    from labpipe.datasets import build_data
    from labpipe.evaluate import evaluate_model, format_table
    from labpipe.experiment import load_experiment
    from labpipe.models import MODEL_KINDS, build_model

    if (bundle_dir is None) == (kind is None):
        raise click.UsageError("give exactly one of --bundle or --model")
    exp = load_experiment(experiment)
    data = build_data(exp)
    if bundle_dir is not None:
        model = load_bundle(bundle_dir).build(device)
        name = str(bundle_dir)
    else:
        if kind not in MODEL_KINDS:
            raise click.BadParameter(f"{kind!r} is not a model kind ({', '.join(MODEL_KINDS)})", param_hint="--model")
        model = build_model(kind, input_size=data.input_size)
        if getattr(model, "trainable", False):
            raise LabpipeError(f"--model {kind} must be trained first (labpipe train); give its --bundle")
        name = kind
    results = evaluate_model(model, data, exp.windows.input, exp.windows.test_output, device)
    for metric in next(iter(results.values())):
        click.echo(format_table(results, data.fps, metric, title=f"{name} on {exp.name}: {metric}"))
        click.echo("")
    if json_out:
        from labpipe.session import atomic_write

        atomic_write(json_out, lambda tmp: tmp.write_text(json.dumps({"model": name, "fps": data.fps, "results": results}, indent=1)))


@main.command("ensemble")
@click.argument("bundles", metavar="BUNDLE...", nargs=-1, required=True, type=click.Path(path_type=Path))
@click.option("-o", "--output", type=click.Path(path_type=Path), required=True, help="Folder of the ensemble bundle.")
@click.option("--overwrite", is_flag=True, help="Replace a bundle already in OUTPUT.")
@_fail_cleanly
def ensemble_cmd(bundles: tuple[Path, ...], output: Path, overwrite: bool) -> None:
    """Combine trained bundles into one that forecasts their mean.

    The members (two or more, for example one experiment trained with
    several seeds) must share features, skeleton, frame rate and observed
    window. The result is a bundle like any other: evaluate, predict, live
    and batch take it.

    \b
    Example:
      labpipe ensemble runs/h36m_seed1 runs/h36m_seed2 runs/h36m_seed3 -o runs/h36m_ensemble
      labpipe evaluate experiments/h36m.toml --bundle runs/h36m_ensemble
    """
    from labpipe.ensemble import write_ensemble

    out = write_ensemble(bundles, output, overwrite=overwrite)
    click.echo(f"{out}: ensemble of {len(bundles)} bundles")


@main.command("predict")
@click.argument("bundle_dir", metavar="BUNDLE", type=click.Path(path_type=Path))
@click.argument("session_file", metavar="SESSION", type=click.Path(path_type=Path))
@click.option("-o", "--output", type=click.Path(path_type=Path), required=True, help="Prediction file to write (.h5).")
@click.option("--horizon-ms", type=click.FloatRange(min=0, min_open=True), default=400, show_default=True,
              help="How far ahead to predict, in milliseconds.")
@click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default="cpu", show_default=True)
@_fail_cleanly
def predict_cmd(bundle_dir: Path, session_file: Path, output: Path, horizon_ms: float, device: str) -> None:
    """Forecast future poses over a whole session with a trained bundle.

    For every frame with enough history, predicts the next HORIZON-MS of
    poses; writes positions and model outputs to an HDF5 prediction file.

    \b
    Example:
      labpipe predict runs/mouse_hmr mouse_S2.h5 -o mouse_S2_pred.h5 --horizon-ms 400
    """
    from labpipe.bundle import load_bundle
    from labpipe.predict import predict_session
    from labpipe.prediction import write_prediction
    from labpipe.session import read_session
    from labpipe.train import pick_device

    bundle = load_bundle(bundle_dir)
    session = read_session(session_file)
    pred = predict_session(bundle, session, horizon_ms, str(session_file), device=str(pick_device(device)))
    write_prediction(pred, output, str(bundle_dir), str(session_file))
    click.echo(f"{output}: {len(pred.frame_index)} forecasts x {len(pred.horizon_s)} frames "
               f"({pred.horizon_s[-1] * 1000:.0f} ms ahead at {pred.fps:g} fps)")


def _rate(value: str | None) -> float | None:
    if value in (None, "fast"):
        return None
    try:
        rate = float(value)
    except ValueError:
        raise click.BadParameter(f"expected 'real', 'fast' or frames per second, got {value!r}") from None
    if not rate > 0:
        raise click.BadParameter("frames per second must be > 0")
    return rate


@main.command("live")
@click.option("--rig", "rig_file", type=click.Path(path_type=Path), required=True,
              help="Rig file: serial port, regions and trigger rules.")
@click.option("--model", "model_dir", type=click.Path(path_type=Path), help="Model bundle to forecast with.")
@click.option("--predictor", type=click.Choice(["model", "kalman", "observed"]), default="model", show_default=True,
              help="What the rules look at: the model's forecast, a Kalman extrapolation, or the observed pose.")
@click.option("--replay", type=click.Path(path_type=Path), help="Replay a session (or any input ingest reads).")
@click.option("--rate", default="real", show_default=True,
              help="Replay pace: 'real' (the session's fps), 'fast' (as fast as the loop goes) or frames/s.")
@click.option("--udp", help="Listen for JSON poses on [HOST:]PORT (localhost unless --allow-remote).")
@click.option("--stdin", "use_stdin", is_flag=True, help="Read poses from stdin, one message per line.")
@click.option("--allow-remote", is_flag=True, help="Allow --udp on an address other than localhost.")
@click.option("--individuals", type=click.IntRange(min=1), default=1, show_default=True,
              help="Animals per pose on --udp/--stdin.")
@click.option("--min-confidence", type=click.FloatRange(0, 1), default=0.0, show_default=True,
              help="Joints with a lower tracker likelihood count as missing.")
@click.option("--port", help="Serial port of the controller (overrides the rig file).")
@click.option("--dry-run", is_flag=True, help="Run without hardware: serial messages are only logged.")
@click.option("--wait-for-port", is_flag=True, help="Wait for an absent serial port instead of failing.")
@click.option("--log", "log_file", type=click.Path(path_type=Path), help="Event log to write (.h5).")
@click.option("--send-pose-ms", type=click.FloatRange(min=0), help="Also send the pose forecast this far ahead, every frame.")
@click.option("--frames", "max_frames", type=click.IntRange(min=1), help="Stop after this many frames.")
@click.option("--evaluate", is_flag=True, help="With --replay: score the rules offline against what happened next.")
@click.option("--latency-ms", type=click.FloatRange(min=0), default=0.0, show_default=True,
              help="With --evaluate: delay added to every firing (the rig's end-to-end latency).")
@_fail_cleanly
def live_cmd(rig_file: Path, model_dir: Path | None, predictor: str, replay: Path | None, rate: str,
             udp: str | None, use_stdin: bool, allow_remote: bool, individuals: int, min_confidence: float,
             port: str | None, dry_run: bool, wait_for_port: bool, log_file: Path | None,
             send_pose_ms: float | None, max_frames: int | None, evaluate: bool, latency_ms: float) -> None:
    """Forecast poses live and trigger the stimulus controller on where the animal will be.

    Reads poses from a replayed session, a UDP socket or stdin; forecasts
    each frame with the model (or Kalman / observed pose, for comparison);
    evaluates the rig's trigger rules; sends commands over the serial port;
    logs every frame, firing, serial message and input problem to HDF5.

    With --evaluate, nothing runs live: the rules are scored on the
    replayed session against what really happened next, for the model, a
    Kalman extrapolation and the observed pose.

    \b
    Example:
      labpipe live --rig rigs/examples/mouse_region.toml --model runs/mouse_hmr --replay mouse_S2.h5 --dry-run
      labpipe live --rig rig.toml --model runs/mouse_hmr --udp 9870 --port /dev/ttyACM0
      labpipe live --rig rig.toml --model runs/mouse_hmr --replay mouse_S2.h5 --evaluate
    """
    from labpipe.live.app import LiveOptions, evaluate_replay, run_live

    if evaluate:
        if replay is None:
            raise click.UsageError("--evaluate needs --replay SESSION")
        table, _ = evaluate_replay(rig_file, model_dir if predictor == "model" else None, replay, latency_ms)
        click.echo(table, nl=False)
        return
    rate_hz = "real" if rate == "real" else _rate(rate)
    opts = LiveOptions(model=model_dir, predictor=predictor, replay=replay, rate_hz=rate_hz, udp=udp,
                       stdin=use_stdin, allow_remote=allow_remote, individuals=individuals, port=port,
                       dry_run=dry_run, wait_for_port=wait_for_port, log=log_file, pose_lead_ms=send_pose_ms,
                       max_frames=max_frames, min_confidence=min_confidence)
    run_live(rig_file, opts, echo=click.echo)


class _BatchProgress:
    """One stderr line over sessions with failures counted live; failures also as their own lines."""

    def __init__(self, quiet: bool) -> None:
        self.quiet = quiet
        self.tty = sys.stderr.isatty()

    def __call__(self, done: int, total: int, failed: int, session: str, error: str | None) -> None:
        if self.quiet:
            return
        if error:
            click.echo(("\r" if self.tty else "") + f"failed: {session}: {error}", err=True)
        if self.tty:
            width = 30
            bar = "#" * (width * done // max(total, 1))
            click.echo(f"\r[{bar:<{width}}] {done}/{total} sessions, {failed} failed ", err=True,
                       nl=done == total)


@main.command("batch")
@click.argument("batch_file", metavar="BATCH.toml", type=click.Path(path_type=Path))
@click.option("-o", "--output", type=click.Path(path_type=Path), help="Output folder (default: the file's output, else runs/<name>).")
@click.option("--workers", type=click.IntRange(min=1), help="Local worker processes (default: one per core).")
@click.option("--scheduler", metavar="ADDRESS", help="Run on this Dask scheduler (tcp://host:8786) instead; needs labpipe[cluster].")
@click.option("--stages", help="Comma-separated subset of the file's stages to run, e.g. ingest,clean.")
@click.option("--retry-failed", is_flag=True, help="Run again stages that failed before on the same inputs.")
@click.option("--set", "overrides", multiple=True, metavar="STAGE.KEY=VALUE", help="Override a [batch] value, e.g. fit.frames=reference.")
@click.option("--quiet", is_flag=True, help="No progress line.")
@_fail_cleanly
def batch_cmd(batch_file: Path, output: Path | None, workers: int | None, scheduler: str | None, stages: str | None,
              retry_failed: bool, overrides: tuple[str, ...], quiet: bool) -> None:
    """Run many sessions through the pipeline: resumable, incremental, in parallel.

    Finds the sessions a batch file names (globs or a session table), runs
    the chosen stages (ingest, clean, lift, fit, train, predict, evaluate)
    for each, and writes sessions/<id>/<stage>.* beside manifest.json and
    report.md. A rerun skips every stage whose inputs, parameters and
    labpipe version are unchanged. A failing session fails alone; the exit
    status is 1 if any failed.

    \b
    Example:
      labpipe batch benchmarks/experiments/batch_liex.toml -o runs/batch_liex
      labpipe batch nightly.toml --workers 2 --set fit.frames=reference
      labpipe batch nightly.toml --scheduler tcp://10.0.0.5:8786 --retry-failed
    """
    from labpipe.batch import load_batch, run_batch
    from labpipe.batch.report import REPORT, format_summary

    only = tuple(s.strip() for s in stages.split(",") if s.strip()) if stages else None
    spec = load_batch(batch_file, _parse_overrides(overrides), output=output, stages=only)
    summary = run_batch(spec, workers=workers, scheduler=scheduler, retry_failed=retry_failed,
                        progress=_BatchProgress(quiet))
    click.echo(format_summary(summary))
    report = spec.output / REPORT
    failed = summary.counts["failed"] + sum(r.failed for r in summary.models.values())
    if failed:
        raise LabpipeError(f"{failed} of {len(summary.results) + len(summary.models)} sessions or models failed; "
                           f"errors in {report}")
    click.echo(f"{report}: written")


def _size(value: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in value.lower().split("x"))
    except ValueError:
        raise click.BadParameter(f"expected WIDTHxHEIGHT in pixels, e.g. 1280x1024, got {value!r}") from None
    if w < 16 or h < 16:
        raise click.BadParameter(f"canvas must be at least 16x16 px, got {value!r}")
    return w, h


@main.command("render")
@click.argument("session_file", metavar="SESSION", type=click.Path(path_type=Path))
@click.option("-o", "--output", type=click.Path(path_type=Path), required=True, help="Video to write (.mp4 or .avi).")
@click.option("--pred", "pred_file", type=click.Path(path_type=Path), help="Prediction file of SESSION (labpipe predict).")
@click.option("--video", type=click.Path(path_type=Path), help="The recording the poses were tracked on.")
@click.option("--rig", "rig_file", type=click.Path(path_type=Path), help="Rig file: regions to outline, cameras for 3-D sessions.")
@click.option("--camera", help="Rig camera to project through (needed when the rig has several).")
@click.option("--view", type=click.Choice(["top", "side", "front", "image"]),
              help="Without video or camera: orthographic view (default top for 3-D, image for 2-D).")
@click.option("--size", default="1280x1024", show_default=True, help="Canvas WIDTHxHEIGHT without video or camera.")
@click.option("--first", type=click.IntRange(min=0), default=0, show_default=True, help="First video frame to write.")
@click.option("--frames", "count", type=click.IntRange(min=1), help="Number of frames to write (default: all).")
@click.option("--offset-s", type=float, default=0.0, show_default=True,
              help="Video time (s) of the session's first frame.")
@click.option("--individual", help="Draw only this track.")
@_fail_cleanly
def render_cmd(session_file: Path, output: Path, pred_file: Path | None, video: Path | None, rig_file: Path | None,
               camera: str | None, view: str | None, size: str, first: int, count: int | None, offset_s: float,
               individual: str | None) -> None:
    """Draw the observed and the forecast skeleton on the recording's video, or on a canvas.

    The observed skeleton is green, the forecast magenta, fading along its
    horizon; the rig's trigger regions are outlined in cyan. 3-D sessions
    are projected through the rig's camera; without a video they are drawn
    from an orthographic view scaled to fit. Video frame i is matched to
    the session frame recorded at i / fps (docs/report.md); a video at
    another frame rate, or shorter than the session, is refused.

    \b
    Example:
      labpipe render mouse.h5 --pred mouse_pred.h5 --rig rigs/examples/mouse_region.toml -o mouse.mp4
      labpipe render dlc.h5 --video m3v1.mp4 -o overlay.mp4
    """
    from labpipe.render import RenderRequest, render_files

    req = RenderRequest(session=session_file, output=output, prediction=pred_file, video=video, rig=rig_file,
                        camera=camera, view=view, size=_size(size), first=first, count=count, offset_s=offset_s,
                        individual=individual)
    res = render_files(req)
    click.echo(f"{res.path}: {res.n_frames} frames {res.size[0]}x{res.size[1]} at {res.fps:g} fps, "
               f"{res.posed_frames} with a pose, {res.forecast_frames} with a forecast "
               f"({res.n_frames / max(res.seconds, 1e-9):.0f} frames/s)")


@main.command("report")
@click.argument("inputs", metavar="INPUT...", nargs=-1, required=True, type=click.Path(path_type=Path))
@click.option("-o", "--output", type=click.Path(path_type=Path), required=True, help="HTML file to write.")
@click.option("--rig", "rig_file", type=click.Path(path_type=Path), help="Rig file: score its trigger rules on each session.")
@click.option("--benchmarks", type=click.Path(path_type=Path),
              help="docs/benchmarks.md, for the paper's numbers [default: ./docs/benchmarks.md when it exists].")
@click.option("--title", default="labpipe report", show_default=True, help="Heading of the report.")
@click.option("--joint", "joints", multiple=True, help="Joint whose trajectory to plot (repeatable; default: the busiest).")
@_fail_cleanly
def report_cmd(inputs: tuple[Path, ...], output: Path, rig_file: Path | None, benchmarks: Path | None, title: str,
               joints: tuple[str, ...]) -> None:
    """Write one self-contained HTML report of sessions, predictions and model bundles.

    INPUT are session files, prediction files (labpipe predict), bundle
    folders (with model.json) or folders holding any of them (a batch's
    output). The report has the data summary, cleaning steps, fit
    residuals, the bundles' test errors beside the paper's, each
    prediction's errors against zero- and constant-velocity baselines with
    figures, training curves and, with --rig, the trigger evaluation.
    Figures are embedded: the file opens offline, alone.

    \b
    Example:
      labpipe report runs/mouse_hmr_canonical S2.h5 S2_pred.h5 --rig rigs/examples/mouse_region.toml -o S2.html
    """
    from labpipe.report import collect_inputs, write_report

    if benchmarks is None and Path("docs/benchmarks.md").is_file():
        benchmarks = Path("docs/benchmarks.md")
    found = collect_inputs(inputs, rig=rig_file, benchmarks=benchmarks, title=title, joints=joints)
    path = write_report(found, output)
    click.echo(f"{path}: {len(found.sessions)} session(s), {len(found.predictions)} prediction file(s), "
               f"{len(found.bundles)} bundle(s) ({path.stat().st_size / 1e6:.1f} MB, self-contained)")


if __name__ == "__main__":  # pragma: no cover
    main()
