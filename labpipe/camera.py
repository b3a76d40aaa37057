"""Pinhole cameras with OpenCV distortion, in Anipose's ``calibration.toml`` conventions.

Conventions
-----------
- **Pixels**: OpenCV's. ``u`` to the right, ``v`` down, the *centre* of the
  top-left pixel is ``(0, 0)``; ``size`` is ``(width, height)``.
- **Extrinsics**: world -> camera, ``x_cam = R @ x_world + t``, with ``R``
  given as a Rodrigues rotation vector (radians; ``cv2.Rodrigues``, the
  same map as :func:`labpipe.lie.so3_exp`). The camera looks along its
  ``+z``; ``x`` is right and ``y`` down in the image.
- **Lengths**: ``translation`` and every world or camera-frame point are in
  the calibration's length unit. Anipose uses the unit of the board's
  ``square_length`` (mm for the usual boards), and labpipe rig files use mm.
- **Intrinsics**: ``matrix = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`` in px.
  A non-zero skew is refused: OpenCV's projection ignores it, so a file
  with one would mean different things to labpipe and to Anipose.
- **Distortion**: OpenCV's 5-coefficient model ``(k1, k2, p1, p2, k3)``,
  applied to normalised coordinates ``(x, y) = (X/Z, Y/Z)``::

      r2 = x^2 + y^2,   radial = 1 + k1 r2 + k2 r2^2 + k3 r2^3
      x_d = x radial + 2 p1 x y + p2 (r2 + 2 x^2)
      y_d = y radial + p1 (r2 + 2 y^2) + 2 p2 x y
      u = fx x_d + cx,   v = fy y_d + cy

  Four coefficients (no ``k3``) are accepted and padded with 0. Fisheye
  calibrations (Anipose ``fisheye = true``) use a different model and are
  refused.

Files
-----
:func:`load_cameras` reads any of these TOML layouts:

1. **Anipose ``calibration.toml``**: one top-level table per camera,
   ``[cam_0]``, ``[cam_1]``, ... with keys ``name``, ``size``, ``matrix``,
   ``distortions``, ``rotation``, ``translation`` (and optionally
   ``fisheye``), plus a ``[metadata]`` table, which is ignored.
2. **A labpipe rig file with ``[cameras.<name>]`` tables** holding the same
   keys (``name`` defaults to ``<name>``), or a ``[[cameras]]`` array of
   such tables (``name`` required). Other rig tables (``[serial]``,
   ``[roi]`` ...) are ignored; ``section=`` picks another table of cameras,
   e.g. ``section="depth_cameras"``.
3. **A rig file with top-level ``[cam_N]`` tables**, exactly as in 1.

At the top level, a table is taken as a camera when it has a ``matrix``
key; a ``[cam_N]`` table without one is an error. :func:`save_cameras`
writes layout 1, which Anipose and aniposelib read.

A calibration in which two cameras have *identical* poses is almost
certainly broken (one camera's extrinsics copied over another's — the
sleap-anipose example session ships such a file, its ``side`` camera a copy
of ``top``). :func:`load_cameras` warns about it; :func:`identical_poses`
lists the pairs.
"""

from __future__ import annotations

import json
import math
import tomllib
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Literal, Mapping

import numpy as np
from numpy.typing import ArrayLike, NDArray

from labpipe.tomlfile import load_toml
from labpipe.errors import InputError, LabpipeError
from labpipe.lie import so3_exp
from labpipe.session import atomic_write

Array = NDArray[np.float64]
_NEWTON_STEPS = 30
_NEWTON_TOL = 1e-12   # in normalised coordinates: about 1e-9 px


def _coefficients(coeffs: ArrayLike) -> tuple[Array, ...]:
    k = np.asarray(coeffs, dtype=np.float64)
    return tuple(k[..., i] for i in range(5))


def distort_normalised(x: ArrayLike, y: ArrayLike, coeffs: ArrayLike) -> tuple[Array, Array]:
    """OpenCV's 5-coefficient lens model on ideal normalised coordinates.

    Parameters
    ----------
    x, y
        Normalised image coordinates (``X / Z``, ``Y / Z`` in the camera frame).
    coeffs : (5,) or (..., 5)
        ``(k1, k2, p1, p2, k3)``, broadcast against ``x`` and ``y`` (one row
        per observation lets a bundle adjustment evaluate many cameras at once).

    Returns
    -------
    The distorted ``(x_d, y_d)``.
    """
    k1, k2, p1, p2, k3 = _coefficients(coeffs)
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    return xd, yd


def distortion_jacobian(x: ArrayLike, y: ArrayLike, coeffs: ArrayLike) -> tuple[Array, Array, Array]:
    """The Jacobian of :func:`distort_normalised`: ``d(x_d, y_d) / d(x, y) = [[a, b], [b, d]]`` (symmetric)."""
    k1, k2, p1, p2, k3 = _coefficients(coeffs)
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    g = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)  # d radial / d r2
    a = radial + 2.0 * g * x * x + 2.0 * p1 * y + 6.0 * p2 * x
    b = 2.0 * g * x * y + 2.0 * p1 * x + 2.0 * p2 * y
    d = radial + 2.0 * g * y * y + 6.0 * p1 * y + 2.0 * p2 * x
    return a, b, d


@dataclass(frozen=True, eq=False)
class Camera:
    """One calibrated camera (see the module docstring for every convention).

    Attributes
    ----------
    name
        Camera name (Anipose's ``name``: usually the view, e.g. ``"top"``).
    size : (2,) int
        Image ``(width, height)`` in px.
    matrix : (3, 3) float64
        Intrinsic matrix, px.
    distortion : (5,) float64
        ``(k1, k2, p1, p2, k3)``, OpenCV's model.
    rotation : (3,) float64
        World -> camera rotation as a Rodrigues vector, radians.
    translation : (3,) float64
        World -> camera translation, calibration units.
    """

    name: str
    size: tuple[int, int]
    matrix: Array
    distortion: Array = field(default_factory=lambda: np.zeros(5))
    rotation: Array = field(default_factory=lambda: np.zeros(3))
    translation: Array = field(default_factory=lambda: np.zeros(3))

    def __post_init__(self) -> None:
        size = tuple(int(v) for v in np.asarray(self.size).reshape(-1))
        if len(size) != 2 or min(size) <= 0:
            raise ValueError(f"camera {self.name!r}: size must be [width, height] > 0, got {self.size!r}")
        k = np.array(self.matrix, dtype=np.float64)
        if k.shape != (3, 3) or not np.isfinite(k).all():
            raise ValueError(f"camera {self.name!r}: matrix must be 3x3 finite numbers, got shape {k.shape}")
        if not (k[0, 0] > 0 and k[1, 1] > 0) or not np.array_equal(k[2], [0, 0, 1]) or k[1, 0] != 0:
            raise ValueError(f"camera {self.name!r}: matrix must be [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] "
                             f"with fx, fy > 0, got {k.tolist()}")
        if k[0, 1] != 0:
            raise ValueError(f"camera {self.name!r}: matrix has skew {k[0, 1]!r}; OpenCV's model (and so "
                             "Anipose's) has none (cv2.projectPoints ignores it), so labpipe refuses it")
        d = np.array(self.distortion, dtype=np.float64).reshape(-1)
        if d.size == 4:
            d = np.append(d, 0.0)
        if d.size != 5 or not np.isfinite(d).all():
            raise ValueError(f"camera {self.name!r}: distortion must be 4 or 5 finite numbers "
                             f"(k1, k2, p1, p2[, k3]), got {d.size}")
        r = np.array(self.rotation, dtype=np.float64).reshape(-1)
        t = np.array(self.translation, dtype=np.float64).reshape(-1)
        for what, v in (("rotation", r), ("translation", t)):
            if v.shape != (3,) or not np.isfinite(v).all():
                raise ValueError(f"camera {self.name!r}: {what} must be 3 finite numbers, got {v.tolist()}")
        for attr, value in (("size", size), ("matrix", k), ("distortion", d), ("rotation", r), ("translation", t)):
            if isinstance(value, np.ndarray):
                value.setflags(write=False)
            object.__setattr__(self, attr, value)

    # ------------------------------------------------------------ pose
    @property
    def rotation_matrix(self) -> Array:
        """World -> camera rotation ``R`` (3, 3)."""
        return so3_exp(self.rotation)

    @property
    def center(self) -> Array:
        """Camera centre in world coordinates, ``-R^T t``."""
        return -self.rotation_matrix.T @ self.translation

    def world_to_camera(self, points: ArrayLike) -> Array:
        """``(..., 3)`` world points -> camera frame, ``R x + t`` (same length unit)."""
        p = np.asarray(points, dtype=np.float64)
        return p @ self.rotation_matrix.T + self.translation

    def camera_to_world(self, points: ArrayLike) -> Array:
        """``(..., 3)`` camera-frame points -> world, ``R^T (x - t)``."""
        p = np.asarray(points, dtype=np.float64)
        return (p - self.translation) @ self.rotation_matrix

    # ------------------------------------------------------- intrinsics
    def distort(self, normalised: ArrayLike) -> Array:
        """Apply the lens model to ideal normalised coordinates ``(..., 2)``; returns distorted ones."""
        xy = np.asarray(normalised, dtype=np.float64)
        return self._distort(xy[..., 0], xy[..., 1])

    def _distort(self, x: Array, y: Array) -> Array:
        return np.stack(distort_normalised(x, y, self.distortion), axis=-1)

    def _to_pixels(self, xy: Array) -> Array:
        k = self.matrix
        u = k[0, 0] * xy[..., 0] + k[0, 2]
        v = k[1, 1] * xy[..., 1] + k[1, 2]
        return np.stack([u, v], axis=-1)

    def _from_pixels(self, uv: Array) -> Array:
        k = self.matrix
        y = (uv[..., 1] - k[1, 2]) / k[1, 1]
        x = (uv[..., 0] - k[0, 2]) / k[0, 0]
        return np.stack([x, y], axis=-1)

    def project_camera(self, points_camera: ArrayLike) -> Array:
        """Camera-frame points ``(..., 3)`` -> distorted pixels ``(..., 2)``.

        Points on or behind the image plane (``z <= 0``) give NaN (OpenCV
        would return a mirrored, meaningless pixel).
        """
        p = np.asarray(points_camera, dtype=np.float64)
        z = p[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            x = np.where(z > 0, p[..., 0] / z, np.nan)
            y = np.where(z > 0, p[..., 1] / z, np.nan)
        return self._to_pixels(self._distort(x, y))

    def project(self, points_world: ArrayLike) -> Array:
        """World points ``(..., 3)`` -> pixels ``(..., 2)``, with distortion (``cv2.projectPoints``)."""
        return self.project_camera(self.world_to_camera(points_world))

    def undistort_points(self, pixels: ArrayLike, output: Literal["normalised", "pixels"] = "normalised") -> Array:
        """Invert the lens model: distorted pixels ``(..., 2)`` -> ideal coordinates.

        Parameters
        ----------
        pixels : (..., 2)
            Pixel coordinates as the camera recorded them.
        output
            ``"normalised"``: ideal ``(X/Z, Y/Z)`` (``cv2.undistortPoints``
            without ``P``); ``"pixels"``: the same re-imaged through
            ``matrix`` without distortion (``cv2.undistortPoints(..., P=K)``).

        Returns
        -------
        (..., 2)
            NaN where the input is NaN or the model has no inverse there.

        Notes
        -----
        OpenCV inverts the model by a fixed-point iteration (5 steps by
        default), which is inaccurate near the corners of strongly
        distorted images and can diverge. Here the fixed point is the
        starting value of a vectorised Newton solve with the analytic 2x2
        Jacobian, run to 1e-12 (about 1e-9 px). A polynomial radial model
        *folds* beyond some radius (with ``k1 < 0`` alone, at
        ``r^2 = -1/(3 k1)``): pixels beyond the fold are images of no
        point, and come back NaN rather than as OpenCV's garbage.
        """
        uv = np.asarray(pixels, dtype=np.float64)
        xd = self._from_pixels(uv)
        if not self.distortion.any():
            out = xd
        else:
            out = self._invert(xd)
        return self._to_pixels(out) if output == "pixels" else out

    def _jacobian(self, x: Array, y: Array) -> tuple[Array, Array, Array, Array, Array]:
        """The distorted ``(x_d, y_d)`` and the symmetric Jacobian ``[[a, b], [b, d]]``."""
        return distort_normalised(x, y, self.distortion) + distortion_jacobian(x, y, self.distortion)

    def _invert(self, target: Array) -> Array:
        k1, k2, p1, p2, k3 = self.distortion
        shape = target.shape
        tx = target[..., 0].reshape(-1)
        ty = target[..., 1].reshape(-1)
        x, y = tx.copy(), ty.copy()
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            for _ in range(3):                       # OpenCV's fixed point, as a starting value
                r2 = x * x + y * y
                radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
                x_new = (tx - 2.0 * p1 * x * y - p2 * (r2 + 2.0 * x * x)) / radial
                y_new = (ty - p1 * (r2 + 2.0 * y * y) - 2.0 * p2 * x * y) / radial
                good = np.isfinite(x_new) & np.isfinite(y_new) & (radial > 0)
                x, y = np.where(good, x_new, x), np.where(good, y_new, y)
            # Newton on the points still moving (an active set: most converge in a few steps).
            active = np.flatnonzero(np.isfinite(tx) & np.isfinite(ty))
            for step in range(_NEWTON_STEPS):
                if active.size == 0:
                    break
                xa, ya = x[active], y[active]
                xd, yd, a, b, d = self._jacobian(xa, ya)
                fx, fy = xd - tx[active], yd - ty[active]
                det = a * d - b * b
                dx = (d * fx - b * fy) / det
                dy = (a * fy - b * fx) / det
                x[active] = xa - dx
                y[active] = ya - dy
                moving = (np.abs(dx) > 1e-3 * _NEWTON_TOL) | (np.abs(dy) > 1e-3 * _NEWTON_TOL)
                # Still on the folded sheet (det <= 0) after a few steps: beyond the fold, no solution.
                unfolded = (det > 0) & (a > 0) if step >= 8 else True
                active = active[moving & unfolded & (np.abs(x[active]) < 1e3)]
            # Accept only converged solutions on the unfolded sheet (positive Jacobian).
            xd, yd, a, b, d = self._jacobian(x, y)
            res = np.maximum(np.abs(xd - tx), np.abs(yd - ty))
            r2 = x * x + y * y
            radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
            ok = (res <= _NEWTON_TOL * np.maximum(1.0, np.maximum(np.abs(tx), np.abs(ty)))) \
                & (a > 0) & (a * d - b * b > 0) & (radial > 0)
        out = np.where(ok[:, None], np.stack([x, y], axis=-1), np.nan)
        return out.reshape(shape)

    def backproject(self, pixels: ArrayLike, depth: ArrayLike, undistort: bool = True) -> Array:
        """Pixels ``(..., 2)`` and their depth ``(...)`` -> camera-frame points ``(..., 3)``.

        ``depth`` is the *z* coordinate in the camera frame (distance from
        the image plane along the optical axis, what depth cameras record),
        not the length of the ray; the result is in depth's unit. With
        ``undistort=False`` the pixels are taken as already ideal.
        """
        uv = np.asarray(pixels, dtype=np.float64)
        xy = self.undistort_points(uv) if undistort else self._from_pixels(uv)
        z = np.asarray(depth, dtype=np.float64)
        return np.concatenate([xy * z[..., None], z[..., None]], axis=-1)

    # ------------------------------------------------------------ files
    def to_anipose(self) -> dict[str, Any]:
        """The camera as an Anipose ``[cam_N]`` table (plain lists)."""
        return {
            "name": self.name,
            "size": [int(self.size[0]), int(self.size[1])],
            "matrix": self.matrix.tolist(),
            "distortions": self.distortion.tolist(),
            "rotation": self.rotation.tolist(),
            "translation": self.translation.tolist(),
        }

    @classmethod
    def from_anipose(cls, table: Mapping[str, Any], default_name: str | None = None,
                     source: str = "<dict>", where: str | None = None) -> "Camera":
        """Build from an Anipose camera table; errors name ``source`` and ``where``."""
        loc = where or "camera"
        if not isinstance(table, Mapping):
            raise InputError(source, f"expected a table of camera parameters, found {type(table).__name__}", loc)
        if table.get("fisheye", False):
            raise InputError(source, "fisheye cameras (fisheye = true) use another lens model; "
                             "labpipe supports OpenCV's pinhole model only", loc)
        name = table.get("name", default_name)
        if not isinstance(name, str) or not name:
            raise InputError(source, "missing 'name' (a non-empty string)", loc)
        dist_key = "distortions" if "distortions" in table else "distortion"
        values: dict[str, Any] = {}
        for key, shape in (("size", (2,)), ("matrix", (3, 3)), (dist_key, None),
                           ("rotation", (3,)), ("translation", (3,))):
            if key not in table:
                if key == "distortion":
                    raise InputError(source, "missing 'distortions' (k1, k2, p1, p2, k3)", loc)
                raise InputError(source, f"missing {key!r}", loc)
            try:
                arr = np.array(table[key], dtype=np.float64)
            except (TypeError, ValueError):
                raise InputError(source, f"{key} must be numbers, found {table[key]!r}", f"{loc} {key}") from None
            if shape is not None and arr.shape != shape:
                raise InputError(source, f"{key} must have shape {list(shape)}, found {list(arr.shape)}",
                                 f"{loc} {key}")
            if not np.isfinite(arr).all():
                raise InputError(source, f"{key} has non-finite values", f"{loc} {key}")
            values[key] = arr
        size = values["size"]
        if (size != np.round(size)).any() or (size <= 0).any():
            raise InputError(source, f"size must be two positive integers [width, height], found {size.tolist()}",
                             f"{loc} size")
        if values[dist_key].ndim != 1 or values[dist_key].size not in (4, 5):
            raise InputError(source, f"{dist_key} must be 4 or 5 numbers (k1, k2, p1, p2[, k3]), "
                             f"found {values[dist_key].size}", f"{loc} {dist_key}")
        try:
            return cls(name=name, size=(int(size[0]), int(size[1])), matrix=values["matrix"],
                       distortion=values[dist_key], rotation=values["rotation"],
                       translation=values["translation"])
        except ValueError as exc:
            raise InputError(source, str(exc), loc) from None


# ---------------------------------------------------------------- files
def _camera_tables(data: dict[str, Any], section: str | None, source: str) -> list[tuple[str, str, Any]]:
    """``(where, default name, table)`` for every camera in a parsed TOML document."""
    key = section if section is not None else ("cameras" if "cameras" in data else None)
    if key is not None:
        if key not in data:
            raise InputError(source, f"no [{key}] table of cameras")
        group = data[key]
        if isinstance(group, list):
            return [(f"[[{key}]] {k + 1}", None, t) for k, t in enumerate(group)]
        if not isinstance(group, dict):
            raise InputError(source, f"[{key}] must be a table of camera tables", f"[{key}]")
        return [(f"[{key}.{name}]", name, t) for name, t in group.items()]
    found = []
    for name, t in data.items():
        if isinstance(t, dict) and ("matrix" in t or name.startswith("cam_")):
            found.append((f"[{name}]", name, t))
    return found


def load_cameras(path: str | Path, section: str | None = None) -> dict[str, Camera]:
    """Read the cameras of an Anipose ``calibration.toml`` or a labpipe rig file.

    Parameters
    ----------
    path
        A TOML file in one of the layouts of the module docstring.
    section
        Name of the table that holds the cameras (``[section.<name>]`` or
        ``[[section]]``); default ``cameras`` when the file has one, else
        the top-level camera tables (``[cam_N]``).

    Returns
    -------
    dict
        ``{camera name: Camera}`` in file order.

    Raises
    ------
    InputError
        Unreadable TOML, no cameras, a malformed table (naming it and the
        key), a fisheye camera, or two cameras with the same name.

    Warns
    -----
    UserWarning
        When two cameras have identical poses (see :func:`identical_poses`).
    """
    path = Path(path)
    data = load_toml(path)
    cameras: dict[str, Camera] = {}
    for where, default, table in _camera_tables(data, section, str(path)):
        cam = Camera.from_anipose(table, default, str(path), where)
        if cam.name in cameras:
            raise InputError(path, f"two cameras are named {cam.name!r}", where)
        cameras[cam.name] = cam
    if not cameras:
        raise InputError(path, "no cameras found (expected [cam_0] ... tables as Anipose writes them, "
                         "or [cameras.<name>] tables)")
    pairs = identical_poses(cameras)
    if pairs:
        listed = "; ".join(f"{a!r} and {b!r}" for a, b in pairs)
        warnings.warn(
            f"{path}: cameras {listed} have identical poses (rotation and translation): the calibration is "
            "almost certainly defective (one camera's extrinsics copied over another's); anything "
            "triangulated or placed in the world with them is wrong. Recalibrate, or fix the file.",
            UserWarning, stacklevel=2,
        )
    return cameras


def identical_poses(cameras: Mapping[str, Camera] | Iterable[Camera], rtol: float = 1e-9,
                    atol: float = 1e-12) -> list[tuple[str, str]]:
    """Pairs of camera names whose rotation *and* translation are equal (to ``rtol``/``atol``).

    Two real cameras cannot share a pose, so any pair here is a defect in
    the calibration, not a property of the rig.
    """
    cams = list(cameras.values()) if isinstance(cameras, Mapping) else list(cameras)
    pairs = []
    for a in range(len(cams)):
        for b in range(a + 1, len(cams)):
            ca, cb = cams[a], cams[b]
            if np.allclose(ca.rotation, cb.rotation, rtol=rtol, atol=atol) and \
                    np.allclose(ca.translation, cb.translation, rtol=rtol, atol=atol):
                pairs.append((ca.name, cb.name))
    return pairs


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        f = float(v)
        return "nan" if math.isnan(f) else ("inf" if f == math.inf else "-inf" if f == -math.inf else repr(f))
    if isinstance(v, str):
        return json.dumps(v)            # a TOML basic string (JSON escapes are TOML escapes)
    if isinstance(v, (list, tuple, np.ndarray)):
        return "[" + ", ".join(_toml_value(x) for x in (v.tolist() if isinstance(v, np.ndarray) else v)) + "]"
    raise LabpipeError(f"cannot write {type(v).__name__} value {v!r} to a calibration file")


def save_cameras(cameras: Mapping[str, Camera] | Iterable[Camera], path: str | Path,
                 metadata: Mapping[str, Any] | None = None) -> Path:
    """Write cameras as an Anipose ``calibration.toml`` (``[cam_0]`` ... ``[metadata]``), atomically.

    Floats are written with Python's shortest round-trip representation, so
    :func:`load_cameras` gives back exactly the same numbers. ``metadata``
    (flat keys: numbers, strings, lists) goes into ``[metadata]``.
    """
    cams = list(cameras.values()) if isinstance(cameras, Mapping) else list(cameras)
    if not cams:
        raise LabpipeError("no cameras to write")
    lines: list[str] = []
    for k, cam in enumerate(cams):
        lines.append(f"[cam_{k}]")
        lines.extend(f"{key} = {_toml_value(value)}" for key, value in cam.to_anipose().items())
        lines.append("")
    lines.append("[metadata]")
    for key, value in (metadata or {}).items():
        lines.append(f"{json.dumps(str(key))} = {_toml_value(value)}")
    text = "\n".join(lines) + "\n"
    tomllib.loads(text)                 # never write a file we could not read back
    return atomic_write(path, lambda tmp: tmp.write_text(text, encoding="utf-8"))
