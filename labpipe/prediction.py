"""Prediction files: what ``labpipe predict`` writes and every later stage reads (no torch here).

A prediction holds, for row ``n``, the forecast made after observing frame
``frame_index[n]`` (at the model's frame rate ``fps``) of the next ``H``
frames, ``horizon_s[h]`` seconds ahead. Layout in ``docs/formats.md``
("prediction file"). Kept apart from :mod:`labpipe.predict`, which loads
torch (seconds), so that drawing, reports and batch bookkeeping read
predictions without it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np
from numpy.typing import NDArray

from labpipe.errors import InputError
from labpipe.session import atomic_write

__all__ = ["PREDICTION_FORMAT", "Prediction", "write_prediction", "read_prediction"]

Array = NDArray[np.float64]

PREDICTION_FORMAT = "labpipe-prediction"


@dataclass
class Prediction:
    """Future poses for the rows of a session.

    Attributes
    ----------
    frame_index : (N,)
        Last observed frame of each row, at ``fps``.
    horizon_s : (H,)
        Seconds after that frame of each predicted frame.
    positions : (N, H, I, J, D)
        Predicted joint positions, session units.
    features : (N, H, I, F)
        The model's raw outputs (``F = 0`` for baselines).
    fps
        Frame rate of ``frame_index``.
    """

    frame_index: NDArray[np.int64]
    horizon_s: Array
    positions: Array
    features: NDArray[np.floating]
    fps: float


def write_prediction(pred: Prediction, path: str | Path, bundle: str, session: str) -> Path:
    """Write a prediction file in ``labpipe predict``'s layout (``docs/formats.md``), atomically.

    ``bundle`` names what made the forecast (a bundle folder, or a baseline
    such as ``"constant_velocity"``); ``session`` the session file it forecasts.
    """

    def writer(tmp: Path) -> None:
        with h5py.File(tmp, "w") as f:
            f.attrs["format"] = PREDICTION_FORMAT
            f.attrs["schema_version"] = 1
            f.attrs["fps"] = float(pred.fps)
            f.attrs["bundle"] = bundle
            f.attrs["session"] = session
            f.create_dataset("frame_index", data=np.asarray(pred.frame_index))
            f.create_dataset("horizon_s", data=np.asarray(pred.horizon_s))
            d = f.create_dataset("positions", data=pred.positions, compression="gzip", compression_opts=1)
            d.attrs["axes"] = "row,horizon,individual,joint,space"
            f.create_dataset("features", data=pred.features, compression="gzip", compression_opts=1)

    return atomic_write(path, writer)


def read_prediction(path: str | Path) -> Prediction:
    """Read a prediction file written by ``labpipe predict``.

    Raises
    ------
    InputError
        Not HDF5, not a prediction file, or datasets of inconsistent shapes.
    """
    path = Path(path)
    try:
        f = h5py.File(path, "r")
    except OSError as exc:
        raise InputError(path, f"cannot be read as HDF5 ({exc.strerror or 'not an HDF5 file'})") from None
    with f:
        fmt = f.attrs.get("format")
        if fmt != PREDICTION_FORMAT:
            raise InputError(path, f"not a labpipe prediction file (format {fmt!r}, expected {PREDICTION_FORMAT!r})")
        for name in ("frame_index", "horizon_s", "positions"):
            if name not in f:
                raise InputError(path, f"missing dataset /{name}")
        frame_index = np.asarray(f["frame_index"][()], dtype=np.int64)
        horizon_s = np.asarray(f["horizon_s"][()], dtype=np.float64)
        positions = np.asarray(f["positions"][()], dtype=np.float64)
        features = np.asarray(f["features"][()]) if "features" in f else np.zeros(positions.shape[:3] + (0,))
        fps = float(f.attrs.get("fps", np.nan))
    if positions.ndim != 5 or positions.shape[:2] != (len(frame_index), len(horizon_s)):
        raise InputError(path, f"/positions must be (rows {len(frame_index)}, horizon {len(horizon_s)}, "
                               f"individuals, joints, space), found {positions.shape}", "dataset /positions")
    if not (math.isfinite(fps) and fps > 0):
        raise InputError(path, f"attribute fps must be a positive number, found {fps!r}")
    return Prediction(frame_index=frame_index, horizon_s=horizon_s, positions=positions, features=features, fps=fps)
