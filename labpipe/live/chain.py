"""Kinematics of a handful of poses, for the live loop.

:func:`labpipe.kinematics.inverse_kinematics` and
:func:`~labpipe.kinematics.forward_kinematics` are vectorised over frames,
with a Python loop over joints that does a dozen NumPy calls per joint:
right for a whole session, but for *one* pose those calls work on arrays
of one element and their overhead dominates (about 1.6 ms for one 21-joint
fish pose, 2 µs of arithmetic). The live loop fits one pose per frame and
decodes a few forecast frames, so it uses these instead, with the same
maths (``docs/kinematics.md``: bones on the local x-axis, roots with the
identity orientation, ``"transport"`` or ``"reference"`` twist, zero-length
bones inheriting the parent's frame, NaN spreading to the subtree):

* :func:`pose_params` fits one pose on Python floats with :mod:`math`
  (rotations as unit quaternions ``(w, x, y, z)``);
* :func:`params_positions` decodes the ``H x I`` poses of a forecast
  together with rotation matrices: all local rotations in one vectorised
  Rodrigues formula, then one ``(N, 3, 3)`` product per joint.

Tests check both against the vectorised functions to 1e-10.

Shapes follow the vectorised functions: a pose is ``(J, 3)``, parameters
``(J, 6)`` with ``(w, l, 0, 0)`` per bone and ``(0, 0, 0, p)`` per root.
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


def pose_params(pose: NDArray[np.float64] | list, chain: ChainOrder, frames: str = "transport") -> NDArray[np.float64]:
    """Lie parameters ``(J, 6)`` of one pose ``(J, 3)`` (per-frame bone lengths; an array or J triples of floats).

    Equal to ``inverse_kinematics(pose, parents, frames=frames)`` to
    rounding. A NaN joint makes its bone and its subtree NaN.
    """
    parents = chain.parents
    xyz = pose.tolist() if isinstance(pose, np.ndarray) else pose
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


def _rotation_matrices(w: NDArray[np.float64]) -> NDArray[np.float64]:
    """Rotation matrices ``(..., 3, 3)`` of rotation vectors ``(..., 3)`` (Rodrigues).

    ``R = I + a [w]x + b [w]x²`` with ``a = sin θ / θ``, ``b = (1 - cos θ) / θ²``;
    below :data:`_SMALL` rad their Taylor series (no 0/0 at the identity).
    """
    sq = np.einsum("...i,...i->...", w, w)
    theta = np.sqrt(sq)
    small = theta < _SMALL
    safe = np.where(small, 1.0, theta)
    a = np.where(small, 1.0 - sq / 6.0, np.sin(safe) / safe)
    b = np.where(small, 0.5 - sq / 24.0, (1.0 - np.cos(safe)) / (safe * safe))
    x, y, z = w[..., 0], w[..., 1], w[..., 2]
    out = np.empty(w.shape[:-1] + (3, 3))
    out[..., 0, 0] = 1.0 - b * (y * y + z * z)
    out[..., 1, 1] = 1.0 - b * (x * x + z * z)
    out[..., 2, 2] = 1.0 - b * (x * x + y * y)
    bxy, bxz, byz = b * x * y, b * x * z, b * y * z
    out[..., 0, 1] = bxy - a * z
    out[..., 1, 0] = bxy + a * z
    out[..., 0, 2] = bxz + a * y
    out[..., 2, 0] = bxz - a * y
    out[..., 1, 2] = byz - a * x
    out[..., 2, 1] = byz + a * x
    return out


def params_positions(params: NDArray[np.float64], chain: ChainOrder,
                     root_rotation: NDArray[np.float64] | None = None) -> NDArray[np.float64]:
    """Positions ``(..., J, 3)`` of parameters ``(..., J, 6)``, for a few poses at once.

    Equal to ``forward_kinematics(params, parents)`` to rounding. Every
    joint's local rotation is built at once (Rodrigues, vectorised over
    poses and joints); the chain is then walked parent before child, one
    ``(N, 3, 3)`` product per joint for all ``N`` poses together: a forecast
    of ``H x I`` poses costs a few NumPy calls per joint, not per pose.

    ``root_rotation`` ``(..., 3, 3)``, if given, turns each pose's roots
    (and so the whole body about its root positions) by that rotation:
    ``R @ x`` for a body drawn in a frame ``R`` maps to the world, such as
    the heading frames of the canonical Lie-X features.
    """
    lead = params.shape[:-2]
    n_j = params.shape[-2]
    flat = params.reshape((-1, n_j, 6))
    local = _rotation_matrices(flat[..., :3])  # (N, J, 3, 3)
    t = flat[..., 3:6, None]  # (N, J, 3, 1)
    rot = np.empty_like(local)
    pos = np.empty(flat.shape[:2] + (3,))
    parents = chain.parents
    turn = None if root_rotation is None else np.reshape(root_rotation, (-1, 3, 3))
    for j in chain.order:
        p = parents[j]
        if p < 0:
            rot[:, j] = local[:, j] if turn is None else turn @ local[:, j]
            pos[:, j] = t[:, j, :, 0]
        else:
            np.matmul(rot[:, p], local[:, j], out=rot[:, j])
            pos[:, j] = pos[:, p] + (rot[:, j] @ t[:, j])[..., 0]
    return pos.reshape(lead + (n_j, 3))
