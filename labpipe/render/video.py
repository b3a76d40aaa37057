"""Overlay videos: decode the recording (or paint a canvas), draw, encode.

Alignment rule
--------------
A video is taken to run at a constant frame rate ``fps_v`` (what
``cv2.CAP_PROP_FPS`` reports): video frame ``i`` shows time ``i / fps_v``
seconds after the first frame. Session frame ``k`` was recorded at
``timestamps[k]`` (seconds from its first frame, :class:`~labpipe.session.Session`),
shifted by ``offset_s`` when the tracking started later than the video.
Video frame ``i`` gets the session frame nearest in time when it is within
half a video frame, and no pose otherwise (frames the tracker dropped stay
undrawn rather than showing a neighbour's pose). Pose files that come from
tracking the same video (DeepLabCut, SLEAP ...) have one row per video
frame, so this is the identity there.

Two mismatches are refused, naming the video: a frame rate other than the
session's (by more than 0.1 %; the session was tracked on another file or
resampled), and a session that lasts longer than the video (more poses than
frames to put them on). A video longer than the session is accepted; its
frames past the session's end are drawn without a pose.

Output
------
The container follows the output's suffix: ``.mp4`` with the ``mp4v``
codec (MPEG-4 part 2, which every OpenCV build with FFmpeg can write;
H.264 needs an encoder this build does not have) or ``.avi`` with ``MJPG``.
The file is written under a temporary name and renamed when complete
(:func:`labpipe.session.atomic_write`), so a failure never leaves a
truncated video under the name asked for.
"""

from __future__ import annotations

import math
import os
import queue
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator, Sequence

import cv2
import numpy as np
from numpy.typing import NDArray

from labpipe.errors import InputError, LabpipeError
from labpipe.prediction import Prediction
from labpipe.render.draw import PoseGeometry, Style, draw_forecast, draw_geometry, draw_label, draw_outlines, \
    ghost_steps, pose_geometry, region_outlines
from labpipe.render.predictions import check_matches, placed_positions, rows_by_frame
from labpipe.render.views import Projector
from labpipe.session import Session, atomic_write

#: Output suffix -> fourcc OpenCV's FFmpeg backend writes without extra codecs.
CODECS = {".mp4": "mp4v", ".avi": "MJPG"}
FPS_TOLERANCE = 1e-3


@dataclass(frozen=True)
class VideoInfo:
    """What OpenCV says about a video file.

    Attributes
    ----------
    path
        The file.
    fps
        Frames per second (``CAP_PROP_FPS``).
    n_frames
        Frame count from the container (``CAP_PROP_FRAME_COUNT``; exact for
        the files OpenCV itself writes, an estimate for some others).
    size
        ``(width, height)`` in px.
    """

    path: Path
    fps: float
    n_frames: int
    size: tuple[int, int]


def probe_video(path: str | Path) -> VideoInfo:
    """Open a video and read its frame rate, frame count and size.

    Raises
    ------
    InputError
        The file is missing, OpenCV cannot decode it, or it reports no frame rate.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "no such video file")
    cap = cv2.VideoCapture(str(path))
    try:
        if not cap.isOpened():
            raise InputError(path, "OpenCV cannot open this video (unknown container or codec)")
        fps = float(cap.get(cv2.CAP_PROP_FPS))
        n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
        size = (int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT)))
    finally:
        cap.release()
    if not (math.isfinite(fps) and fps > 0):
        raise InputError(path, f"the video reports no frame rate (fps {fps!r}); re-encode it with a constant rate")
    if n <= 0 or min(size) <= 0:
        raise InputError(path, f"the video reports {n} frames of {size[0]}x{size[1]} px")
    return VideoInfo(path, fps, n, size)


def frame_map(timestamps: NDArray[np.float64], session_fps: float, video: VideoInfo,
              offset_s: float = 0.0, source: str = "<session>") -> NDArray[np.int64]:
    """Session frame to draw on each video frame, -1 for none (module docstring, "Alignment rule").

    Parameters
    ----------
    timestamps : (T,)
        Session frame times, seconds from its first frame.
    session_fps
        The session's nominal rate.
    video
        The video's :class:`VideoInfo`.
    offset_s
        Video time of the session's first frame (> 0: tracking began later).

    Returns
    -------
    (video.n_frames,) int64
    """
    if abs(video.fps - session_fps) > FPS_TOLERANCE * session_fps:
        raise InputError(video.path, f"video at {video.fps:g} fps, session {source} at {session_fps:g} fps: "
                                     "the poses were not tracked on this video (or were resampled)")
    t = np.asarray(timestamps, dtype=np.float64) + offset_s
    duration = video.n_frames / video.fps
    if len(t) and t[-1] >= duration - 0.5 / video.fps + 1e-9:
        raise InputError(video.path, f"video has {video.n_frames} frames ({duration:.3f} s), session {source} "
                                     f"has {len(t)} lasting to {t[-1]:.3f} s: more poses than frames")
    tv = np.arange(video.n_frames) / video.fps
    k = np.clip(np.searchsorted(t, tv), 1, max(len(t) - 1, 1))
    nearer = np.where(np.abs(t[k - 1] - tv) <= np.abs(t[np.minimum(k, len(t) - 1)] - tv), k - 1, k)
    nearer = np.minimum(nearer, len(t) - 1)
    ok = np.abs(t[nearer] - tv) <= 0.5 / video.fps + 1e-9
    return np.where(ok, nearer, -1).astype(np.int64)


@dataclass
class RenderResult:
    """What :func:`render_overlay` wrote.

    Attributes
    ----------
    path, n_frames, size, fps
        The video: frames written, ``(width, height)``, frame rate.
    posed_frames
        Frames that show an observed pose.
    forecast_frames
        Frames that show a forecast.
    seconds
        Wall time of decode, draw and encode together.
    draw_seconds
        CPU time spent drawing alone (``time.thread_time`` of the drawing
        thread, so a busy machine does not inflate it).
    """

    path: Path
    n_frames: int
    size: tuple[int, int]
    fps: float
    posed_frames: int
    forecast_frames: int
    seconds: float
    draw_seconds: float = 0.0


@dataclass
class Overlay:
    """Everything drawn on one video, computed once: geometry of every pose and of the regions.

    Build it with :func:`build_overlay`; :meth:`draw` paints one video frame.

    Attributes
    ----------
    observed : PoseGeometry
        Observed poses, leading axes ``(T, I)``.
    forecast : PoseGeometry or None
        The drawn forecast steps (:func:`~labpipe.render.draw.ghost_steps`), leading axes ``(N, S, I)``.
    forecast_row : (T,)
        Row of the forecast made at each session frame, -1 for none.
    outlines
        Region outlines (fixed-point pixels).
    times : (T,)
        Session timestamps, for the label.
    style
        Colours and sizes.
    """

    observed: PoseGeometry
    forecast: PoseGeometry | None
    forecast_row: NDArray[np.int64]
    outlines: list[NDArray[np.int32]]
    times: NDArray[np.float64]
    style: Style = field(default_factory=Style)

    def draw(self, frame: NDArray[np.uint8], k: int) -> tuple[bool, bool]:
        """Draw session frame ``k`` (-1: nothing but regions) onto ``frame``; (posed, forecast) drawn."""
        st = self.style
        # Bottom to top: regions, label, forecast, observed pose (what matters most stays visible).
        draw_outlines(frame, self.outlines, st.region, st.region_px)
        if st.label:
            draw_label(frame, f"t {self.times[k]:.2f} s  frame {k}" if k >= 0 else "no pose", st.text)
        posed = forecast = False
        if k >= 0:
            n_ind = self.observed.joint_ok.shape[1]
            row = self.forecast_row[k]
            if self.forecast is not None and row >= 0:
                for i in range(n_ind):
                    draw_forecast(frame, self.forecast, int(row), i, st)
                forecast = True
            for i in range(n_ind):
                draw_geometry(frame, self.observed, (k, i), st.observed, st.bone_px, st.joint_px)
            posed = bool(self.observed.joint_ok[k].any())
        return posed, forecast


def build_overlay(session: Session, project: Projector, prediction: Prediction | None = None,
                  regions: Sequence = (), style: Style | None = None,
                  source: str = "<prediction>") -> Overlay:
    """Project every pose, forecast step and region once, and turn them into drawing geometry (vectorised)."""
    style = style or Style()
    bones = np.array(session.skeleton.bones, dtype=np.int64).reshape(-1, 2)
    observed = pose_geometry(project(session.keypoints), bones)
    forecast = None
    rows = np.full(session.n_frames, -1, dtype=np.int64)
    if prediction is not None:
        step = check_matches(session, prediction, source)
        placed = placed_positions(session, prediction, step)
        chosen = ghost_steps(placed.shape[1], style.ghosts)
        forecast = pose_geometry(project(placed[:, chosen]), bones)
        rows = rows_by_frame(session, prediction, step)
    plane = np.nanmedian(session.keypoints.reshape(-1, session.n_dims), axis=0) if np.isfinite(
        session.keypoints).any() else None
    outlines = region_outlines(regions, project, plane)
    return Overlay(observed, forecast, rows, outlines, session.timestamps, style)


def _read_video(path: Path) -> Iterator[NDArray[np.uint8]]:
    """Every frame of a video, decoded by OpenCV (BGR)."""
    cap = cv2.VideoCapture(str(path))
    try:
        while True:
            ok, frame = cap.read()
            if not ok:
                return
            yield frame
    finally:
        cap.release()


def _threaded(items: Iterator[NDArray[np.uint8]], depth: int = 8) -> Iterator[NDArray[np.uint8]]:
    """``items``, produced on a helper thread; an exception there is raised here.

    The producer (decode and draw) runs while the caller encodes the
    previous frames: OpenCV releases the GIL in decoding and encoding, so
    on two cores the drawing hides behind the encoder, the slowest stage.
    The queue bounds memory to ``depth`` frames.
    """
    q: queue.Queue = queue.Queue(maxsize=depth)
    stop = threading.Event()
    done = object()

    def produce() -> None:
        try:
            for item in items:
                if stop.is_set():
                    break
                q.put(item)
            q.put(done)
        except BaseException as exc:  # handed to the consumer, which re-raises it
            q.put(exc)
        finally:
            close = getattr(items, "close", None)
            if close is not None:
                close()

    thread = threading.Thread(target=produce, name="labpipe-render", daemon=True)
    thread.start()
    try:
        while (item := q.get()) is not done:
            if isinstance(item, BaseException):
                raise item
            yield item
    finally:
        stop.set()
        while thread.is_alive():  # unblock a producer waiting on a full queue
            try:
                q.get_nowait()
            except queue.Empty:
                thread.join(0.01)


def _canvas(size: tuple[int, int], color: tuple[int, int, int], n: int) -> Iterator[NDArray[np.uint8]]:
    blank = np.empty((size[1], size[0], 3), dtype=np.uint8)
    blank[:] = color
    for _ in range(n):
        yield blank.copy()


def open_writer(path: Path, fps: float, size: tuple[int, int], suffix: str) -> cv2.VideoWriter:
    """An OpenCV writer for ``suffix``'s container (:data:`CODECS`), or a clear error."""
    if suffix not in CODECS:
        raise LabpipeError(f"{path}: cannot write {suffix or 'a file without suffix'}; use one of "
                           f"{', '.join(CODECS)}")
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*CODECS[suffix]), float(fps), tuple(size))
    if not writer.isOpened():
        raise LabpipeError(f"{path}: OpenCV cannot encode {CODECS[suffix]} video here")
    return writer


def render_overlay(session: Session, output: str | Path, project: Projector, *,
                   prediction: Prediction | None = None, video: str | Path | None = None,
                   regions: Sequence = (), style: Style | None = None, frames: slice | None = None,
                   offset_s: float = 0.0, draw: bool = True, session_source: str = "<session>",
                   prediction_source: str = "<prediction>") -> RenderResult:
    """Write a video of ``session`` (and ``prediction``) drawn on its own video or on a canvas.

    Parameters
    ----------
    session
        The observed poses.
    output
        ``.mp4`` or ``.avi`` file (module docstring, "Output").
    project
        Session points -> pixels (:mod:`labpipe.render.views`). With a
        video its ``size`` must be the video's.
    prediction
        Forecasts to draw (fading along the horizon) at the frame after
        which each was made.
    video
        The recording the poses were tracked on; ``None``: a plain canvas
        of ``project.size`` at the session's rate, one frame per session frame.
    regions
        Rig regions to outline.
    frames
        Video frames to write (e.g. ``slice(0, 250)``); default all.
    offset_s
        Video time of the session's first frame (see :func:`frame_map`).
    draw
        ``False`` writes the frames untouched: the decode-and-encode
        baseline of the rendering benchmark.

    Raises
    ------
    InputError
        A video that cannot be read, does not align with the session, or
        has another size than the projector's; a prediction of another
        session.
    """
    output = Path(output)
    style = style or Style()
    suffix = output.suffix.lower()
    if suffix not in CODECS:
        raise LabpipeError(f"{output}: cannot write {suffix or 'a file without suffix'} video; use one of "
                           f"{', '.join(CODECS)}")
    if video is not None:
        info = probe_video(video)
        if tuple(info.size) != tuple(project.size):
            raise InputError(info.path, f"video is {info.size[0]}x{info.size[1]} px, the camera's image "
                                        f"{project.size[0]}x{project.size[1]} px: another camera's video?")
        mapping = frame_map(session.timestamps, session.fps, info, offset_s, session_source)
        fps, size = info.fps, info.size
        source = _read_video(info.path)
    else:
        mapping = np.arange(session.n_frames, dtype=np.int64)
        fps, size = session.fps, tuple(int(v) for v in project.size)
        source = _canvas(size, style.background, session.n_frames)
    chosen = np.arange(len(mapping))[frames] if frames is not None else np.arange(len(mapping))
    if len(chosen) == 0:
        raise LabpipeError(f"{output}: no frames selected to render")
    overlay = build_overlay(session, project, prediction, regions, style, prediction_source) if draw else None
    lo, hi = int(chosen[0]), int(chosen[-1])
    counts = {"written": 0, "posed": 0, "forecast": 0, "draw": 0.0}
    start = time.perf_counter()

    def produce() -> Iterator[NDArray[np.uint8]]:
        """The chosen frames, drawn (runs on the helper thread of :func:`_threaded`)."""
        for i, frame in enumerate(source):
            if i < lo:
                continue
            if i > hi:
                break
            if overlay is not None:
                t0 = time.thread_time()  # CPU time of this thread: not inflated by other processes
                posed, fc = overlay.draw(frame, int(mapping[i]))
                counts["draw"] += time.thread_time() - t0
                counts["posed"] += posed
                counts["forecast"] += fc
            yield frame

    def write(tmp: Path) -> None:
        # OpenCV picks the container from the file name: encode to a side file with the real suffix.
        side = tmp.with_name(tmp.name + suffix)
        writer = open_writer(side, fps, size, suffix)
        frames_in = _threaded(produce())
        try:
            for frame in frames_in:
                writer.write(frame)
                counts["written"] += 1
            writer.release()
            if counts["written"] != len(chosen):
                raise InputError(video if video is not None else output,
                                 f"decoded {counts['written']} of the {len(chosen)} frames expected (truncated video?)")
            os.replace(side, tmp)
        finally:
            frames_in.close()
            writer.release()
            side.unlink(missing_ok=True)

    atomic_write(output, write)
    return RenderResult(output, counts["written"], (int(size[0]), int(size[1])), float(fps), counts["posed"],
                        counts["forecast"], time.perf_counter() - start, counts["draw"])
