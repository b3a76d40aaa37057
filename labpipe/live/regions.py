"""Regions of an arena that trigger rules test: polygons and circles on two axes, spheres and boxes in 3-D.

Coordinates are the session's (``x, y, z`` = index 0, 1, 2 of a keypoint),
lengths in the session's units. Every region answers two vectorised
questions about points ``(..., D)``: :meth:`inside` (strictly inside;
NaN points are outside) and :meth:`distance` to the outline (the margin a
rule's hysteresis is measured in). Used by :mod:`labpipe.live.rules`, drawn
by :mod:`labpipe.render`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Union

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]

AXIS_NAMES = "xyz"

__all__ = ["AXIS_NAMES", "PolygonRegion", "CircleRegion", "SphereRegion", "BoxRegion", "Region"]


def _parse_axes(axes: str, n: int) -> tuple[int, ...]:
    if not isinstance(axes, str) or len(axes) != n or len(set(axes)) != n or not set(axes) <= set(AXIS_NAMES):
        raise ValueError(f"axes must be {n} different letters of 'xyz', found {axes!r}")
    return tuple(AXIS_NAMES.index(a) for a in axes)


def _finite_vector(name: str, value: object, n: int) -> Array:
    arr = np.array(value, dtype=np.float64)
    if arr.shape != (n,) or not np.isfinite(arr).all():
        raise ValueError(f"{name} must be {n} finite numbers, found {value!r}")
    arr.setflags(write=False)
    return arr


def _sq_norm(v: Array) -> Array:
    """Squared length over the last axis, summed component by component.

    Written out (not ``np.sum``) so that one pose and a whole recording go
    through exactly the same floating-point operations.
    """
    out = v[..., 0] * v[..., 0]
    for k in range(1, v.shape[-1]):
        out = out + v[..., k] * v[..., k]
    return out


@dataclass(frozen=True, eq=False)
class PolygonRegion:
    """A polygon on two axes (even-odd rule; vertices in session units).

    Attributes
    ----------
    name
        The region's name in the rig file.
    vertices : (V, 2)
        Corners in order, on ``axes``; the last connects back to the first.
    axes
        Which two coordinates of a pose the vertices are on (``"xy"``:
        x then y; ``"xz"``, ``"zy"`` ... also allowed).
    """

    name: str
    vertices: Array
    axes: str = "xy"
    axis_index: tuple[int, ...] = field(init=False)
    # per edge k, from vertex k to vertex k + 1: start (x1, y1), end y2, direction (ex, ey)
    _x1: Array = field(init=False, repr=False)
    _y1: Array = field(init=False, repr=False)
    _y2: Array = field(init=False, repr=False)
    _ex: Array = field(init=False, repr=False)
    _ey: Array = field(init=False, repr=False)
    _inv_len2: Array = field(init=False, repr=False)
    _dxdy: Array = field(init=False, repr=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "axis_index", _parse_axes(self.axes, 2))
        v = np.array(self.vertices, dtype=np.float64)
        if v.ndim != 2 or v.shape[1] != 2 or len(v) < 3 or not np.isfinite(v).all():
            raise ValueError(f"vertices must be at least 3 points of 2 finite numbers, found {self.vertices!r}")
        e = np.roll(v, -1, axis=0) - v
        area2 = float(np.sum(v[:, 0] * np.roll(v[:, 1], -1) - np.roll(v[:, 0], -1) * v[:, 1]))
        if abs(area2) <= 1e-12 * max(1.0, float(np.max(np.abs(v)))) ** 2:
            raise ValueError("vertices enclose no area (all on one line?)")
        len2 = _sq_norm(e)
        with np.errstate(divide="ignore", invalid="ignore"):
            inv_len2 = np.where(len2 > 0, 1.0 / len2, 0.0)
            # x of an edge per unit of y; 0 for horizontal edges, which never cross a horizontal ray
            dxdy = np.where(e[:, 1] != 0, e[:, 0] / e[:, 1], 0.0)
        arrays = {"vertices": v, "_x1": v[:, 0].copy(), "_y1": v[:, 1].copy(), "_y2": np.roll(v[:, 1], -1),
                  "_ex": e[:, 0].copy(), "_ey": e[:, 1].copy(), "_inv_len2": inv_len2, "_dxdy": dxdy}
        for name, arr in arrays.items():
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)

    @property
    def dims(self) -> int:
        return 2

    def inside(self, points: Array) -> NDArray[np.bool_]:
        """``(..., 2) -> (...)``: strictly inside by the crossing test (False for NaN)."""
        x = points[..., 0, None]
        y = points[..., 1, None]
        crosses = ((self._y1 > y) != (self._y2 > y)) & (x < self._x1 + (y - self._y1) * self._dxdy)
        return (np.count_nonzero(crosses, axis=-1) % 2) == 1

    def distance(self, points: Array) -> Array:
        """``(..., 2) -> (...)``: distance to the nearest edge, session units (NaN for NaN)."""
        ax = points[..., 0, None] - self._x1
        ay = points[..., 1, None] - self._y1
        # nearest point of each edge: its start plus t in [0, 1] times its direction
        t = np.minimum(np.maximum((ax * self._ex + ay * self._ey) * self._inv_len2, 0.0), 1.0)
        dx = ax - t * self._ex
        dy = ay - t * self._ey
        return np.sqrt(np.min(dx * dx + dy * dy, axis=-1))


class _Round:
    """Inside and distance of a disc or ball (``centre``, ``radius``) on the region's axes."""

    centre: Array
    radius: float

    def inside(self, points: Array) -> NDArray[np.bool_]:
        return _sq_norm(points - self.centre) < self.radius * self.radius

    def distance(self, points: Array) -> Array:
        return np.abs(np.sqrt(_sq_norm(points - self.centre)) - self.radius)


@dataclass(frozen=True, eq=False)
class CircleRegion(_Round):
    """A disc on two axes: ``centre (2,)`` and ``radius``, session units."""

    name: str
    centre: Array
    radius: float
    axes: str = "xy"
    axis_index: tuple[int, ...] = field(init=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "axis_index", _parse_axes(self.axes, 2))
        object.__setattr__(self, "centre", _finite_vector("centre", self.centre, 2))
        _check_radius(self.radius)
        object.__setattr__(self, "radius", float(self.radius))

    @property
    def dims(self) -> int:
        return 2


@dataclass(frozen=True, eq=False)
class SphereRegion(_Round):
    """A ball in 3-D: ``centre (3,)`` (x, y, z) and ``radius``, session units."""

    name: str
    centre: Array
    radius: float
    axes: str = field(init=False, default="xyz")
    axis_index: tuple[int, ...] = field(init=False, default=(0, 1, 2))

    def __post_init__(self) -> None:
        object.__setattr__(self, "centre", _finite_vector("centre", self.centre, 3))
        _check_radius(self.radius)
        object.__setattr__(self, "radius", float(self.radius))

    @property
    def dims(self) -> int:
        return 3


@dataclass(frozen=True, eq=False)
class BoxRegion:
    """An axis-aligned box in 3-D: corners ``min (3,)`` < ``max (3,)``, session units."""

    name: str
    lo: Array
    hi: Array
    axes: str = field(init=False, default="xyz")
    axis_index: tuple[int, ...] = field(init=False, default=(0, 1, 2))

    def __post_init__(self) -> None:
        lo = _finite_vector("min", self.lo, 3)
        hi = _finite_vector("max", self.hi, 3)
        if not (lo < hi).all():
            raise ValueError(f"min must be below max on every axis, found min {lo.tolist()} max {hi.tolist()}")
        object.__setattr__(self, "lo", lo)
        object.__setattr__(self, "hi", hi)

    @property
    def dims(self) -> int:
        return 3

    def inside(self, points: Array) -> NDArray[np.bool_]:
        ok = (points > self.lo) & (points < self.hi)
        return ok[..., 0] & ok[..., 1] & ok[..., 2]

    def distance(self, points: Array) -> Array:
        below = self.lo - points
        above = points - self.hi
        outside = np.sqrt(_sq_norm(np.maximum(np.maximum(below, above), 0.0)))
        depth = np.min(np.minimum(-below, -above), axis=-1)   # to the nearest face, from inside
        return np.where(self.inside(points), depth, outside)


def _check_radius(radius: float) -> None:
    if isinstance(radius, bool) or not isinstance(radius, (int, float)) or not math.isfinite(radius) or radius <= 0:
        raise ValueError(f"radius must be a positive number, found {radius!r}")


Region = Union[PolygonRegion, CircleRegion, SphereRegion, BoxRegion]
