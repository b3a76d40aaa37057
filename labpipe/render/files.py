"""From file names to an overlay video: what ``labpipe render`` calls.

How the picture is chosen (:func:`choose_projector`):

============================  ==========================================
session, video                projector
============================  ==========================================
2-D (px), video               the keypoints are the video's pixels
3-D, video                    the rig's camera (``camera`` names it when
                              the rig has several)
3-D, no video, ``camera``     that camera, on a canvas of its image size
no video                      orthographic ``view`` fitted to the frames drawn
============================  ==========================================
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from labpipe.errors import InputError, LabpipeError
from labpipe.render.draw import Style
from labpipe.prediction import read_prediction
from labpipe.render.video import RenderResult, probe_video, render_overlay
from labpipe.render.views import CameraView, PixelView, Projector, fit_ortho
from labpipe.session import Session, read_session


@dataclass(frozen=True)
class RenderRequest:
    """The options of one ``labpipe render`` run.

    Attributes
    ----------
    session, output
        Session file to draw and video file to write (``.mp4``/``.avi``).
    prediction
        A prediction file of that session (``labpipe predict``), or ``None``.
    video
        The recording the poses belong to, or ``None`` for a canvas.
    rig
        Rig file: its regions are outlined, its ``[cameras]`` project 3-D sessions.
    camera
        Which rig camera to use (needed when the rig has several).
    view
        Orthographic view without video (``top``, ``side``, ``front``, ``image``);
        default ``top`` for 3-D, ``image`` for 2-D sessions.
    size
        Canvas ``(width, height)`` without video or camera.
    first, count
        Video frames to write: ``count`` frames (default all) from ``first``.
    offset_s
        Video time of the session's first frame.
    individual
        Draw only this track (name), default all.
    """

    session: Path
    output: Path
    prediction: Path | None = None
    video: Path | None = None
    rig: Path | None = None
    camera: str | None = None
    view: str | None = None
    size: tuple[int, int] = (1280, 1024)
    first: int = 0
    count: int | None = None
    offset_s: float = 0.0
    individual: str | None = None


def _pick_camera(rig, name: str | None, rig_path: Path):
    cams = dict(rig.cameras)
    if not cams:
        raise InputError(rig_path, "has no [cameras.<name>] table: a 3-D session needs a camera to be drawn on video")
    if name is None:
        if len(cams) > 1:
            raise InputError(rig_path, f"has {len(cams)} cameras ({', '.join(cams)}): say which with --camera")
        return next(iter(cams.values()))
    if name not in cams:
        raise InputError(rig_path, f"has no camera {name!r} (cameras: {', '.join(cams)})")
    return cams[name]


def choose_projector(session: Session, req: RenderRequest, rig=None) -> Projector:
    """The projector the module docstring's table prescribes, or a clear error."""
    if req.video is not None:
        info = probe_video(req.video)
        if session.n_dims == 2:
            if session.units != "px":
                raise InputError(req.session, f"2-D keypoints in {session.units}, not px: they cannot be drawn on "
                                              "the video as they are")
            return PixelView(info.size)
        if rig is None:
            raise InputError(req.session, "a 3-D session needs --rig with the video's camera to be drawn on video")
        return CameraView(_pick_camera(rig, req.camera, req.rig))
    if req.camera is not None:
        if rig is None:
            raise LabpipeError("--camera needs --rig (the rig file holds the cameras)")
        if session.n_dims != 3:
            raise InputError(req.session, "a camera projects 3-D sessions; this one is 2-D")
        return CameraView(_pick_camera(rig, req.camera, req.rig))
    view = req.view or ("top" if session.n_dims == 3 else "image")
    # Fit the frames being drawn, not the whole recording: a short clip fills the canvas.
    shown = session.keypoints[req.first : None if req.count is None else req.first + req.count]
    return fit_ortho(shown if np.isfinite(shown).any() else session.keypoints, view, req.size)


def render_files(req: RenderRequest, style: Style | None = None) -> RenderResult:
    """Read the files of ``req``, check they belong together, and write the overlay video."""
    from labpipe.rig import load_rig

    session = read_session(req.session)
    if req.individual is not None:
        session = session.select_individual(req.individual)
    rig = load_rig(req.rig) if req.rig is not None else None
    if rig is not None and rig.units is not None and rig.units != session.units:
        raise InputError(req.rig, f"regions are in {rig.units}, the session {req.session} is in {session.units}")
    pred = read_prediction(req.prediction) if req.prediction is not None else None
    if pred is not None and req.individual is not None:
        raise LabpipeError("--individual with --pred is not supported: predictions hold every track")
    project = choose_projector(session, req, rig)
    frames = slice(req.first, None if req.count is None else req.first + req.count)
    return render_overlay(session, req.output, project, prediction=pred, video=req.video,
                          regions=tuple(rig.regions.values()) if rig is not None else (), style=style,
                          frames=frames, offset_s=req.offset_s, session_source=str(req.session),
                          prediction_source=str(req.prediction))
