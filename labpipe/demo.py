"""The demo pipeline on the shipped sample data: ingest -> fit -> summary -> forecast -> video and report.

After ingesting and fitting both samples, the demo forecasts the mouse with
the constant-velocity baseline (no trained model ships with labpipe; the
report sets it beside the zero-velocity baseline), writes that prediction
file, a short overlay video of the mouse seen from above with the forecast
fading along its 400 ms horizon, and an HTML report of both sessions.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path
from typing import Iterator

from labpipe.fit import fit_session
from labpipe.io import read
from labpipe.session import write_session
from labpipe.summary import describe_session

#: (sample file in labpipe/data, skeleton) pairs the demo runs.
SAMPLES = (("liex_mouse_S2.txt", "liex-mouse"), ("liex_fish_S6_first600.txt", "liex-fish"))
#: The overlay video: frames of the mouse sample (5 s at 25 fps) and canvas size.
VIDEO_FRAMES = 125
VIDEO_SIZE = (640, 512)
HORIZON_FRAMES = 10  # 400 ms at 25 fps


def sample_path(name: str) -> Path:
    """Path of a sample file shipped in ``labpipe/data``."""
    return Path(str(resources.files("labpipe.data").joinpath(name)))


def run_demo(out_dir: Path) -> Iterator[str]:
    """Ingest and fit each sample, write its session, a forecast, a video and a report; yield report lines."""
    out_dir.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    sessions = {}
    for name, skeleton in SAMPLES:
        src = sample_path(name)
        session = fit_session(read(src, "liex", skeleton=skeleton))
        out = out_dir / (Path(name).stem + ".h5")
        write_session(session, out)
        written.append(out)
        sessions[out] = session
        yield f"== {name} -> {out}"
        yield describe_session(session, str(out))
        yield ""
    mouse = written[0]
    yield from _forecast_video_report(sessions[mouse], mouse, written, out_dir)
    yield f"Sessions written to {out_dir.resolve()}; inspect one with: labpipe info {out_dir / 'liex_mouse_S2.h5'}"


def _forecast_video_report(session, session_path: Path, sessions: list[Path], out_dir: Path) -> Iterator[str]:
    """The mouse's baseline forecast, its overlay video and the HTML report of every demo session."""
    from labpipe.render import baseline_prediction, fit_ortho, render_overlay
    from labpipe.prediction import write_prediction
    from labpipe.report import collect_inputs, write_report

    pred = baseline_prediction(session, "constant_velocity", HORIZON_FRAMES)
    pred_path = write_prediction(pred, out_dir / f"{session_path.stem}_constant_velocity.h5",
                                 "constant_velocity", str(session_path))
    view = fit_ortho(session.keypoints[:VIDEO_FRAMES], "top", VIDEO_SIZE)
    video = render_overlay(session, out_dir / f"{session_path.stem}_overlay.mp4", view, prediction=pred,
                           frames=slice(0, VIDEO_FRAMES))
    report = write_report(collect_inputs([*sessions, pred_path], title="labpipe demo"), out_dir / "report.html")
    yield f"forecast: {pred_path} (constant velocity, {HORIZON_FRAMES} frames ahead)"
    yield (f"video:    {video.path} ({video.n_frames} frames {video.size[0]}x{video.size[1]}, observed green, "
           "forecast magenta)")
    yield f"report:   {report} (self-contained HTML)"
    yield ""
