"""Kinematics of a handful of poses, in plain floats, for the live loop.

:func:`labpipe.kinematics.inverse_kinematics` and
:func:`~labpipe.kinematics.forward_kinematics` are vectorised over frames,
with a Python loop over joints: right for a whole session, but for *one*
pose every joint step is a dozen NumPy calls on arrays of one element, and
the call overhead dominates (about 1.6 ms for one 21-joint fish pose,
2 µs of arithmetic). The live loop fits one pose per frame and decodes a
few forecast frames, so it uses these scalar versions instead: the same
maths (``docs/kinematics.md``: bones on the local x-axis, roots with the
identity orientation, ``"transport"`` or ``"reference"`` twist, zero-length
bones inheriting the parent's frame, NaN spreading to the subtree), on
Python floats with :mod:`math`. Tests check them against the vectorised
functions to 1e-12.

Shapes follow the vectorised functions: a pose is ``(J, 3)``, parameters
``(J, 6)`` with ``(w, l, 0, 0)`` per bone and ``(0, 0, 0, p)`` per root.
Rotations are unit quaternions ``(w, x, y, z)`` internally.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from labpipe.kinematics import reachable_order
from labpipe.quaternion import mul as _mul  # plain arithmetic: works on floats as on arrays
from labpipe.quaternion import rotate as _rotate_q

__all__ = ["pose_params", "params_positions", "ChainOrder"]

_Q = tuple[float, float, float, float]
_SMALL = 1e-4  # below this angle the rotation-vector series are used (as labpipe.quaternion)


def _from_rotvec(rx: float, ry: float, rz: float) -> _Q:
    sq = rx * rx + ry * ry + rz * rz
    theta = math.sqrt(sq)
    if theta < _SMALL:
        s = 0.5 - sq / 48.0 + sq * sq / 3840.0
    else:
        s = math.sin(0.5 * theta) / theta
    return math.cos(0.5 * theta), s * rx, s * ry, s * rz


def _to_rotvec(q: _Q) -> tuple[float, float, float]:
    w, x, y, z = q
    if w < 0.0:
        w, x, y, z = -w, -x, -y, -z
    n = math.sqrt(x * x + y * y + z * z)
    if n < 1e-8:
        scale = 2.0 / w if w != 0.0 else 2.0
    else:
        scale = 2.0 * math.atan2(n, w) / n
    return scale * x, scale * y, scale * z


def _minimal(vx: float, vy: float, vz: float) -> tuple[tuple[float, float, float], _Q]:
    """Minimal rotation from the x-axis to unit ``v``: rotation vector and quaternion.

    Folded (``v = -x``) turns by pi about z, like the vectorised version.
    """
    s2 = vy * vy + vz * vz
    s = math.sqrt(s2)
    theta = math.atan2(s, vx)
    if s == 0.0:
        rotvec = (0.0, 0.0, theta)
        if vx < 0.0:
            return rotvec, (0.0, 0.0, 0.0, 1.0)
        return rotvec, (1.0, 0.0, 0.0, 0.0)
    rotvec = (0.0, -theta * vz / s, theta * vy / s)
    one_plus = 1.0 + vx if vx >= 0.0 else s2 / (1.0 - vx)
    norm = 1.0 / math.sqrt(one_plus * one_plus + vz * vz + vy * vy)
    return rotvec, (one_plus * norm, 0.0, -vz * norm, vy * norm)


class ChainOrder:
    """A skeleton's parents and the order that visits every parent before its children."""

    def __init__(self, parents: NDArray[np.int64]) -> None:
        self.parents = [int(p) for p in np.asarray(parents)]
        self.order = list(reachable_order(np.asarray(parents)))


_NAN_PARAMS = (math.nan,) * 6


def pose_params(pose: NDArray[np.float64], chain: ChainOrder, frames: str = "transport") -> NDArray[np.float64]:
    """Lie parameters ``(J, 6)`` of one pose ``(J, 3)`` (per-frame bone lengths).

    Equal to ``inverse_kinematics(pose, parents, frames=frames)`` to
    rounding. A NaN joint makes its bone and its subtree NaN.
    """
    parents = chain.parents
    xyz = pose.tolist()
    out = [_NAN_PARAMS] * len(parents)
    rots: dict[int, _Q | None] = {}
    for j in chain.order:
        p = parents[j]
        x, y, z = xyz[j]
        if p < 0:
            rots[j] = (1.0, 0.0, 0.0, 0.0)
            out[j] = (0.0, 0.0, 0.0, x, y, z)
            continue
        rp = rots[p]
        px, py, pz = xyz[p]
        dx, dy, dz = x - px, y - py, z - pz
        dist = math.sqrt(dx * dx + dy * dy + dz * dz)
        if rp is None or dist != dist:  # NaN here or above
            rots[j] = None
            continue
        if dist <= 1e-12 * (1.0 + max(abs(px), abs(py), abs(pz))):  # zero-length bone: parent's frame
            rots[j] = rp
            out[j] = (0.0, 0.0, 0.0, dist, 0.0, 0.0)
            continue
        inv = 1.0 / dist
        ux, uy, uz = dx * inv, dy * inv, dz * inv
        if frames == "transport":
            w, q_local = _minimal(*_rotate_q((rp[0], -rp[1], -rp[2], -rp[3]), (ux, uy, uz)))
        else:
            q_abs = _minimal(ux, uy, uz)[1]
            w = _to_rotvec(_mul((rp[0], -rp[1], -rp[2], -rp[3]), q_abs))
            q_local = _from_rotvec(*w)
        rots[j] = _mul(rp, q_local)
        out[j] = (w[0], w[1], w[2], dist, 0.0, 0.0)
    return np.array(out, dtype=np.float64)


def params_positions(params: NDArray[np.float64], chain: ChainOrder) -> NDArray[np.float64]:
    """Positions ``(..., J, 3)`` of parameters ``(..., J, 6)``, for a few poses.

    Equal to ``forward_kinematics(params, parents)`` to rounding; loops over
    the poses in Python, so keep the leading size small (a forecast's
    ``H x I``).
    """
    parents = chain.parents
    lead = params.shape[:-2]
    flat = params.reshape((-1,) + params.shape[-2:]).tolist()
    out = np.empty((len(flat), len(parents), 3))
    for n, rows in enumerate(flat):
        rots: dict[int, _Q] = {}
        pos: dict[int, tuple[float, float, float]] = {}
        for j in chain.order:
            wx, wy, wz, tx, ty, tz = rows[j]
            q = _from_rotvec(wx, wy, wz)
            p = parents[j]
            if p < 0:
                rots[j], pos[j] = q, (tx, ty, tz)
            else:
                rots[j] = r = _mul(rots[p], q)
                ox, oy, oz = _rotate_q(r, (tx, ty, tz))
                px, py, pz = pos[p]
                pos[j] = (px + ox, py + oy, pz + oz)
            out[n, j] = pos[j]
    return out.reshape(lead + (len(parents), 3))
