"""Multi-camera triangulation: 2-D tracks from synchronised views to one 3-D session.

Conventions
-----------
Cameras follow Anipose's ``calibration.toml`` (see :mod:`labpipe.camera`):
a world point ``X`` (mm) is seen by a camera at ``x_cam = R @ X + t`` with
``R`` the Rodrigues ``rotation`` vector and ``t`` the ``translation`` (mm);
``x_cam`` is divided by its depth, distorted with OpenCV's 5-coefficient
model ``(k1, k2, p1, p2, k3)`` and mapped through the 3x3 intrinsic
``matrix`` to pixels. Pixel coordinates are those of the tracker (SLEAP:
origin at the centre of the top-left pixel), the same frame the
calibration's corner detections used.

Method
------
1. Undistortion: every observed pixel is mapped to its undistorted
   normalised image coordinate by Newton's method on the distortion
   polynomial (quadratic convergence, to ~1e-15), not OpenCV's fixed-point
   iteration (5 steps, not exact under strong barrel distortion).
   Observations where the polynomial cannot be inverted (beyond the fold of
   an extrapolated distortion model) are treated as missing.
2. Linear triangulation (DLT) in normalised coordinates: each view gives
   two rows ``x * P3 - P1``, ``y * P3 - P2`` of the ``(2C, 4)`` system; the
   inhomogeneous ``(w = 1)`` normal equations ``(3, 3)`` are accumulated
   over views and solved in closed form, for all points at once. A second
   pass reweights each view by ``f / depth`` (its focal length in px over
   the point's depth), so the minimised residual is the undistorted pixel
   error rather than an algebraic one.
3. Robust view choice: a point whose worst used view reprojects more than
   ``max_reprojection_px`` away loses a view: every used view is tried out
   (leave-one-out, vectorised over points and views) and the one whose
   removal gives the smallest worst remaining error is dropped, until the
   point is consistent or only ``min_cameras`` views remain. A point still
   inconsistent then, or seen by fewer than ``min_cameras`` views, is NaN.
4. Optional refinement over time (``refine=``, :class:`Refinement`): each
   track is fitted jointly over a window of frames to its views, a
   temporal smoothness term and, optionally, constant bone lengths, as
   Anipose's ``triangulate_optim`` does (sparse Levenberg-Marquardt).

Steps 1-3 run over chunks of points (16,384 at a time, so every
intermediate array stays in cache) on a small thread pool; nothing loops
over frames in Python. Why this module has its own projection and
undistortion rather than calling :class:`labpipe.camera.Camera`'s: the
same model (tests check them against each other to 1e-9 px), written for
``(3, n)`` / ``(C, n)`` chunk layouts and without per-call copies.
"""

from __future__ import annotations

import math
import os
import warnings
from collections.abc import Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from labpipe import __version__
from labpipe.camera import distort_normalised, distortion_jacobian
from labpipe.errors import InputError
from labpipe.lie import so3_exp
from labpipe.session import Session, _now

__all__ = [
    "Refinement",
    "TriangulationResult",
    "refine_points",
    "reprojection_errors",
    "triangulate",
    "triangulate_points",
]

#: Default for :func:`triangulate`'s ``max_reprojection_px``.
DEFAULT_MAX_REPROJECTION_PX = 15.0
_CHUNK = 16384
_NEWTON_ITERS = 4
_NEWTON_TOL = 1e-12


# ------------------------------------------------------------ camera arrays
@dataclass(frozen=True)
class _Cam:
    """The numbers of one camera that the vectorised code needs."""

    name: str
    K: NDArray[np.float64]  # (3, 3) px
    dist: NDArray[np.float64]  # (5,) k1 k2 p1 p2 k3
    R: NDArray[np.float64]  # (3, 3) world -> camera
    t: NDArray[np.float64]  # (3,) mm

    @property
    def focal(self) -> float:
        return float(0.5 * (self.K[0, 0] + self.K[1, 1]))


def _camera_arrays(cam: Any, name: str | None = None) -> _Cam:
    """Read a :class:`labpipe.camera.Camera` (or anything with its attributes)."""
    K = np.asarray(cam.matrix, dtype=np.float64).reshape(3, 3)
    dist = np.zeros(5)
    d = np.asarray(cam.distortion, dtype=np.float64).ravel()
    dist[: min(5, d.size)] = d[:5]
    R = np.asarray(so3_exp(np.asarray(cam.rotation, dtype=np.float64).ravel()), dtype=np.float64)
    t = np.asarray(cam.translation, dtype=np.float64).ravel()
    return _Cam(str(name if name is not None else getattr(cam, "name", "")), K, dist, R, t)


# ---------------------------------------------------------- distortion model
def _distort(x: NDArray[np.float64], y: NDArray[np.float64], d: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """OpenCV's 5-coefficient distortion of normalised coordinates."""
    k1, k2, p1, p2, k3 = d
    x2, y2, xy = x * x, y * y, x * y
    r2 = x2 + y2
    rad = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    return x * rad + 2.0 * p1 * xy + p2 * (r2 + 2.0 * x2), y * rad + p1 * (r2 + 2.0 * y2) + 2.0 * p2 * xy


def _undistort_xy(xd: NDArray[np.float64], yd: NDArray[np.float64], d: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Invert :func:`_distort` by Newton's method; NaN where it does not converge.

    Starts from one fixed-point step (error O(k^2)), takes
    ``_NEWTON_ITERS`` Newton steps on all points, then continues only on
    the few not yet converged; a point whose distortion map is singular or
    folded (Jacobian determinant <= 0) or that does not converge is NaN.
    """
    if not np.any(d):
        return xd.copy(), yd.copy()
    k1, k2, _, _, k3 = d
    r2 = xd * xd + yd * yd
    rad = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    x, y = xd / rad, yd / rad
    for _ in range(_NEWTON_ITERS):
        x, y, _, det, rad = _newton_step(x, y, xd, yd, d)
    fx, fy = _distort(x, y, d)
    # converged, and on the unfolded sheet: radial factor and Jacobian positive
    todo = np.nonzero(~(np.abs(fx - xd) + np.abs(fy - yd) < _NEWTON_TOL) | ~(det > 0) | ~(rad > 0))[0]
    if todo.size:
        sx, sy, sxd, syd = x[todo], y[todo], xd[todo], yd[todo]
        for _ in range(30):
            sx, sy, res, det, rad = _newton_step(sx, sy, sxd, syd, d)
        good = (res < 1e-10) & (det > 0) & (rad > 0)
        x[todo] = np.where(good, sx, np.nan)
        y[todo] = np.where(good, sy, np.nan)
    return x, y


def _newton_step(x, y, xd, yd, d):  # type: ignore[no-untyped-def]
    """One Newton step of distort(x, y) = (xd, yd); also |residual|, det(J) and the radial factor before it."""
    k1, k2, p1, p2, k3 = d
    x2, y2, xy = x * x, y * y, x * y
    r2 = x2 + y2
    rad = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    drad2 = 2.0 * (k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2))  # 2 d rad / d r2
    fx = x * rad + 2.0 * p1 * xy + p2 * (r2 + 2.0 * x2) - xd
    fy = y * rad + p1 * (r2 + 2.0 * y2) + 2.0 * p2 * xy - yd
    a = rad + x2 * drad2 + 2.0 * p1 * y + 6.0 * p2 * x
    b = xy * drad2 + 2.0 * p1 * x + 2.0 * p2 * y
    c = rad + y2 * drad2 + 6.0 * p1 * y + 2.0 * p2 * x
    det = a * c - b * b
    inv = 1.0 / det
    return x - (c * fx - b * fy) * inv, y - (a * fy - b * fx) * inv, np.abs(fx) + np.abs(fy), det, rad


def _pixels_to_distorted(u: NDArray[np.float64], v: NDArray[np.float64], K: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    yd = (v - K[1, 2]) / K[1, 1]
    xd = (u - K[0, 2] - K[0, 1] * yd) / K[0, 0]
    return xd, yd


def reprojection_errors(points3d: NDArray[np.float64], points2d: NDArray[np.float64], cameras: Sequence[Any]) -> NDArray[np.float64]:
    """Pixel distance between observations and the reprojected 3-D points.

    Parameters
    ----------
    points3d : (..., 3)
        World points, mm.
    points2d : (C, ..., 2)
        Observations in each of the ``C`` cameras, px (NaN: missing).
    cameras
        ``C`` cameras, in the order of ``points2d``'s first axis.

    Returns
    -------
    (C, ...)
        Euclidean reprojection error, px; NaN where either side is NaN.
    """
    obs = np.asarray(points2d, dtype=np.float64)
    if obs.shape[0] != len(cameras):
        raise ValueError(f"points2d has {obs.shape[0]} cameras on axis 0, {len(cameras)} cameras given")
    out = np.empty(obs.shape[:-1])
    for k, cam in enumerate(cameras):
        out[k] = np.linalg.norm(cam.project(points3d) - obs[k], axis=-1)
    return out


# ------------------------------------------------------------ triangulation
@dataclass
class TriangulationResult:
    """What :func:`triangulate_points` returns.

    Attributes
    ----------
    points : (N, 3) float64
        World points, mm; NaN where not triangulated.
    errors : (N, C) float32
        Reprojection error of ``points`` in every camera that observed the
        point (used or dropped), px; NaN where unobserved or not triangulated.
    used : (N, C) bool
        The views each point was triangulated from.
    mean_error : (N,) float32
        Mean reprojection error over the used views, px (NaN where not triangulated).
    n_cameras : (N,) int16
        Number of views used (0 where not triangulated).
    confidence : (N,) float32 or None
        Mean of the given per-view confidences over the used views (NaN
        where none), when confidences were given.
    """

    points: NDArray[np.float64]
    errors: NDArray[np.float32]
    used: NDArray[np.bool_]
    mean_error: NDArray[np.float32]
    n_cameras: NDArray[np.int16]
    confidence: NDArray[np.float32] | None = None


def triangulate_points(
    points2d: NDArray[np.float64] | Sequence[NDArray[np.float64]],
    cameras: Sequence[Any],
    *,
    min_cameras: int = 2,
    max_reprojection_px: float | None = DEFAULT_MAX_REPROJECTION_PX,
    weights: Sequence[NDArray[np.float64]] | NDArray[np.float64] | None = None,
    confidence: Sequence[NDArray[np.float64]] | NDArray[np.float64] | None = None,
    threads: int | None = None,
) -> TriangulationResult:
    """Triangulate ``N`` points seen by ``C`` calibrated cameras (see the module docstring).

    Parameters
    ----------
    points2d : (C, N, 2), or C arrays (N, 2)
        Pixel observations per camera (NaN: not seen).
    cameras
        ``C`` cameras (:class:`labpipe.camera.Camera`), world frame in mm.
    min_cameras
        Fewest views a point must keep (>= 2).
    max_reprojection_px
        Worst tolerated reprojection error of a used view, px; views beyond
        it are dropped (worst-first by leave-one-out) while more than
        ``min_cameras`` remain, and a point still beyond it is NaN.
        ``None``: keep all views, no check.
    weights : (C, N), optional
        0 excludes a view (e.g. low tracker confidence); other values are
        treated as 1.
    confidence : (C, N), optional
        Per-view confidences to average over the used views.
    threads
        Worker threads for the chunks (default: the CPU count).
    """
    obs = [np.asarray(p, dtype=np.float64) for p in points2d]
    if len(obs) != len(cameras) or any(o.ndim != 2 or o.shape != obs[0].shape or o.shape[1] != 2 for o in obs):
        shapes = [o.shape for o in obs]
        raise ValueError(f"points2d must be (C={len(cameras)}, N, 2), got {len(obs)} arrays of shapes {shapes[:3]}")
    if min_cameras < 2:
        raise ValueError(f"min_cameras must be >= 2, got {min_cameras}")
    cams = [c if isinstance(c, _Cam) else _camera_arrays(c) for c in cameras]
    n_cam, n = len(obs), obs[0].shape[0]
    wts = None if weights is None else [np.asarray(w) for w in weights]
    confs = None if confidence is None else [np.asarray(c) for c in confidence]
    points = np.empty((n, 3))
    errors = np.empty((n, n_cam), dtype=np.float32)
    used = np.empty((n, n_cam), dtype=bool)
    mean_err = np.empty(n, dtype=np.float32)
    n_used = np.empty(n, dtype=np.int16)
    mean_conf = None if confs is None else np.empty(n, dtype=np.float32)
    thr = math.inf if max_reprojection_px is None else float(max_reprojection_px)
    # chunks are independent, so results do not depend on the chunking
    starts = range(0, n, _CHUNK)
    G = _normal_coefficients(cams)

    def work(s: int) -> None:
        e = min(n, s + _CHUNK)
        o = np.stack([ob[s:e] for ob in obs])  # (C, m, 2), in cache
        valid = np.isfinite(o).all(axis=-1)
        if wts is not None:
            valid &= np.stack([w[s:e] for w in wts]) > 0
        X, E, U = _triangulate_chunk(o, valid, cams, G, min_cameras, thr)  # (3, m), (C, m), (C, m)
        points[s:e] = X.T
        errors[s:e] = E.T
        used[s:e] = U.T
        k = U.sum(0)
        n_used[s:e] = k
        with np.errstate(invalid="ignore", divide="ignore"):
            mean_err[s:e] = np.where(k > 0, np.where(U, E, 0.0).sum(0) / k, np.nan)
            if confs is not None:
                c = np.stack([cf[s:e] for cf in confs]).astype(np.float64)
                ok = U & np.isfinite(c)
                kc = ok.sum(0)
                mean_conf[s:e] = np.where(kc > 0, np.where(ok, c, 0.0).sum(0) / kc, np.nan)

    n_threads = max(1, min(threads or os.cpu_count() or 1, len(starts)))
    if n_threads == 1:
        for s in starts:
            work(s)
    else:
        with ThreadPoolExecutor(n_threads) as pool:
            list(pool.map(work, starts))
    return TriangulationResult(points, errors, used, mean_err, n_used, mean_conf)


def _normal_coefficients(cams: list[_Cam]) -> NDArray[np.float64]:
    """(9, 4C) map from per-view sums to the normal equations of the DLT.

    With view weights ``w`` and undistorted normalised ``(x, y)``, the rows
    of view ``c`` are ``(x r3 - r1) . X = t1 - x t3`` and
    ``(y r3 - r2) . X = t2 - y t3`` (``ri`` the rows of ``R``). Their normal
    equations ``M X = v`` are linear in the four per-view numbers
    ``w^2 (x^2 + y^2)``, ``w^2 x``, ``w^2 y``, ``w^2``, so ``[M | v]``
    (6 unique entries of the symmetric ``M``, then ``v``) is one matrix
    product of these features with the constant returned here.
    """
    idx = [(0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2)]
    G = np.zeros((9, 4 * len(cams)))
    for c, cam in enumerate(cams):
        r1, r2, r3 = cam.R
        t1, t2, t3 = cam.t
        for m, (i, j) in enumerate(idx):
            G[m, 4 * c + 0] = r3[i] * r3[j]
            G[m, 4 * c + 1] = -(r3[i] * r1[j] + r1[i] * r3[j])
            G[m, 4 * c + 2] = -(r3[i] * r2[j] + r2[i] * r3[j])
            G[m, 4 * c + 3] = r1[i] * r1[j] + r2[i] * r2[j]
        for i in range(3):
            G[6 + i, 4 * c + 0] = -r3[i] * t3
            G[6 + i, 4 * c + 1] = r3[i] * t1 + r1[i] * t3
            G[6 + i, 4 * c + 2] = r3[i] * t2 + r2[i] * t3
            G[6 + i, 4 * c + 3] = -(r1[i] * t1 + r2[i] * t2)
    return G


def _solve_views(
    xn: NDArray[np.float64], yn: NDArray[np.float64], w2: NDArray[np.float64], G: NDArray[np.float64]
) -> NDArray[np.float64]:
    """Weighted DLT for (C, n) normalised coordinates and squared weights -> X (3, n), NaN if singular."""
    n_cam, n = xn.shape
    F = np.empty((n_cam, 4, n))
    np.multiply(w2, xn, out=F[:, 1])
    np.multiply(w2, yn, out=F[:, 2])
    F[:, 0] = F[:, 1] * xn + F[:, 2] * yn
    F[:, 3] = w2
    # einsum, not BLAS: a (9, 4C) x (4C, n) product is too small to gain from
    # BLAS threads, and those threads thrash when the cores are busy
    m00, m01, m02, m11, m12, m22, v0, v1, v2 = np.einsum("ij,jn->in", G, F.reshape(4 * n_cam, n))
    c00 = m11 * m22 - m12 * m12
    c01 = m02 * m12 - m01 * m22
    c02 = m01 * m12 - m02 * m11
    c11 = m00 * m22 - m02 * m02
    c12 = m01 * m02 - m00 * m12
    c22 = m00 * m11 - m01 * m01
    det = m00 * c00 + m01 * c01 + m02 * c02
    tr = m00 + m11 + m22
    ok = np.abs(det) > 1e-10 * tr * tr * tr
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), np.nan)
    return np.stack([(c00 * v0 + c01 * v1 + c02 * v2) * inv,
                     (c01 * v0 + c11 * v1 + c12 * v2) * inv,
                     (c02 * v0 + c12 * v1 + c22 * v2) * inv])


def _triangulate_chunk(
    obs: NDArray[np.float64], valid: NDArray[np.bool_], cams: list[_Cam], G: NDArray[np.float64],
    min_cameras: int, thr: float,
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.bool_]]:
    """One chunk: obs (C, n, 2) px, valid (C, n) -> points (n, 3), errors (n, C), used (n, C)."""
    n_cam, n = valid.shape
    xn = np.empty((n_cam, n))
    yn = np.empty((n_cam, n))
    for k, c in enumerate(cams):
        u = np.where(valid[k], obs[k, :, 0], c.K[0, 2])
        v = np.where(valid[k], obs[k, :, 1], c.K[1, 2])
        xd, yd = _pixels_to_distorted(u, v, c.K)
        xn[k], yn[k] = _undistort_xy(xd, yd, c.dist)
    w = valid & np.isfinite(xn) & np.isfinite(yn)
    xn[~w] = 0.0
    yn[~w] = 0.0
    R3 = np.stack([c.R[2] for c in cams])  # (C, 3)
    t3 = np.array([c.t[2] for c in cams])[:, None]
    focal = np.array([c.focal for c in cams])[:, None]
    ou = obs[..., 0]
    ov = obs[..., 1]

    def solve(use: NDArray[np.bool_], sub: slice | NDArray[np.int64] = slice(None)) -> NDArray[np.float64]:
        # first pass: algebraic error; second: each view weighted by f / depth
        # (squared weights), i.e. the undistorted pixel error
        wt = use.astype(np.float64)
        X = _solve_views(xn[:, sub], yn[:, sub], wt, G)
        depth = np.einsum("cj,jn->cn", R3, X) + t3
        rw = np.where(depth > 1e-9, focal / np.where(depth > 1e-9, depth, 1.0), 0.0) * wt
        return _solve_views(xn[:, sub], yn[:, sub], rw * rw, G)

    def errs(X: NDArray[np.float64], sub: slice | NDArray[np.int64] = slice(None)) -> NDArray[np.float64]:
        out = np.empty((n_cam, X.shape[1]))
        for k, c in enumerate(cams):
            pu, pv = _project_cols(X, c)
            out[k] = np.hypot(pu - ou[k, sub], pv - ov[k, sub])
        return out

    use = w & (w.sum(0) >= min_cameras)
    X = solve(use)
    E = errs(X)  # (C, n), NaN for unobserved or behind a camera
    if math.isfinite(thr):
        for _ in range(n_cam - min_cameras):
            worst = _worst(E, use)
            bad = np.nonzero((worst > thr) & (use.sum(0) > min_cameras))[0]
            if bad.size == 0:
                break
            # leave-one-out over the views each bad point still uses
            base = use[:, bad]
            best_err = np.full(bad.size, np.inf)
            best_k = np.full(bad.size, -1)
            best_X = np.full((3, bad.size), np.nan)
            for k in range(n_cam):
                if not base[k].any():
                    continue
                cand = base.copy()
                cand[k] = False
                Xk = solve(cand, bad)
                wk = _worst(errs(Xk, bad), cand)
                better = base[k] & (wk < best_err)
                best_err = np.where(better, wk, best_err)
                best_k = np.where(better, k, best_k)
                best_X[:, better] = Xk[:, better]
            ok = best_k >= 0
            rows, ks = bad[ok], best_k[ok]
            use[ks, rows] = False
            X[:, rows] = best_X[:, ok]
            E[:, rows] = errs(X[:, rows], rows)
    fail = ~(use.sum(0) >= min_cameras) | ~np.isfinite(X).all(0) | (_worst(E, use) > thr)
    X[:, fail] = np.nan
    E[:, fail] = np.nan
    use[:, fail] = False
    E[~w] = np.nan
    return X, E, use


def _worst(E: NDArray[np.float64], use: NDArray[np.bool_]) -> NDArray[np.float64]:
    """Largest error over the used views (inf if one is NaN: behind a camera), -inf if none."""
    return np.where(use, np.where(np.isnan(E), np.inf, E), -np.inf).max(0)


def _project_cols(X: NDArray[np.float64], c: _Cam) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Project (3, n) world points (mm) -> pixel rows u, v (n,); NaN behind the camera."""
    R, t = c.R, c.t
    z = R[2, 0] * X[0] + R[2, 1] * X[1] + R[2, 2] * X[2] + t[2]
    z = np.where(z > 1e-9, z, np.nan)
    xn = (R[0, 0] * X[0] + R[0, 1] * X[1] + R[0, 2] * X[2] + t[0]) / z
    yn = (R[1, 0] * X[0] + R[1, 1] * X[1] + R[1, 2] * X[2] + t[1]) / z
    xd, yd = _distort(xn, yn, c.dist)
    K = c.K
    return K[0, 0] * xd + K[0, 1] * yd + K[0, 2], K[1, 1] * yd + K[1, 2]


# ------------------------------------------------------- least squares
@dataclass
class _LMResult:
    x: NDArray[np.float64]
    cost: float
    initial_cost: float
    iterations: int
    converged: bool


def _robust_weights(res: NDArray[np.float64], robust_px: float | None, n_pairs: int | None = None) -> NDArray[np.float64]:
    """Per-residual IRLS weights of the Huber loss on the 2-D error norm of the first ``n_pairs`` pairs."""
    w = np.ones_like(res)
    if robust_px is None:
        return w
    k = res.size // 2 if n_pairs is None else n_pairs
    e = np.hypot(res[0:2 * k:2], res[1:2 * k:2])
    w[: 2 * k] = np.repeat(np.where(e <= robust_px, 1.0, robust_px / np.maximum(e, 1e-300)), 2)
    return w


def _robust_cost(res: NDArray[np.float64], robust_px: float | None, n_pairs: int | None = None) -> float:
    """Half the sum of squares, with Huber(|e|) on the first ``n_pairs`` residual pairs (px^2)."""
    if robust_px is None:
        return float(0.5 * np.dot(res, res))
    k = res.size // 2 if n_pairs is None else n_pairs
    e = np.hypot(res[0:2 * k:2], res[1:2 * k:2])
    rest = res[2 * k:]
    return float(np.sum(np.where(e <= robust_px, 0.5 * e * e, robust_px * (e - 0.5 * robust_px)))
                 + 0.5 * np.dot(rest, rest))


def _levenberg_marquardt(model: Any, x0: NDArray[np.float64], robust_px: float | None, max_iter: int,
                         n_pairs: int | None = None) -> _LMResult:
    """Levenberg-Marquardt with Marquardt scaling on a sparse Jacobian, IRLS for the Huber loss.

    ``model(x, jac)`` returns the residual vector and (if ``jac``) its
    sparse Jacobian; the first ``n_pairs`` residual pairs (default all) are
    2-D pixel errors under a Huber loss at ``robust_px``, the rest plain
    squares. Each step solves ``(J'WJ + lam diag(J'WJ)) dx = -J'Wr`` (dense
    below 4000 parameters, else a sparse LU), is accepted when the cost
    falls, and adapts ``lam``. Stops when a step lowers the cost by less
    than 1e-12 of it, or no step lowers it.
    """
    import scipy.sparse as sp
    from scipy.sparse.linalg import spsolve

    x = x0.copy()
    res, J = model(x, True)
    cost = _robust_cost(res, robust_px, n_pairs)
    initial = cost
    lam = 1e-3
    converged = False
    it = 0
    for it in range(1, max_iter + 1):
        w = _robust_weights(res, robust_px, n_pairs)
        H = (J.T @ (sp.diags(w) @ J)).tocsc()
        g = J.T @ (w * res)
        if cost <= 1e-20 * res.size or not np.max(np.abs(g), initial=0.0) > 0:
            converged = True  # an exact fit
            break
        diag = H.diagonal().copy()
        diag[diag <= 0] = 1e-12
        improved = False
        for _ in range(12):  # raise the damping at most 4^12-fold per iteration
            A = H + sp.diags(lam * diag, format="csc")
            dx = np.linalg.solve(A.toarray(), -g) if A.shape[0] <= 4000 else spsolve(A, -g)
            x_new = x + dx
            res_new = model(x_new, False)[0]
            cost_new = _robust_cost(res_new, robust_px, n_pairs) if np.all(np.isfinite(res_new)) else math.inf
            if cost_new < cost:
                improved = True
                lam = max(lam / 3.0, 1e-12)
                break
            if cost_new <= cost * (1.0 + 1e-10):
                break  # flat to rounding: at the minimum
            lam *= 4.0
        if not improved:
            converged = True  # no step lowers the cost: at a minimum (to rounding)
            break
        rel = (cost - cost_new) / max(cost, 1e-300)
        x, cost = x_new, cost_new
        res, J = model(x, True)
        if rel < 1e-12 or np.max(np.abs(dx)) < 1e-12 * (1.0 + np.max(np.abs(x))):
            converged = True
            break
    return _LMResult(x, cost, initial, it, converged)


# ------------------------------------------------------------ refinement
@dataclass(frozen=True)
class Refinement:
    """Settings of the optional spatiotemporal refinement of :func:`triangulate`.

    After the per-frame DLT, every individual's points in a window of
    frames are refined jointly (as Anipose's ``triangulate_optim`` does),
    minimising the sum of (every term in px^2):

    - the squared reprojection error of every view the DLT used (Huber
      beyond ``robust_px``) and, for points the DLT could not triangulate,
      of every view that saw them;
    - ``(w * D)^2`` per point and frame, ``D`` the ``smooth_order``-th
      finite difference of its track (mm per frame for 1, the velocity;
      mm per frame^2 for 2, the acceleration), with ``w = smooth_weight``
      px/mm if ``smooth_relative`` is false, else ``smooth_weight / m``,
      ``m`` the mean absolute frame-to-frame change (mm) of the DLT track
      after a 7-frame median filter: the smoothing then adapts to how much
      the animal moves (aniposelib's normalisation);
    - ``(length_weight * 100 * (|X[a] - X[b]| - L_ab) / L_ab)^2`` for every
      bone of the skeleton (``0``, the default, disables it): the bone's
      deviation in percent of ``L_ab``, its median length over frames in
      the current estimate (re-estimated between ``passes``); aniposelib's
      form of limb constraints.

    Weights are px per mm (smoothness) and px per percent (lengths). The defaults are those of sleap-anipose's
    ``triangulate`` (``scale_smooth = 4`` on the velocity relative to the
    typical motion, reprojection loss threshold 15 px, no limb
    constraints), so a labpipe refinement and a sleap-anipose one differ
    by the calibration, the robust loss (Huber here, aniposelib's
    square-root tail there) and the DLT's view selection. A track missing in some
    frames is filled there (linear start, then fitted to the views and
    constraints that hold it); a point no camera saw stays NaN.
    """

    smooth_weight: float = 4.0
    smooth_order: int = 1
    smooth_relative: bool = True
    length_weight: float = 0.0
    robust_px: float = 15.0
    window: int = 2000
    overlap: int = 40
    passes: int = 1
    max_iter: int = 30

    def __post_init__(self) -> None:
        if self.smooth_order not in (1, 2):
            raise ValueError(f"smooth_order must be 1 (velocity) or 2 (acceleration), got {self.smooth_order}")
        if self.smooth_weight < 0 or self.length_weight < 0 or not self.robust_px > 0:
            raise ValueError("smooth_weight and length_weight must be >= 0 and robust_px > 0")

    def as_dict(self) -> dict[str, Any]:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


def _interpolate_missing(X: NDArray[np.float64]) -> NDArray[np.float64]:
    """(T, J, 3): fill NaN points of each joint by linear interpolation in time (ends held)."""
    out = X.copy()
    t = np.arange(X.shape[0])
    for j in range(X.shape[1]):  # joints, not frames
        ok = np.isfinite(X[:, j]).all(-1)
        if ok.any() and not ok.all():
            for d in range(3):
                out[~ok, j, d] = np.interp(t[~ok], t[ok], X[ok, j, d])
    return out


def _typical_motion(X: NDArray[np.float64]) -> float:
    """Mean |frame-to-frame change| (mm) of a (T, J, 3) track after a 7-frame running median."""
    from numpy.lib.stride_tricks import sliding_window_view

    if X.shape[0] < 8:
        return float("nan")
    pad = np.concatenate([np.repeat(X[:1], 3, 0), X, np.repeat(X[-1:], 3, 0)])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        med = np.nanmedian(sliding_window_view(pad, 7, axis=0), axis=-1)
        return float(np.nanmean(np.abs(np.diff(med, axis=0))))


def _refine_track(
    X0: NDArray[np.float64], obs: NDArray[np.float64], fit: NDArray[np.bool_], cams: list[_Cam],
    bones: NDArray[np.int64], lengths: NDArray[np.float64], ref: Refinement, ws: float,
) -> NDArray[np.float64]:
    """One individual, one window: X0 (T, J, 3), obs (C, T, J, 2), fit (C, T, J) -> refined (T, J, 3)."""
    import scipy.sparse as sp

    T, J = X0.shape[:2]
    var = np.isfinite(X0).all(-1)  # (T, J) points that are unknowns
    idx = np.full((T, J), -1)
    idx[var] = np.arange(int(var.sum()))
    x0 = X0[var].ravel()
    # observations
    cc, tt, jj = np.nonzero(fit & var[None])
    oxy = obs[cc, tt, jj]
    ov = idx[tt, jj]
    R = np.stack([c.R for c in cams])
    tr = np.stack([c.t for c in cams])
    Kf = np.stack([[c.K[0, 0], c.K[1, 1], c.K[0, 2], c.K[1, 2]] for c in cams])
    D = np.stack([c.dist for c in cams])
    # finite-difference stencils along time: velocity (-1, 1) or acceleration (1, -2, 1)
    stencil = np.array([-1.0, 1.0]) if ref.smooth_order == 1 else np.array([1.0, -2.0, 1.0])
    ns = stencil.size
    a_ok = np.ones((T - ns + 1, J), dtype=bool) if T >= ns else np.zeros((0, J), dtype=bool)
    for k in range(ns):
        a_ok &= var[k:T - ns + 1 + k]
    at, aj = np.nonzero(a_ok)
    a_idx = [idx[at + k, aj] for k in range(ns)]
    # bones
    if bones.size:
        b_ok = var[:, bones[:, 0]] & var[:, bones[:, 1]] & np.isfinite(lengths)[None]
        bt, bb = np.nonzero(b_ok)
        ba, bc = idx[bt, bones[bb, 0]], idx[bt, bones[bb, 1]]
        bl = lengths[bb]
        keep = bl > 1e-6
        ba, bc, bl = ba[keep], bc[keep], bl[keep]
    else:
        ba = bc = np.zeros(0, dtype=np.int64)
        bl = np.zeros(0)
    if ref.length_weight == 0:
        ba = bc = np.zeros(0, dtype=np.int64)
        bl = np.zeros(0)
    n_o, n_a, n_b = cc.size, at.size, ba.size
    wl = ref.length_weight
    n_par = x0.size

    def model(x: NDArray[np.float64], jac: bool) -> tuple[NDArray[np.float64], Any]:
        P = x.reshape(-1, 3)
        Xo = P[ov]
        Rm = R[cc]
        Xc = np.einsum("mij,mj->mi", Rm, Xo) + tr[cc]
        z = np.where(Xc[:, 2] > 1e-6, Xc[:, 2], 1e-6)
        xn, yn = Xc[:, 0] / z, Xc[:, 1] / z
        xd, yd = distort_normalised(xn, yn, D[cc])
        f = Kf[cc]
        r_o = np.stack([f[:, 0] * xd + f[:, 2] - oxy[:, 0], f[:, 1] * yd + f[:, 3] - oxy[:, 1]], -1)
        r_a = ws * sum(s * P[a] for s, a in zip(stencil, a_idx)) if n_a else np.zeros((0, 3))
        dv = P[ba] - P[bc]
        ln = np.linalg.norm(dv, axis=-1)
        r_b = wl * 100.0 * (ln / bl - 1.0)
        res = np.concatenate([r_o.ravel(), r_a.ravel(), r_b])
        if not jac:
            return res, None
        ja, jb, jc = distortion_jacobian(xn, yn, D[cc])
        iz = 1.0 / z
        # d pixel / d Xc = diag(f) [[ja, jb], [jb, jc]] [[1/z, 0, -x/z], [0, 1/z, -y/z]]
        Jn = np.zeros((n_o, 2, 3))
        Jn[:, 0, 0] = f[:, 0] * ja * iz
        Jn[:, 0, 1] = f[:, 0] * jb * iz
        Jn[:, 0, 2] = -f[:, 0] * (ja * xn + jb * yn) * iz
        Jn[:, 1, 0] = f[:, 1] * jb * iz
        Jn[:, 1, 1] = f[:, 1] * jc * iz
        Jn[:, 1, 2] = -f[:, 1] * (jb * xn + jc * yn) * iz
        Jo = Jn @ Rm  # (n_o, 2, 3)
        rows_o = np.repeat(np.arange(2 * n_o).reshape(n_o, 2, 1), 3, axis=2)
        cols_o = np.repeat((3 * ov[:, None] + np.arange(3))[:, None, :], 2, axis=1)
        base_a = 2 * n_o
        ra = base_a + 3 * np.arange(n_a)[:, None] + np.arange(3)  # (n_a, 3)
        rows_a = np.concatenate([ra] * ns, 0).ravel()
        cols_a = np.concatenate([3 * a[:, None] + np.arange(3) for a in a_idx], 0).ravel()
        vals_a = np.concatenate([np.full(3 * n_a, ws * s) for s in stencil])
        base_b = base_a + 3 * n_a
        u = dv / (np.maximum(ln, 1e-9) * bl)[:, None] * (100.0 * wl)
        rb_ = np.repeat(base_b + np.arange(n_b), 3)
        rows_b = np.concatenate([rb_, rb_])
        cols_b = np.concatenate([(3 * ba[:, None] + np.arange(3)).ravel(), (3 * bc[:, None] + np.arange(3)).ravel()])
        vals_b = np.concatenate([u.ravel(), -u.ravel()])
        Jm = sp.csr_matrix(
            (np.concatenate([Jo.ravel(), vals_a, vals_b]),
             (np.concatenate([rows_o.ravel(), rows_a, rows_b]), np.concatenate([cols_o.ravel(), cols_a, cols_b]))),
            shape=(res.size, n_par),
        )
        return res, Jm

    sol = _levenberg_marquardt(model, x0, ref.robust_px, ref.max_iter, n_pairs=n_o)
    out = np.full_like(X0, np.nan)
    out[var] = sol.x.reshape(-1, 3)
    return out


def _bone_lengths(X: NDArray[np.float64], bones: NDArray[np.int64]) -> NDArray[np.float64]:
    """Median length of each bone over frames, (B,); NaN where never seen."""
    if bones.size == 0:
        return np.zeros(0)
    d = np.linalg.norm(X[:, bones[:, 0]] - X[:, bones[:, 1]], axis=-1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return np.nanmedian(d, axis=0)


def refine_points(
    points: NDArray[np.float64], points2d: NDArray[np.float64], fit: NDArray[np.bool_], cameras: Sequence[Any],
    bones: Sequence[tuple[int, int]] = (), refinement: Refinement = Refinement(),
) -> NDArray[np.float64]:
    """Spatiotemporal refinement of one individual's triangulated track (see :class:`Refinement`).

    Parameters
    ----------
    points : (T, J, 3)
        Initial world points, mm (NaN: missing).
    points2d : (C, T, J, 2)
        Observations, px.
    fit : (C, T, J) bool
        Which observations to fit.
    cameras
        ``C`` cameras.
    bones
        ``(parent, child)`` joint pairs whose length is held near constant.

    Returns
    -------
    (T, J, 3)
        Refined points, mm.
    """
    cams = [c if isinstance(c, _Cam) else _camera_arrays(c) for c in cameras]
    b = np.asarray(list(bones), dtype=np.int64).reshape(-1, 2)
    X = _interpolate_missing(np.asarray(points, dtype=np.float64))
    T = X.shape[0]
    ws = refinement.smooth_weight
    if refinement.smooth_relative:
        m = _typical_motion(X)
        ws = ws / max(m, 1e-2) if math.isfinite(m) else ws
    win, ov = max(10, refinement.window), max(0, min(refinement.overlap, refinement.window // 4))
    for _ in range(max(1, refinement.passes)):
        lengths = _bone_lengths(X, b)
        out = X.copy()
        start = 0
        while start < T:
            lo, hi = max(0, start - ov), min(T, start + win + ov)
            part = _refine_track(X[lo:hi], points2d[:, lo:hi], fit[:, lo:hi], cams, b, lengths, refinement, ws)
            out[start:min(T, start + win)] = part[start - lo:start - lo + min(win, T - start)]
            start += win
        X = out
    return X


# ---------------------------------------------------------------- sessions
def triangulate(
    sessions_by_camera: Mapping[str, Session],
    cameras: Mapping[str, Any],
    min_cameras: int = 2,
    max_reprojection_px: float | None = DEFAULT_MAX_REPROJECTION_PX,
    *,
    min_confidence: float | None = None,
    units: str = "mm",
    threads: int | None = None,
    refine: bool | Refinement = False,
) -> Session:
    """One 3-D session (world frame) from synchronised 2-D sessions of calibrated cameras.

    Parameters
    ----------
    sessions_by_camera
        2-D pixel sessions ``(T, I, J, 2)`` keyed by camera name; frame
        ``k`` of every view must be the same instant (synchronised videos),
        individuals are matched by position along axis 1, bodyparts by name.
    cameras
        Calibration keyed by camera name (:func:`labpipe.camera.load_cameras`
        or :func:`labpipe.lift.calibrate.calibrate`); must hold exactly the
        tracked cameras (pass a sub-dict to triangulate from fewer views).
    min_cameras
        Fewest views per point (>= 2); fewer gives NaN.
    max_reprojection_px
        Worst tolerated reprojection error of a used view, px (see
        :func:`triangulate_points`); ``None`` disables view selection.
    min_confidence
        Views whose tracker confidence is below this are not used (views
        with NaN confidence are used).
    units
        Units of the calibration's translations (Anipose: mm); the output's units.
    threads
        Worker threads (default: CPU count).
    refine
        ``True`` (:class:`Refinement` defaults) or a :class:`Refinement`:
        after the per-frame DLT, refine each individual's track jointly
        over time (reprojection error + temporal smoothness + optionally
        constant lengths of the skeleton's bones), like Anipose's
        ``triangulate_optim``. Much slower than the DLT (a sparse
        least-squares solve per window of frames: 1-6 ms per frame of 15
        points on a 2-core machine). ``False`` (default): the DLT result.

    Returns
    -------
    Session
        ``(T, I, J, 3)`` world positions in ``units``, NaN where not
        triangulated; ``confidence`` the mean 2-D confidence of the used
        views; ``extras["reprojection_error"]`` ``(T, I, J)`` float32, the
        mean reprojection error over the used views (px),
        ``extras["n_cameras"]`` ``(T, I, J)`` int16, the number of views used,
        ``extras["reprojection_error_per_camera"]`` ``(T, I, J, C)`` float32,
        every observing view's error (px, dropped views included) and
        ``extras["cameras_used"]`` ``(T, I, J, C)`` (bool as uint8), cameras
        in the order of the provenance entry's ``cameras``.

    Raises
    ------
    InputError
        Cameras without calibration or calibrated cameras without tracks,
        different frame counts, individuals or bodyparts between views, or
        views that are not 2-D pixel tracks.
    """
    if not sessions_by_camera:
        raise InputError("<sessions>", "no camera views given to triangulate")
    names = list(sessions_by_camera)
    views = [sessions_by_camera[k] for k in names]
    src = {k: _source(s, k) for k, s in zip(names, views)}
    missing_cal = [k for k in names if k not in cameras]
    if missing_cal:
        raise InputError(
            src[missing_cal[0]],
            f"the calibration has no camera {', '.join(map(repr, missing_cal))} "
            f"(it has {', '.join(map(repr, cameras)) or 'none'}); tracks were given for {', '.join(map(repr, names))}",
        )
    missing_trk = [k for k in cameras if k not in sessions_by_camera]
    if missing_trk:
        raise InputError(
            "<calibration>",
            f"calibrated camera(s) {', '.join(map(repr, missing_trk))} have no tracks (tracks were given for "
            f"{', '.join(map(repr, names))}); pass only the calibrated cameras you have tracks for",
        )
    ref = views[0]
    for k, s in zip(names, views):
        if s.n_dims != 2:
            raise InputError(src[k], f"view {k!r} has {s.n_dims}-D keypoints; triangulation needs 2-D pixel tracks")
        if s.units not in ("px", "au"):
            raise InputError(src[k], f"view {k!r} is in {s.units!r}; triangulation needs pixel coordinates")
        if s.n_frames != ref.n_frames:
            counts = ", ".join(f"{m}: {v.n_frames}" for m, v in zip(names, views))
            raise InputError(src[k], f"views have different frame counts ({counts}); synchronise/trim them first")
        if s.n_individuals != ref.n_individuals:
            counts = ", ".join(f"{m}: {v.n_individuals}" for m, v in zip(names, views))
            raise InputError(src[k], f"views have different numbers of individuals ({counts})")
        if tuple(s.skeleton.joint_names) != tuple(ref.skeleton.joint_names):
            a, b = set(ref.skeleton.joint_names), set(s.skeleton.joint_names)
            detail = (
                f"only in {names[0]!r}: {', '.join(sorted(a - b)) or '-'}; only in {k!r}: {', '.join(sorted(b - a)) or '-'}"
                if a != b else "same names in a different order"
            )
            raise InputError(src[k], f"view {k!r} has different bodyparts from view {names[0]!r} ({detail})")
        if not math.isclose(s.fps, ref.fps, rel_tol=1e-6):
            warnings.warn(f"views have different fps ({names[0]}: {ref.fps}, {k}: {s.fps}); using {ref.fps}", stacklevel=2)

    t, i, j = ref.keypoints.shape[:3]
    obs = [s.keypoints.reshape(-1, 2) for s in views]  # C views of (N, 2), no copies
    conf = [np.asarray(s.confidence).reshape(-1) for s in views]
    weights = None
    if min_confidence is not None:
        weights = [np.isnan(c) | (c >= min_confidence) for c in conf]
    cam_list = [cameras[k] for k in names]
    res = triangulate_points(
        obs, cam_list, min_cameras=min_cameras, max_reprojection_px=max_reprojection_px, weights=weights,
        confidence=conf, threads=threads,
    )
    refinement = Refinement() if refine is True else (refine or None)
    if refinement is not None:
        res = _refine_session(res, obs, weights, conf, cam_list, ref, (t, i, j), refinement)
    n_used = res.n_cameras
    extras: dict[str, NDArray[Any]] = {
        "reprojection_error": res.mean_error.reshape(t, i, j),
        "n_cameras": n_used.reshape(t, i, j),
        "reprojection_error_per_camera": res.errors.reshape(t, i, j, len(names)),
        "cameras_used": res.used.view(np.uint8).reshape(t, i, j, len(names)),
    }
    provenance: list[dict[str, Any]] = []
    for k, s in zip(names, views):
        provenance.extend({**p, "camera": k} for p in s.provenance)
    cal = {k: _camera_summary(cameras[k]) for k in names}
    provenance.append({
        "step": "triangulate",
        "time": _now(),
        "labpipe_version": __version__,
        "cameras": names,
        "method": "DLT (normal equations, depth-reweighted) + leave-one-out view selection",
        "min_cameras": int(min_cameras),
        "max_reprojection_px": None if max_reprojection_px is None else float(max_reprojection_px),
        "min_confidence": None if min_confidence is None else float(min_confidence),
        "calibration": cal,
        "sources": src,
        "triangulated_fraction": float(np.mean(n_used > 0)) if n_used.size else 0.0,
        "refinement": None if refinement is None else refinement.as_dict(),
    })
    return Session(
        keypoints=res.points.reshape(t, i, j, 3),
        skeleton=ref.skeleton,
        fps=ref.fps,
        units=units,
        confidence=res.confidence.reshape(t, i, j),
        timestamps=ref.timestamps,
        individuals=ref.individuals,
        provenance=provenance,
        extras=extras,
    )


def _refine_session(
    res: TriangulationResult, obs: list[NDArray[np.float64]], weights: list[NDArray[np.bool_]] | None,
    conf: list[NDArray[Any]], cameras: list[Any], ref: Session, shape: tuple[int, int, int], refinement: Refinement,
) -> TriangulationResult:
    """Refine every individual of a DLT result (flat (N, ...) arrays in and out)."""
    t, i, j = shape
    n_cam = len(obs)
    cams = [_camera_arrays(c) for c in cameras]
    O = np.stack(obs)  # (C, N, 2)
    valid = np.isfinite(O).all(-1)
    if weights is not None:
        valid &= np.stack(weights)
    # fit the views the DLT kept; where it triangulated nothing, every view that saw the point
    none = ~res.used.any(1)
    fit = res.used.T | (valid & none[None])
    P = res.points.reshape(t, i, j, 3).copy()
    O5 = O.reshape(n_cam, t, i, j, 2)
    F = fit.reshape(n_cam, t, i, j)
    for k in range(i):  # individuals
        P[:, k] = refine_points(P[:, k], O5[:, :, k], F[:, :, k], cams, ref.skeleton.bones, refinement)
    out = P.reshape(-1, 3)
    out[~fit.any(0)] = np.nan  # never invent a point no camera saw
    errors = np.empty((out.shape[0], n_cam), dtype=np.float32)
    for c, cam in enumerate(cams):
        pu, pv = _project_cols(out.T, cam)
        errors[:, c] = np.hypot(pu - O[c, :, 0], pv - O[c, :, 1])
    used = fit.T & np.isfinite(out).all(1)[:, None]
    k = used.sum(1)
    cf = np.stack(conf).T.astype(np.float64)
    okc = used & np.isfinite(cf)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean_err = np.where(k > 0, np.where(used, errors, 0.0).sum(1) / k, np.nan).astype(np.float32)
        mean_conf = np.where(okc.any(1), np.where(okc, cf, 0.0).sum(1) / okc.sum(1), np.nan).astype(np.float32)
    return TriangulationResult(out, errors, used, mean_err, k.astype(np.int16), mean_conf)


def _source(s: Session, camera: str) -> str:
    for p in s.provenance:
        if p.get("step") == "ingest" and p.get("source"):
            return str(p["source"])
    return f"<view {camera}>"


def _camera_summary(cam: Any) -> dict[str, Any]:
    c = _camera_arrays(cam)
    return {
        "size": [int(v) for v in np.asarray(getattr(cam, "size", (0, 0))).ravel()[:2]],
        "matrix": c.K.tolist(),
        "distortion": c.dist.tolist(),
        "rotation": np.asarray(cam.rotation, dtype=np.float64).ravel().tolist(),
        "translation": c.t.tolist(),
    }
