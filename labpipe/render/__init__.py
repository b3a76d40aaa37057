"""Overlay videos of observed and forecast skeletons (``labpipe render``).

Modules
-------
:mod:`~labpipe.render.views`
    Session points -> pixels: a calibrated camera, the video's own pixels,
    or an orthographic canvas.
:mod:`~labpipe.render.draw`
    OpenCV drawing of poses, fading forecasts and rig regions (BGR, in place).
:mod:`~labpipe.render.video`
    Frame alignment with a video, decode -> draw -> encode, atomic output.
:mod:`~labpipe.render.predictions`
    Prediction files read back, matched to session frames and scored;
    zero- and constant-velocity baselines.
:mod:`~labpipe.render.files`
    From file names to a video (what the command line calls).
"""

from labpipe.render.draw import Style
from labpipe.render.files import RenderRequest, render_files
from labpipe.prediction import read_prediction
from labpipe.render.predictions import baseline_prediction, prediction_errors
from labpipe.render.video import RenderResult, VideoInfo, frame_map, probe_video, render_overlay
from labpipe.render.views import CameraView, OrthoView, PixelView, fit_ortho

__all__ = [
    "CameraView", "OrthoView", "PixelView", "RenderRequest", "RenderResult", "Style", "VideoInfo",
    "baseline_prediction", "fit_ortho", "frame_map", "prediction_errors", "probe_video", "read_prediction",
    "render_files", "render_overlay",
]
