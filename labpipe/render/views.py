"""Where a session point lands on the picture: cameras and orthographic views.

Pixel conventions are OpenCV's throughout (see :mod:`labpipe.camera`):
``u`` to the right, ``v`` down, the centre of the top-left pixel is
``(0, 0)``, image size is ``(width, height)``. Every projector maps points
``(..., D)`` in session units to pixels ``(..., 2)`` (float64), NaN where a
point is missing or cannot be imaged (behind a camera).

Three kinds:

:class:`CameraView`
    3-D sessions through a calibrated camera (:meth:`labpipe.camera.Camera.project`,
    lens distortion included): the overlay on that camera's own video.
:class:`PixelView`
    2-D sessions in pixels (DeepLabCut, SLEAP ...): the keypoints already
    are pixels of their video, drawn as they are.
:class:`OrthoView`
    A plain canvas: two session axes, scaled uniformly (equal aspect) to
    fit the data, for sessions without a video. Named views for 3-D
    sessions: ``top`` (x right, y up), ``side`` (x right, z up), ``front``
    (y right, z up); ``image`` for 2-D sessions keeps the second axis
    pointing down, as image coordinates do.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from labpipe.camera import Camera
from labpipe.errors import LabpipeError

Array = NDArray[np.float64]

#: Named orthographic views: (horizontal axis, vertical axis, vertical axis points up on screen).
VIEWS: dict[str, tuple[int, int, bool]] = {
    "top": (0, 1, True),
    "side": (0, 2, True),
    "front": (1, 2, True),
    "image": (0, 1, False),
}


class Projector(Protocol):
    """Maps session points ``(..., D)`` to pixels ``(..., 2)`` of an image of ``size``."""

    size: tuple[int, int]

    def __call__(self, points: ArrayLike) -> Array: ...


@dataclass(frozen=True, eq=False)
class CameraView:
    """Project 3-D session points through a calibrated camera (distortion included).

    The session's coordinates must be the camera's world frame in the
    calibration's length unit (a rig's ``[cameras]`` with the triangulated
    session, as ``labpipe triangulate`` writes it).
    """

    camera: Camera

    @property
    def size(self) -> tuple[int, int]:
        return self.camera.size

    def __call__(self, points: ArrayLike) -> Array:
        p = np.asarray(points, dtype=np.float64)
        if p.shape[-1] != 3:
            raise LabpipeError(f"camera {self.camera.name!r} projects 3-D points, got {p.shape[-1]}-D ones")
        return self.camera.project(p)


@dataclass(frozen=True)
class PixelView:
    """2-D session points that already are pixels of the video (identity map)."""

    size: tuple[int, int]

    def __call__(self, points: ArrayLike) -> Array:
        p = np.asarray(points, dtype=np.float64)
        return p[..., :2].copy()


@dataclass(frozen=True)
class OrthoView:
    """An orthographic view of two session axes, uniformly scaled onto a canvas.

    ``u = (p[axis_u] - origin_u) * scale``; ``v = (p[axis_v] - origin_v) *
    scale``, negated when ``up`` (so larger values are drawn higher; the
    origin is then the top-left corner's session coordinates).

    Attributes
    ----------
    axes
        Session axes drawn horizontally and vertically (0 = x, 1 = y, 2 = z).
    up
        Whether the vertical axis points up on screen.
    scale
        Pixels per session unit.
    origin
        Session coordinates (on ``axes``) drawn at the pixel ``(0, 0)``.
    size
        Canvas ``(width, height)``.
    """

    axes: tuple[int, int]
    up: bool
    scale: float
    origin: tuple[float, float]
    size: tuple[int, int]

    def __call__(self, points: ArrayLike) -> Array:
        p = np.asarray(points, dtype=np.float64)
        u = (p[..., self.axes[0]] - self.origin[0]) * self.scale
        dv = p[..., self.axes[1]] - self.origin[1]
        return np.stack([u, (-dv if self.up else dv) * self.scale], axis=-1)


def fit_ortho(points: ArrayLike, view: str = "top", size: tuple[int, int] = (800, 800),
              margin: float = 0.06) -> OrthoView:
    """An :class:`OrthoView` in which every finite point of ``points`` fits the canvas.

    Parameters
    ----------
    points : (..., D)
        Everything that must be visible (keypoints of all frames, region
        outlines ...), session units; NaN rows are ignored.
    view
        A key of :data:`VIEWS`. 2-D points accept only ``top`` and ``image``.
    size
        Canvas ``(width, height)`` in px.
    margin
        Fraction of each side left empty.

    Raises
    ------
    LabpipeError
        An unknown view, a view of an axis the points lack, or no finite point.
    """
    if view not in VIEWS:
        raise LabpipeError(f"unknown view {view!r}; choose one of {', '.join(VIEWS)}")
    a, b, up = VIEWS[view]
    p = np.asarray(points, dtype=np.float64)
    if max(a, b) >= p.shape[-1]:
        raise LabpipeError(f"view {view!r} needs {max(a, b) + 1}-D points, the session is {p.shape[-1]}-D "
                           "(2-D sessions: view 'image' or 'top')")
    flat = p.reshape(-1, p.shape[-1])[:, [a, b]]
    flat = flat[np.isfinite(flat).all(axis=1)]
    if flat.size == 0:
        raise LabpipeError("nothing to draw: no finite point to fit the view to")
    lo, hi = flat.min(axis=0), flat.max(axis=0)
    extent = np.maximum(hi - lo, 1e-9)
    width, height = int(size[0]), int(size[1])
    usable = np.array([width, height], dtype=np.float64) * (1.0 - 2.0 * margin)
    scale = float(np.min(usable / extent))
    # Centre the data; the origin is the session point drawn at pixel (0, 0), the top-left corner.
    centre = (lo + hi) / 2.0
    half = np.array([width, height], dtype=np.float64) / 2.0 / scale
    origin_v = centre[1] + half[1] if up else centre[1] - half[1]
    return OrthoView(axes=(a, b), up=up, scale=scale, origin=(float(centre[0] - half[0]), float(origin_v)),
                     size=(width, height))
