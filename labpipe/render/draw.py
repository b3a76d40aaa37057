"""Drawing skeletons, forecasts and trigger regions onto frames with OpenCV.

Frames are OpenCV images: ``(height, width, 3)`` uint8 in **BGR** order,
origin at the top-left pixel, modified in place. Points come in as float
pixels ``(..., 2)`` (see :mod:`labpipe.render.views`); they are drawn with
OpenCV's sub-pixel ``shift`` (:data:`SHIFT` fractional bits), so a joint
lands within 1/16 px of where it projects.

Speed: every bone of a skeleton is one segment of a single
``cv2.polylines`` call, and every joint a zero-length segment of a second
one (a thick zero-length line is a filled disc): two calls per pose. The
fixed-point coordinates, validity masks and bounding boxes of every pose
of a video are computed once, vectorised (:func:`pose_geometry`), so a
frame costs only the OpenCV calls. A faded
forecast pose is blended only inside the bounding box of what it covers,
never over the whole frame.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import cv2
import numpy as np
from numpy.typing import NDArray

from labpipe.live.regions import BoxRegion, CircleRegion, PolygonRegion, SphereRegion

Array = NDArray[np.float64]
BGR = tuple[int, int, int]

#: Fractional bits of the fixed-point coordinates given to OpenCV.
SHIFT = 4
_ONE = float(1 << SHIFT)


@dataclass(frozen=True)
class Style:
    """Colours (BGR) and sizes (px) of an overlay.

    The defaults are saturated, far-apart colours so that a lossy codec
    (mp4v's 4:2:0 chroma) keeps them distinguishable: observed skeleton
    green, forecast magenta, regions cyan.

    Attributes
    ----------
    observed, predicted, region, text
        Colours, BGR.
    background
        Canvas colour when there is no video.
    bone_px, joint_px, region_px
        Line thickness of bones, diameter of joint discs, width of region outlines.
    ghosts
        At most this many forecast steps are drawn, evenly spread over the
        horizon and always including its last step.
    fade_to
        Opacity of the farthest forecast step (the nearest is opaque):
        the forecast fades along its horizon.
    label
        Whether to write time and frame number in the top-left corner.
    """

    observed: BGR = (0, 230, 0)
    predicted: BGR = (230, 0, 230)
    region: BGR = (230, 200, 0)
    text: BGR = (255, 255, 255)
    background: BGR = (40, 40, 40)
    bone_px: int = 3
    joint_px: int = 9
    region_px: int = 3
    ghosts: int = 5
    fade_to: float = 0.25
    label: bool = True


def _fixed(points: Array) -> NDArray[np.int32]:
    """Float pixels -> OpenCV fixed-point int32 (``SHIFT`` fractional bits)."""
    return np.rint(points * _ONE).astype(np.int32)


@dataclass(frozen=True)
class PoseGeometry:
    """What OpenCV needs to draw many poses, computed once for all of them (vectorised).

    Leading axes ``...`` are whatever the poses came with: ``(T, I)`` for
    the observed poses of a session, ``(N, S, I)`` for forecast steps.

    Attributes
    ----------
    segments : (..., B, 2, 2) int32
        Each bone's two ends, fixed point (:data:`SHIFT` fractional bits).
    segment_ok : (..., B) bool
        Bones whose two ends are both finite (and within OpenCV's range).
    joints : (..., J, 2, 2) int32
        Each joint as a zero-length segment (a thick one is a disc).
    joint_ok : (..., J) bool
        Finite joints.
    box : (..., 4) int32
        ``(x0, y0, x1, y1)`` pixel bounds of the finite joints (``x1 < x0``
        when there is none), for blending only where a pose is.
    """

    segments: NDArray[np.int32]
    segment_ok: NDArray[np.bool_]
    joints: NDArray[np.int32]
    joint_ok: NDArray[np.bool_]
    box: NDArray[np.int32]


def pose_geometry(pixels: Array, bones: NDArray[np.int64]) -> PoseGeometry:
    """:class:`PoseGeometry` of poses ``(..., J, 2)`` in float pixels (NaN: missing joint).

    Parameters
    ----------
    pixels : (..., J, 2)
        Projected poses.
    bones : (B, 2)
        ``(parent, child)`` joint indices.
    """
    px = np.asarray(pixels, dtype=np.float64)
    ok = np.isfinite(px).all(axis=-1) & (np.abs(np.nan_to_num(px, nan=0.0)) < 1e6).all(axis=-1)
    fixed = np.rint(np.where(ok[..., None], px, 0.0) * _ONE).astype(np.int32)
    b = np.asarray(bones, dtype=np.int64).reshape(-1, 2)
    segments = np.stack([fixed[..., b[:, 0], :], fixed[..., b[:, 1], :]], axis=-2)
    segment_ok = ok[..., b[:, 0]] & ok[..., b[:, 1]]
    with np.errstate(invalid="ignore"):
        lo = np.where(ok[..., None], px, np.inf).min(axis=-2)
        hi = np.where(ok[..., None], px, -np.inf).max(axis=-2)
    any_ok = ok.any(axis=-1)[..., None]
    box = np.concatenate([np.where(any_ok, np.floor(lo), 1), np.where(any_ok, np.ceil(hi), 0)], axis=-1)
    return PoseGeometry(segments, segment_ok, np.stack([fixed, fixed], axis=-2), ok, box.astype(np.int32))


def draw_geometry(frame: NDArray[np.uint8], g: PoseGeometry, index: tuple[int, ...], color: BGR, bone_px: int,
                  joint_px: int, offset: tuple[int, int] = (0, 0)) -> None:
    """Draw pose ``g[index]`` (bones, then joint discs on top) into ``frame`` in place, shifted by ``-offset`` px."""
    seg = g.segments[index][g.segment_ok[index]]
    disc = g.joints[index][g.joint_ok[index]]
    if offset != (0, 0):
        shift = np.array(offset, dtype=np.int32) << SHIFT
        seg, disc = seg - shift, disc - shift
    if len(seg):
        cv2.polylines(frame, seg, False, color, bone_px, cv2.LINE_8, SHIFT)
    if len(disc) and joint_px > 0:
        cv2.polylines(frame, disc, False, color, joint_px, cv2.LINE_8, SHIFT)


def draw_pose(frame: NDArray[np.uint8], pixels: Array, bones: NDArray[np.int64], color: BGR,
              bone_px: int, joint_px: int) -> None:
    """Draw one pose ``(J, 2)`` (float pixels) into ``frame``, in place."""
    draw_geometry(frame, pose_geometry(pixels, bones), (), color, bone_px, joint_px)


def ghost_steps(horizon: int, ghosts: int) -> NDArray[np.int64]:
    """Indices of the forecast steps to draw: ``ghosts`` evenly spread, the last included."""
    n = max(1, min(ghosts, horizon))
    return np.unique(np.rint(np.linspace(horizon / n - 1, horizon - 1, n)).astype(np.int64))


def draw_forecast(frame: NDArray[np.uint8], g: PoseGeometry, row: int, individual: int, style: Style) -> None:
    """Draw the forecast steps ``g[row, :, individual]`` (nearest first), fading with their horizon.

    The farthest step is blended at opacity ``style.fade_to``, the nearest
    drawn opaque (with joint discs; the faded ones are bones only), the
    others in between; farther steps are drawn first so nearer ones stay on
    top. Each blend touches only the bounding box of its own pose (plus the
    line width), a few thousand pixels.
    """
    n = g.box.shape[1]
    pad = max(style.bone_px, style.joint_px) // 2 + 2
    h, w = frame.shape[:2]
    for k in range(n - 1, -1, -1):
        alpha = 1.0 if n == 1 else 1.0 - (1.0 - style.fade_to) * k / (n - 1)
        index = (row, k, individual)
        if alpha >= 1.0:
            draw_geometry(frame, g, index, style.predicted, style.bone_px, style.joint_px)
            continue
        bx0, by0, bx1, by1 = (int(v) for v in g.box[index])
        x0, y0, x1, y1 = max(bx0 - pad, 0), max(by0 - pad, 0), min(bx1 + pad + 1, w), min(by1 + pad + 1, h)
        if x0 >= x1 or y0 >= y1:
            continue
        roi = frame[y0:y1, x0:x1]
        layer = roi.copy()
        # Faded steps are drawn as bones only: joint discs on every ghost would clutter the picture
        # (and double the drawing work); the nearest step, opaque, has them.
        draw_geometry(layer, g, index, style.predicted, style.bone_px, 0, (x0, y0))
        cv2.addWeighted(layer, alpha, roi, 1.0 - alpha, 0.0, dst=roi)


def draw_label(frame: NDArray[np.uint8], text: str, color: BGR) -> None:
    """Write ``text`` in the top-left corner, on a dark band so it reads on any video."""
    scale = max(0.4, frame.shape[0] / 1400.0)
    (tw, th), base = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
    cv2.rectangle(frame, (0, 0), (tw + 12, th + base + 10), (0, 0, 0), -1)
    cv2.putText(frame, text, (6, th + 5), cv2.FONT_HERSHEY_SIMPLEX, scale, color, 1, cv2.LINE_AA)


def draw_outlines(frame: NDArray[np.uint8], outlines: Sequence[NDArray[np.int32]], color: BGR,
                  thickness: int = 3) -> None:
    """Draw precomputed closed outlines (fixed point, see :func:`region_outlines`), ``thickness`` px wide.

    A thick OpenCV line is rasterised as a filled polygon per segment, ten
    times the cost of a 1-px one; the outlines (long, and many segments
    after subdivision) are drawn instead as 1-px copies shifted by up to
    ``thickness // 2`` px along x and along y, so the band is as wide in every
    direction.
    """
    if not outlines:
        return
    contours = list(outlines)
    first = -((max(1, thickness) - 1) // 2)  # copies centred on the true outline
    shifts = {(0, 0)} | {(k, 0) for k in range(first, first + thickness)} | {(0, k) for k in range(first, first + thickness)}
    for dx, dy in sorted(shifts):
        d = np.array([dx, dy], dtype=np.int32) * (1 << SHIFT)
        cv2.polylines(frame, contours if (dx, dy) == (0, 0) else [c + d for c in contours], True, color, 1,
                      cv2.LINE_8, SHIFT)


def region_outlines(regions, project, plane: Array | None = None, samples: int = 64) -> list[NDArray[np.int32]]:
    """Closed pixel outlines (fixed point) of a rig's regions, computed once per video.

    Parameters
    ----------
    regions
        :class:`~labpipe.live.rules.Region` objects (polygon, circle on two
        axes; sphere, box in 3-D), in session units.
    project
        A projector (:mod:`labpipe.render.views`): session points -> pixels.
    plane : (D,)
        Where a 2-D region is drawn along the axis it leaves free (a polygon
        on ``xy`` is a prism along ``z``): the session's median position,
        so the outline sits on the floor the animal walks on. ``None``: 0.
    samples
        Points per circle; straight edges are subdivided too, so lens
        distortion bends them as the camera sees them.

    Returns
    -------
    list of (n, 1, 2) int32
        One or more outlines per region (a box gives its 12 edges' worth
        as 6 faces, a sphere 3 great circles), off-image parts kept (OpenCV
        clips them).
    """
    out: list[NDArray[np.int32]] = []
    for region in regions:
        for loop in _region_loops(region, plane, samples):
            px = project(loop)
            px = px[np.isfinite(px).all(axis=1)]
            if len(px) >= 2:
                out.append(_fixed(px).reshape(-1, 1, 2))
    return out


def _region_loops(region, plane: Array | None, samples: int) -> list[Array]:
    """Closed loops of session points ``(n, D)`` tracing a region's boundary."""
    dims = len(plane) if plane is not None else 3
    if max(region.axis_index) >= dims:
        return []  # a 3-D region over a 2-D session: nothing of it lies in the picture's plane
    base = np.zeros(dims) if plane is None else np.asarray(plane, dtype=np.float64).copy()
    base[~np.isfinite(base)] = 0.0

    def lift(uv: Array, axes: tuple[int, ...]) -> Array:
        pts = np.repeat(base[None], len(uv), axis=0)
        pts[:, list(axes)] = uv
        return pts

    if isinstance(region, PolygonRegion):
        v = np.asarray(region.vertices, dtype=np.float64)
        return [lift(_subdivide(np.vstack([v, v[:1]]), 8)[:-1], region.axis_index)]
    if isinstance(region, CircleRegion):
        a = np.linspace(0.0, 2.0 * np.pi, samples, endpoint=False)
        c = np.asarray(region.centre, dtype=np.float64)
        uv = c + region.radius * np.stack([np.cos(a), np.sin(a)], axis=1)
        return [lift(uv, region.axis_index)]
    if isinstance(region, SphereRegion):
        a = np.linspace(0.0, 2.0 * np.pi, samples, endpoint=False)
        c, r = np.asarray(region.centre, dtype=np.float64), region.radius
        ring = np.stack([np.cos(a), np.sin(a)], axis=1) * r
        loops = []
        for axes in ((0, 1), (0, 2), (1, 2)):
            pts = np.repeat(c[None], samples, axis=0)
            pts[:, list(axes)] += ring
            loops.append(pts)
        return loops
    if isinstance(region, BoxRegion):
        lo, hi = np.asarray(region.lo, dtype=np.float64), np.asarray(region.hi, dtype=np.float64)
        corners = lambda idx: np.array([[hi[k] if b else lo[k] for k, b in enumerate(bits)] for bits in idx])  # noqa: E731
        faces = [((0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0)), ((0, 0, 1), (1, 0, 1), (1, 1, 1), (0, 1, 1)),
                 ((0, 0, 0), (0, 0, 1), (0, 1, 1), (0, 1, 0)), ((1, 0, 0), (1, 0, 1), (1, 1, 1), (1, 1, 0))]
        loops = []
        for face in faces:
            c = corners(face)
            loops.append(_subdivide(np.vstack([c, c[:1]]), 8)[:-1])
        return loops
    return []


def _subdivide(path: Array, pieces: int) -> Array:
    """Points along a polyline, each segment cut into ``pieces`` (end point kept)."""
    t = np.linspace(0.0, 1.0, pieces, endpoint=False)[:, None]
    parts = [a + t * (b - a) for a, b in zip(path[:-1], path[1:])]
    return np.vstack([*parts, path[-1:]])
