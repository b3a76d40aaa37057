"""Prediction files read back, matched to session frames, scored, and simple baselines.

A prediction (:class:`labpipe.prediction.Prediction`; file layout in
``docs/formats.md``) holds, for row ``n``, the forecast made after
observing frame ``frame_index[n]`` (at the model's frame rate ``fps``) of
the next ``H`` frames, ``horizon_s[h]`` seconds ahead. The session may run
at an integer multiple of the model's rate (the model kept every ``k``-th
frame); then row ``n``'s last observed session frame is ``frame_index[n] * k``
and horizon step ``h`` lands on session frame ``(frame_index[n] + h + 1) * k``.

Body-centred models (the Human3.6M protocol's ``h36m_expmap``) predict
poses around a root at the origin, not in the room. :func:`is_body_centred`
detects that (every predicted root at the origin) and the functions here
then compare and draw them relative to the observed root.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from labpipe.errors import InputError, LabpipeError
from labpipe.prediction import Prediction
from labpipe.session import Session

Array = NDArray[np.float64]

def frame_step(session: Session, pred: Prediction, source: str = "<prediction>") -> int:
    """How many session frames one prediction frame spans (an integer, usually 1)."""
    step = session.fps / pred.fps
    if abs(step - round(step)) > 1e-6 or round(step) < 1:
        raise InputError(source, f"predictions at {pred.fps:g} fps do not fit a session at {session.fps:g} fps "
                                 "(the session's rate must be an integer multiple of the model's)")
    return int(round(step))


def check_matches(session: Session, pred: Prediction, source: str = "<prediction>") -> int:
    """Check that ``pred`` can belong to ``session``; return :func:`frame_step`.

    Raises
    ------
    InputError
        (naming ``source``) other individuals or joints, other dimensions
        than the session's, or rows past the session's end.
    """
    step = frame_step(session, pred, source)
    _, _, n_ind, n_joints, dims = pred.positions.shape
    if (n_ind, n_joints) != (session.n_individuals, session.n_joints):
        raise InputError(source, f"predicts {n_ind} individual(s) x {n_joints} joints, the session has "
                                 f"{session.n_individuals} x {session.n_joints}")
    if dims != session.n_dims:
        raise InputError(source, f"predicts {dims}-D poses, the session is {session.n_dims}-D")
    if len(pred.frame_index) and int(pred.frame_index.max()) * step >= session.n_frames:
        raise InputError(source, f"forecasts start at frame {int(pred.frame_index.max()) * step}, "
                                 f"the session has only {session.n_frames} frames (a prediction of another session?)")
    return step


def is_body_centred(session: Session, pred: Prediction) -> bool:
    """Whether the predicted roots sit at the origin (a body-centred model)."""
    roots = list(session.skeleton.roots)
    r = pred.positions[..., roots, :]
    finite = r[np.isfinite(r)]
    return finite.size > 0 and float(np.abs(finite).max()) < 1e-6


def placed_positions(session: Session, pred: Prediction, step: int | None = None) -> Array:
    """Predicted positions ``(N, H, I, J, D)`` in the session's frame.

    Body-centred predictions are moved to the observed root of each row's
    last observed frame; the others are returned as they are.
    """
    step = frame_step(session, pred) if step is None else step
    if not is_body_centred(session, pred):
        return pred.positions
    root = session.skeleton.roots[0]
    anchor = session.keypoints[pred.frame_index * step][:, :, root : root + 1, :]  # (N, I, 1, D)
    return pred.positions + anchor[:, None]


def rows_by_frame(session: Session, pred: Prediction, step: int | None = None) -> NDArray[np.int64]:
    """For each session frame ``t``, the row of the forecast made right after it, or -1."""
    step = frame_step(session, pred) if step is None else step
    rows = np.full(session.n_frames, -1, dtype=np.int64)
    last = pred.frame_index * step
    ok = (last >= 0) & (last < session.n_frames)
    rows[last[ok]] = np.flatnonzero(ok)
    return rows


def prediction_errors(session: Session, pred: Prediction, centred: bool | None = None) -> Array:
    """Euclidean error of every predicted joint, ``(N, H, I, J)`` in session units.

    The truth for row ``n``, step ``h`` is session frame ``(frame_index[n] +
    h + 1) * step`` (module docstring); NaN where that frame is past the
    session's end or the joint is missing there.

    Parameters
    ----------
    centred
        Compare poses relative to their root joint (both forecast and
        truth), leaving out where the body went. Default: when the forecast
        is body-centred (:func:`is_body_centred`). Give ``True`` to score a
        baseline on the same terms as a body-centred model.

    Note that models on the Lie-X protocol forecast the *smoothed* fish
    (a causal 7-frame mean): measured against the raw session, as here,
    the error includes the smoothing's own offset.
    """
    step = check_matches(session, pred)
    h = pred.positions.shape[1]
    target = (pred.frame_index[:, None] + np.arange(1, h + 1)[None, :]) * step  # (N, H)
    inside = target < session.n_frames
    truth = np.full(pred.positions.shape, np.nan)
    truth[inside] = session.keypoints[target[inside]]
    guess = pred.positions
    if is_body_centred(session, pred) if centred is None else centred:
        root = session.skeleton.roots[0]
        truth = truth - truth[..., root : root + 1, :]
        guess = guess - guess[..., root : root + 1, :]
    return np.linalg.norm(guess - truth, axis=-1)


def baseline_prediction(session: Session, kind: str = "zero_velocity", horizon_frames: int = 10) -> Prediction:
    """A forecast needing no model, at the session's frame rate, for every frame that allows one.

    Parameters
    ----------
    kind
        ``"zero_velocity"``: the last observed pose held still (the
        baseline of the paper's tables); ``"constant_velocity"``: every
        joint keeps its last frame-to-frame velocity.
    horizon_frames
        Frames ahead (``horizon_s = (1 .. H) / fps``).
    """
    if horizon_frames < 1:
        raise LabpipeError(f"horizon must be at least one frame, got {horizon_frames}")
    kp = session.keypoints
    h = np.arange(1, horizon_frames + 1, dtype=np.float64)
    if kind == "zero_velocity":
        last = np.arange(session.n_frames)
        pos = np.broadcast_to(kp[last][:, None], (len(last), horizon_frames, *kp.shape[1:])).copy()
    elif kind == "constant_velocity":
        last = np.arange(1, session.n_frames)
        vel = kp[last] - kp[last - 1]
        pos = kp[last][:, None] + h[None, :, None, None, None] * vel[:, None]
    else:
        raise LabpipeError(f"unknown baseline {kind!r}; choose zero_velocity or constant_velocity")
    return Prediction(frame_index=last, horizon_s=h / session.fps, positions=pos,
                      features=np.zeros(pos.shape[:3] + (0,)), fps=session.fps)


@dataclass(frozen=True)
class ErrorSummary:
    """Mean errors of one method over a session's forecasts (session units).

    Attributes
    ----------
    horizon_s : (H,)
        Seconds ahead of each step.
    by_horizon : (H,)
        Mean over rows, individuals and joints (MPJPE per step).
    by_joint : (J,)
        Mean over rows, individuals and every step up to ``joint_horizon_s``.
    joint_horizon_s
        The last horizon included in ``by_joint``.
    rows
        Forecasts scored.
    """

    horizon_s: Array
    by_horizon: Array
    by_joint: Array
    joint_horizon_s: float
    rows: int


def summarise_errors(errors: Array, horizon_s: Array, joint_horizon_s: float | None = None) -> ErrorSummary:
    """Means of :func:`prediction_errors` along the axes a figure or table needs."""
    horizon_s = np.asarray(horizon_s, dtype=np.float64)
    with warnings.catch_warnings():  # all-NaN slices (joints never seen) are expected: they stay NaN
        warnings.simplefilter("ignore", RuntimeWarning)
        by_h = np.nanmean(errors, axis=(0, 2, 3))
        upto = horizon_s[-1] if joint_horizon_s is None else joint_horizon_s
        keep = horizon_s <= upto + 1e-9
        by_j = np.nanmean(errors[:, keep], axis=(0, 1, 2))
    return ErrorSummary(horizon_s, by_h, by_j, float(upto), int(errors.shape[0]))
