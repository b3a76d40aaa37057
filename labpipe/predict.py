"""Offline prediction over a whole session with a trained bundle.

For every frame ``t`` that has ``input - 1`` frames of history, the model
sees frames ``t - input + 1 .. t`` and predicts the next ``H`` frames
(``horizon_ms`` converted at the bundle's frame rate). Predictions are
written to HDF5 (``docs/formats.md``, "prediction file"): positions
``(N, H, I, J, D)`` in the session's units and frame, the model-space
features, and for each row the index of its last observed frame.

How sessions map to model features is the bundle's ``features`` entry:

``liex_lie``
    the reference's preprocessing and Lie rotation vectors (body-centred);
    predicted postures are placed at the last observed root position (the
    model does not forecast translation).
``liex_transport``
    as ``liex_lie`` with the bones' transport-frame rotations
    (:func:`labpipe.protocols.liex.transport_features`).
``liex_canonical``
    heading-canonical features (:func:`labpipe.protocols.liex.canonical_features`).
    Per frame (cacheable by a live loop, each from its own frame only):
    :func:`~labpipe.protocols.liex.canonical_frame_features` of the
    smoothed, root-centred frame: the first bone's yaw (wrapped), pitch,
    and the body's transport rotations in its heading frame. The one
    window-relative step: unwrap the yaw along time (each step the shorter
    way round; a live loop keeps the previous frame's unwrapped yaw and adds
    the wrapped difference) and subtract the yaw of the window's reference
    frame (``features["yaw_reference"]``, counted from the window's end:
    -2, the last frame the encoder reads, :data:`labpipe.protocols.liex.CANONICAL_REFERENCE`;
    -1 in bundles older than that), i.e. ``window[:, 0] -= window[ref, 0]``
    (microseconds for 50 frames). Decoding adds that yaw back
    (:func:`~labpipe.protocols.liex.canonical_to_positions`) and places
    the poses at the last observed root, as ``liex_lie``.
``session_lie``
    root displacements and bone rotations of the fitted session
    (:mod:`labpipe.features`); predicted poses travel from the last observed
    root position and keep the session's fitted bone lengths. 2-D sessions
    are predicted in the image plane.
``h36m_expmap``
    the session's ``extras["expmap"]`` (kept by the Human3.6M reader),
    resampled to the bundle's 25 fps, z-scored with the bundle's statistics;
    predicted poses are body-centred, as the protocol's.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from labpipe.bundle import Bundle, check_skeleton
from labpipe.errors import LabpipeError
from labpipe.prediction import Prediction

__all__ = ["Prediction", "encode_session", "decode", "predict_session"]
from labpipe.session import Session

def _resample(session: Session, fps: float, source: str) -> int:
    step = session.fps / fps
    if abs(step - round(step)) > 1e-6 or round(step) < 1:
        raise LabpipeError(
            f"{source}: session at {session.fps:g} fps cannot be brought to the model's {fps:g} fps by keeping every k-th frame"
        )
    return int(round(step))


def encode_session(bundle: Bundle, session: Session, source: str) -> tuple[np.ndarray, dict]:
    """Model-space features (T', I, D) of a session, and what decoding needs."""
    kind = bundle.features.get("kind")
    step = _resample(session, bundle.fps, source)
    if kind == "h36m_expmap":
        from labpipe.protocols.h36m import NormStats

        if "expmap" not in session.extras:
            raise LabpipeError(f"{source}: the model needs Human3.6M exponential maps (ingest with --format h36m)")
        stats = NormStats.from_dict(bundle.features["norm"])
        raw = session.extras["expmap"][::step]  # (T', I, 99)
        return stats.normalize(raw).astype(np.float32), {"stats": stats}
    if kind in ("liex_lie", "liex_transport", "liex_canonical"):
        from labpipe.protocols import liex as P

        species = bundle.features["species"]
        kp = session.keypoints[::step]  # (T', I, J, 3)
        if session.n_dims != 3:
            raise LabpipeError(f"{source}: the model needs 3-D keypoints")
        per = [_smooth_edge_padded(kp[:, i], species) for i in range(session.n_individuals)]
        if kind == "liex_canonical":  # unwrapped absolute yaw here; made window-relative in predict_session
            encode = lambda x: P.canonical_features(x, reference=None)  # noqa: E731
        else:
            encode = P.rotation_features if kind == "liex_lie" else P.transport_features
        feats = np.stack([encode(p - p[:, :1]) for p in per], axis=1)
        ctx = {"positions": np.stack(per, axis=1)}
        if kind == "liex_canonical":
            ctx["yaw"] = feats[..., 0].copy()  # (T', I) float64: large unwrapped angles keep their precision
        return feats.astype(np.float32), ctx
    if kind == "session_lie":
        from labpipe.features import LieFeatures
        from labpipe.fit import fit_session

        feats = LieFeatures.from_dict(bundle.features)
        fitted = session if session.fit is not None else fit_session(session)
        if step != 1:
            raise LabpipeError(f"{source}: session at {session.fps:g} fps, the model was trained at {bundle.fps:g} fps")
        return feats.normalize(feats.raw(fitted)).astype(np.float32), {"feats": feats, "fitted": fitted}
    raise LabpipeError(f"{source}: this labpipe cannot map sessions to model features of kind {kind!r}")


def _smooth_edge_padded(x: np.ndarray, species: str) -> np.ndarray:
    """The reference's causal smoothing without its zero start-up or dropped frames.

    The first frame is repeated before the recording instead of zeros, so
    output frame ``n`` is frame ``n`` of the session, undamped.
    """
    from labpipe.protocols import liex as P

    taps = P.SMOOTH_WINDOW if species == "fish" else 1
    padded = np.concatenate([np.repeat(x[:1], taps - 1, axis=0), x])
    return P.smooth_causal(padded, taps)[taps - 1 :]


def decode(bundle: Bundle, feats: np.ndarray, ctx: dict, last: np.ndarray, session: Session) -> np.ndarray:
    """Positions (N, H, I, J, 3) of predicted features (N, H, I, D); ``last`` are the observed frame indices."""
    kind = bundle.features["kind"]
    if kind == "session_lie":
        lf, fitted = ctx["feats"], ctx["fitted"]
        last_root = fitted.fit.lie_params[last][:, :, lf.roots, 3 : 3 + lf.dims]  # (N, I, R, D)
        pos = lf.decode(np.swapaxes(feats, 1, 2).astype(np.float64), last_root, fitted.fit.bone_lengths[None])
        return np.swapaxes(pos, 1, 2)  # (N, H, I, J, D)
    if kind == "h36m_expmap":
        from labpipe.io.h36m import expmap_to_positions

        return expmap_to_positions(ctx["stats"].unnormalize(feats.astype(np.float64)), session.skeleton, root="origin")
    from labpipe.kinematics import estimate_bone_lengths
    from labpipe.protocols import liex as P

    pos = ctx["positions"]  # (T', I, J, 3) preprocessed
    lengths = estimate_bone_lengths(pos, session.skeleton.parents, time_axis=0)  # (I, J)
    if kind == "liex_canonical":
        ref = P.canonical_reference(bundle.features) + 1  # offset of the reference frame from the newest
        heading = ctx["yaw"][last + ref][:, None, :]  # (N, 1, I): the reference frame's unwrapped yaw
        body = P.canonical_to_positions(feats.astype(np.float64), lengths[None, None], heading)
    else:
        to_positions = P.features_to_positions if kind == "liex_lie" else P.transport_to_positions
        body = to_positions(feats.astype(np.float64), lengths[None, None])
    root = pos[last][:, None, :, :1, :]  # (N, 1, I, 1, 3)
    return body + root


def predict_session(bundle: Bundle, session: Session, horizon_ms: float, source: str = "<session>",
                    device: str = "cpu", batch: int = 256) -> Prediction:
    """Sliding-window forecasts over the whole session (see the module docstring)."""
    check_skeleton(bundle, session.skeleton.to_toml(), source)
    t_in = int(bundle.experiment.get("windows", {}).get("input", 50))
    horizon = max(1, int(math.ceil(horizon_ms * bundle.fps / 1000.0 - 1e-9)))
    feats, ctx = encode_session(bundle, session, source)
    n_frames, n_ind, d = feats.shape
    if n_frames < t_in:
        raise LabpipeError(f"{source}: {n_frames} frames at {bundle.fps:g} fps, the model needs at least {t_in}")
    model = bundle.build(device)
    last = np.arange(t_in - 1, n_frames)
    # (N, I, t_in, D) windows, built as a strided view: no copy per frame
    view = np.lib.stride_tricks.sliding_window_view(feats, t_in, axis=0)  # (N, I, D, t_in)
    windows = np.ascontiguousarray(np.moveaxis(view, -1, 2)).reshape(-1, t_in, d)
    if bundle.features.get("kind") == "liex_canonical":  # window-relative yaw (module docstring)
        yaw = np.moveaxis(np.lib.stride_tricks.sliding_window_view(ctx["yaw"], t_in, axis=0), -1, 2)  # (N, I, t_in)
        from labpipe.protocols.liex import canonical_reference

        ref = t_in + canonical_reference(bundle.features)
        windows[..., 0] = (yaw - yaw[..., ref : ref + 1]).reshape(-1, t_in)
    out = []
    with torch.no_grad():
        for lo in range(0, len(windows), batch):
            x = torch.from_numpy(windows[lo : lo + batch]).to(device)
            out.append(model(x, horizon).cpu().numpy())
    pred = np.concatenate(out).reshape(len(last), n_ind, horizon, d).transpose(0, 2, 1, 3)
    positions = decode(bundle, pred, ctx, last, session)
    return Prediction(
        frame_index=last,
        horizon_s=np.arange(1, horizon + 1) / bundle.fps,
        positions=positions,
        features=pred,
        fps=bundle.fps,
    )

