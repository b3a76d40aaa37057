"""The HMR reference's fish and mouse protocol (Lie-X tracks; HMR paper, Table 2).

Everything here reproduces the reference implementation
(``BII-wushuang/Lie-Group-Motion-Prediction``: ``Kinematics/{Fish,Mouse}/inverse.m``,
``data/{Fish,Mouse}/Preprocess.m`` and the Python evaluation), checked
against the zero-velocity numbers of ``shared/data/liex/README.md`` in
``tests/test_protocol_liex.py``. Choices that change those numbers are
marked **[matters]**.

Data and preprocessing (:func:`load_track`)
-------------------------------------------
A raw track has one frame per line, ``J x (x, y, z)`` joint-major; fish
J = 21 (head to tail), mouse J = 5, one chain ``0 -> 1 -> ... -> J-1``.
Units are the tracker's (about 85 units per fish bone, about 12 mm per
mouse bone); frame rate unstated (the tables' milliseconds assume 25 fps).

* **Fish [matters]:** MATLAB ``filter(ones(1, 3) / 3, 1, x)``, a *causal*
  3-tap moving average with zero initial conditions
  (``y[n] = (x[n] + x[n-1] + x[n-2]) / 3``, ``x[-1] = x[-2] = 0``), then the
  first 3 rows are deleted. So preprocessed frame ``k`` (0-based) is the
  mean of raw frames ``k+1, k+2, k+3`` and there are ``T_raw - 3`` frames.
* **Mouse:** no smoothing, no frames dropped.
* Both: root-centred, joint 0 subtracted from every joint in every frame
  (global translation removed; the first bone keeps the global heading).

Network vector (:func:`rotation_features`)
------------------------------------------
The reference stores per joint ``j`` of the chain the rotation of the bone
*leaving* ``j`` (``j -> j+1``) relative to the bone entering it, where the
bone "entering" joint 0 is the world x-axis; each bone's frame is the
minimal rotation from world x onto it (no twist), so
``w_j = log(R_min(x, d_{j-1})^T R_min(x, d_j))`` with ``d_{-1} = x``. The
end joint's row (always 0) is dropped, giving ``3 (J - 1)`` numbers: 60 for
the fish, 12 for the mouse, in the order ``w_0 (xyz), w_1 (xyz), ...``.

labpipe's :func:`~labpipe.kinematics.inverse_kinematics` stores, in row
``j``, the rotation of the bone *entering* ``j`` (``parent(j) -> j``)
relative to the parent's frame, with the root row the identity. With
``frames="reference"`` the frames are the same minimal world frames, and
the root's identity frame plays the reference's world x-axis. Hence

    reference row ``j``  ==  labpipe row ``j + 1``,  j = 0 .. J-2,

i.e. ``features = ik[..., 1:, :3].reshape(..., 3 (J - 1))``. (The one
difference is in degenerate cases the reference gets wrong: anti-parallel
bones, where its ``findrot`` returns 0 and labpipe a rotation by pi.)

Test windows (:func:`test_windows`)
-----------------------------------
**[matters]** The reference's starts (fish 1, 201, ..., 1401; mouse 1, 243,
374, 499, 624, 749, 878, 1003) are MATLAB 1-based indices into the
*preprocessed* track (after the fish's smoothing and 3-frame drop). Window
``i`` is rows ``[s_i - 1, s_i - 1 + 50 + n_out)`` 0-based: 50 observed
frames (49 to the encoder, frame 49 the last observed), then ``n_out``
ground-truth frames (fish 100, mouse 75). Reading the starts as 0-based
(one frame later) moves the fish's zero-velocity error at 80 ms from
0.35 to 0.51.

The metric (:func:`reference_error`) has its own docstring. Animals are
not normalised: the network sees raw radians.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from labpipe.io import read
from labpipe.kinematics import forward_kinematics, inverse_kinematics

__all__ = [
    "Species",
    "LiexSplit",
    "SPLITS",
    "N_JOINTS",
    "HORIZON_FRAMES",
    "N_IN",
    "SMOOTH_WINDOW",
    "parents",
    "track_path",
    "read_raw",
    "smooth_causal",
    "preprocess",
    "load_track",
    "rotation_features",
    "features_to_positions",
    "chain_bone_lengths",
    "reference_bone_lengths",
    "test_windows",
    "train_positions",
    "train_tracks",
    "missing_subjects",
    "reference_error",
    "transport_features",
    "transport_to_positions",
    "heading_pitch",
    "body_frames",
    "CANONICAL_REFERENCE",
    "canonical_reference",
    "canonical_frame_features",
    "canonical_features",
    "unwrap_yaw",
    "canonical_to_positions",
    "canonical_to_positions_torch",
    "canonical_mirror_signs",
]

Species = Literal["fish", "mouse"]


@dataclass(frozen=True)
class LiexSplit:
    """One species' split in the reference.

    Attributes
    ----------
    train : tuple of str
        Training subjects (file stems, e.g. ``"S1"``).
    test : str
        The test subject.
    starts : tuple of int
        1-based first frame of each test window in the preprocessed track.
    n_in, n_out : int
        Observed and ground-truth frames per window.
    """

    train: tuple[str, ...]
    test: str
    starts: tuple[int, ...]
    n_in: int
    n_out: int

    @property
    def window_length(self) -> int:
        """Frames per test window, ``n_in + n_out``."""
        return self.n_in + self.n_out

    # Read-only mapping access too (``split["test"]``, ``split.get("n_out")``),
    # for code that treats a split as a plain record.
    def __getitem__(self, key: str) -> Any:
        if key not in self.keys():
            raise KeyError(key)
        return getattr(self, key)

    def get(self, key: str, default: Any = None) -> Any:
        return getattr(self, key) if key in self.keys() else default

    def keys(self) -> tuple[str, ...]:
        return tuple(f.name for f in fields(self))


SPLITS: dict[str, LiexSplit] = {
    "fish": LiexSplit(
        train=("S1", "S2", "S3", "S4", "S5", "S7", "S8"),  # S5, S8 exist upstream only as .mat files
        test="S6",
        starts=(1, 201, 401, 601, 801, 1001, 1201, 1401),
        n_in=50,
        n_out=100,
    ),
    "mouse": LiexSplit(
        train=("S1", "S3", "S4"),
        test="S2",
        starts=(1, 243, 374, 499, 624, 749, 878, 1003),
        n_in=50,
        n_out=75,
    ),
}
N_JOINTS: dict[str, int] = {"fish": 21, "mouse": 5}
#: Prediction indices (0 = first predicted frame) of the table columns.
HORIZON_FRAMES: tuple[int, ...] = (1, 3, 7, 9, 13, 15, 17, 24)
N_IN: int = 50
#: Taps of the fish's causal moving average, and frames dropped after it.
SMOOTH_WINDOW: int = 3
STD_EPS: float = 1e-4
_SKELETONS = {"fish": "liex-fish", "mouse": "liex-mouse"}


def _check_species(species: str) -> str:
    if species not in SPLITS:
        raise ValueError(f"species must be 'fish' or 'mouse', not {species!r}")
    return species


def parents(n_joints: int) -> NDArray[np.int64]:
    """Parents of a single chain ``0 -> 1 -> ... -> n-1``: ``(-1, 0, 1, ..., n-2)``."""
    return np.arange(-1, n_joints - 1, dtype=np.int64)


def track_path(root: Path, species: str, subject: str) -> Path:
    """``root/<species>/<subject>.txt`` (``root`` is the ``liex`` data folder)."""
    return Path(root) / _check_species(species) / f"{subject}.txt"


def read_raw(path: Path, species: str | None = None) -> NDArray[np.float64]:
    """A raw Lie-X track as (T, J, 3) float64, exactly as recorded (tracker units).

    Uses :func:`labpipe.io.read` (format ``liex``); ``species`` picks the
    skeleton, else it is chosen by the joint count.
    """
    skeleton = None if species is None else _SKELETONS[_check_species(species)]
    session = read(Path(path), format="liex", skeleton=skeleton)
    return np.asarray(session.keypoints[:, 0], dtype=np.float64)


def smooth_causal(x: ArrayLike, window: int | str = SMOOTH_WINDOW) -> NDArray[np.float64]:
    """MATLAB ``filter(ones(1, w) / w, 1, x)`` along axis 0.

    ``y[n] = sum_{k < w} x[n - k] / w`` with zeros before the first frame
    (so the first ``w - 1`` outputs are damped towards 0, which is why the
    reference drops the first frames afterwards; :func:`preprocess` drops
    ``w`` of them). No frame is dropped here, so output frame ``n`` stays
    aligned with input frame ``n``.

    Parameters
    ----------
    x : (T, ...)
    window
        Number of taps ``w``, or a species name for that species' filter:
        ``"fish"`` is 3 taps, ``"mouse"`` none (a copy of ``x``).

    Returns
    -------
    (T, ...)
    """
    x = np.asarray(x, dtype=np.float64)
    if isinstance(window, str):
        window = SMOOTH_WINDOW if _check_species(window) == "fish" else 1
    if window < 1:
        raise ValueError(f"window must be at least 1 tap, not {window}")
    y = x / window
    for k in range(1, window):  # loop over taps, not frames
        y[k:] += x[:-k] / window
    return y


def preprocess(raw: ArrayLike, species: str) -> NDArray[np.float64]:
    """The reference's preprocessing of a raw (T, J, 3) track, -> (T', J, 3).

    Fish: :func:`smooth_causal` (3 taps) then drop the first 3 frames
    (``T' = T - 3``; output frame ``k`` = mean of raw frames ``k+1 .. k+3``).
    Mouse: unchanged (``T' = T``). Both: joint 0 subtracted from all
    joints, so the root sits at the origin in every frame.
    """
    x = np.asarray(raw, dtype=np.float64)
    if x.ndim != 3 or x.shape[-1] != 3:
        raise ValueError(f"expected a (T, J, 3) track, got shape {x.shape}")
    if _check_species(species) == "fish":
        x = smooth_causal(x, SMOOTH_WINDOW)[SMOOTH_WINDOW:]
    return x - x[:, :1, :]


def load_track(path: Path, species: str) -> NDArray[np.float64]:
    """Read and preprocess one track: (T', J, 3) root-centred positions.

    See :func:`preprocess` for exactly what is done (fish: causal 3-frame
    moving average, first 3 frames dropped; mouse: nothing), then joint 0
    is subtracted.
    """
    return preprocess(read_raw(path, species), species)


def rotation_features(positions: ArrayLike) -> NDArray[np.float64]:
    """The reference's network vector of chain positions, (..., J, 3) -> (..., 3 (J - 1)).

    Rotation vectors (radians) of the bones leaving joints ``0 .. J-2``,
    each relative to the previous bone (the first relative to the world
    x-axis), in the reference's minimal-world-frame convention. Computed
    with ``inverse_kinematics(positions, parents, frames="reference")``;
    labpipe row ``j + 1`` is the reference's row ``j`` (module docstring).
    Bone lengths and the root position are not part of the vector.
    """
    x = np.asarray(positions, dtype=np.float64)
    if x.ndim < 2 or x.shape[-1] != 3:
        raise ValueError(f"expected (..., J, 3) positions, got shape {x.shape}")
    j = x.shape[-2]
    ik = inverse_kinematics(x, parents(j), frames="reference")
    return np.ascontiguousarray(ik[..., 1:, :3]).reshape(x.shape[:-2] + (3 * (j - 1),))


def features_to_positions(features: ArrayLike, bone_lengths: ArrayLike) -> NDArray[np.float64]:
    """Forward kinematics of the network vector: (..., 3 (J - 1)) -> (..., J, 3).

    The inverse of :func:`rotation_features` given the bone lengths; the
    root is put at the origin (as in the root-centred data and in the
    reference's own FK, which also uses fixed lengths).

    Parameters
    ----------
    features : (..., 3 (J - 1))
        Rotation vectors of the bones ``k -> k+1``, reference order.
    bone_lengths : (J - 1,) or (J,), or broadcastable to (..., J - 1) / (..., J)
        Either the reference's order, length of bone ``k -> k+1`` (J - 1
        numbers: :func:`reference_bone_lengths`, :func:`chain_bone_lengths`),
        or labpipe's per-joint order, length of the bone ending at joint
        ``j`` with the root's entry ignored (J numbers:
        :func:`labpipe.kinematics.bone_lengths`,
        :func:`labpipe.kinematics.estimate_bone_lengths`). Tracker units.
        Per-frame lengths reproduce the positions exactly; fixed lengths
        give the positions the reference's FK gives.

    Returns
    -------
    (..., J, 3) positions, joint 0 at the origin.
    """
    f = np.asarray(features, dtype=np.float64)
    if f.ndim < 1 or f.shape[-1] % 3:
        raise ValueError(f"features must have 3 (J - 1) numbers in the last axis, got shape {f.shape}")
    nb = f.shape[-1] // 3
    lengths = np.asarray(bone_lengths, dtype=np.float64)
    if lengths.shape[-1:] == (nb + 1,):  # labpipe's per-joint lengths: drop the root's entry
        lengths = lengths[..., 1:]
    if lengths.shape[-1:] != (nb,):
        raise ValueError(
            f"{nb} bones in the features but bone_lengths has shape {lengths.shape} "
            f"(expected {nb} per-bone or {nb + 1} per-joint lengths in the last axis)"
        )
    batch = np.broadcast_shapes(f.shape[:-1], lengths.shape[:-1])
    params = np.zeros(batch + (nb + 1, 6))
    params[..., 1:, :3] = f.reshape(f.shape[:-1] + (nb, 3))
    params[..., 1:, 3] = lengths
    return forward_kinematics(params, parents(nb + 1))


def chain_bone_lengths(positions: ArrayLike) -> NDArray[np.float64]:
    """Per-frame lengths of the bones ``k -> k+1``, (..., J, 3) -> (..., J - 1)."""
    x = np.asarray(positions, dtype=np.float64)
    return np.linalg.norm(np.diff(x, axis=-2), axis=-1)


def reference_bone_lengths(root: Path, species: str) -> NDArray[np.float64]:
    """The reference's fixed FK bone table: (J - 1,) lengths in tracker units.

    The reference reads them from frame 0 of its ``y_test/test_0`` file, the
    first ground-truth frame (window frame 50) of the first test window,
    and rounds them to 0.01. Per-frame lengths jitter (mouse: about 8 to 23
    around 12.5), so for physical errors a median over the training frames
    (:func:`labpipe.kinematics.estimate_bone_lengths`) is a sturdier choice;
    this function is for comparing with the reference.
    """
    _, pos = test_windows(root, species)
    return np.round(chain_bone_lengths(pos[0, SPLITS[species].n_in]), 2)


def test_windows(root: Path, species: str, stride: int | None = None) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The reference's 8 test windows of the test subject, or windows all along it.

    Parameters
    ----------
    root
        The ``liex`` data folder (holding ``fish/`` and ``mouse/``).
    species
        ``"fish"`` (S6, 150 frames) or ``"mouse"`` (S2, 125 frames).
    stride
        None: the reference's 8 windows (``SPLITS[species].starts``, the
        paper's Table 2). An int k >= 1: a window starting at every k-th
        preprocessed frame (0, k, 2k, ...) while a whole one fits: with 8
        windows a difference of a few per cent between two forecasters is
        within the sampling noise, with a couple of hundred it is not.

    Returns
    -------
    features : (N, 50 + n_out, 3 (J - 1))
        :func:`rotation_features` of the frames (radians).
    positions : (N, 50 + n_out, J, 3)
        Root-centred preprocessed positions (tracker units).
        Frames 0-49 are observed, 50 onwards the ground truth.
    """
    split = SPLITS[_check_species(species)]
    pos = load_track(track_path(root, species, split.test), species)
    if stride is None:
        starts = np.asarray(split.starts) - 1  # 1-based -> 0-based
    else:
        if int(stride) < 1:
            raise ValueError(f"stride must be >= 1, got {stride}")
        starts = np.arange(0, max(len(pos) - split.window_length + 1, 1), int(stride))
    last = starts[-1] + split.window_length
    if last > len(pos):
        raise ValueError(f"{species} {split.test} has {len(pos)} preprocessed frames, the windows need {last}")
    rows = starts[:, None] + np.arange(split.window_length)
    windows = pos[rows]
    return rotation_features(windows), windows


# The name starts with "test": keep pytest from collecting it where a test module imports it.
test_windows.__test__ = False  # type: ignore[attr-defined]


def missing_subjects(root: Path, species: str) -> list[str]:
    """Training subjects of the split whose raw track is absent under ``root``."""
    return [s for s in SPLITS[_check_species(species)].train if not track_path(root, species, s).exists()]


def train_positions(root: Path, species: str, split_jumps: float | None = None) -> list[NDArray[np.float64]]:
    """Preprocessed, root-centred positions (T_i, J, 3) of the training subjects that exist.

    The position-space counterpart of :func:`train_tracks` (same files,
    order, preprocessing and ``split_jumps``).
    """
    out = []
    for subject in SPLITS[_check_species(species)].train:  # loop over files
        path = track_path(root, species, subject)
        if not path.exists():
            continue
        raw = read_raw(path, species)
        pieces = [raw]
        if split_jumps is not None:
            step = np.linalg.norm(np.diff(raw[:, 0], axis=0), axis=-1)
            cuts = np.flatnonzero(step > split_jumps) + 1
            pieces = [p for p in np.split(raw, cuts) if len(p) > SMOOTH_WINDOW + 1]
        out.extend(preprocess(p, species) for p in pieces)
    return out


def train_tracks(root: Path, species: str, split_jumps: float | None = None) -> list[NDArray[np.float64]]:
    """Feature sequences (T_i, 3 (J - 1)) of the training subjects that exist.

    Parameters
    ----------
    root
        The ``liex`` data folder.
    species
    split_jumps
        ``None`` (the reference): each file is one sequence. Fish S3 and S7
        hold two recordings back to back (the root jumps by 2,450 and 3,800
        units in one frame, against a median of 90-185), and fish S1 has
        tracker glitches (jumps of 1,000-7,000 units near raw frames 940
        and 1,456-1,462); a threshold here (e.g. 1000 tracker units of raw
        root displacement between consecutive frames) cuts each file there
        *before* preprocessing, and pieces of 4 frames or fewer are
        dropped. The reference does not do this.

    Returns
    -------
    list of (T_i, D) arrays, in split order; absent subjects are skipped
    (see :func:`missing_subjects`).
    """
    return [rotation_features(p) for p in train_positions(root, species, split_jumps)]


def reference_error(pred: ArrayLike, gt: ArrayLike, eps: float = STD_EPS) -> NDArray[np.float64]:
    """The reference's Table 2 number per forecast frame (radians).

    What the reference's Python evaluation computes for fish and mouse (its
    ``mean_euler_error`` on raw rotation vectors; because of a loop bug only
    the last frame is ever converted to Euler angles, hmr-reference.md
    section 7):

        err[t] = mean_n || pred[n, t, K_n] - gt[n, t, K_n] ||_2,
        K_n = { d in 6 .. D-1 : std_t gt[n, :, d] > 1e-4 },

    i.e. the L2 norm, over the rotation-vector components of joints 2 .. J-2
    (dims 0-5, the first two joints, are left out as the human code's
    "global" dims) that move within the window's ground truth, of the
    difference of rotation vectors, averaged over windows. Not a per-joint
    mean and not an Euler error. Index the result with
    :data:`HORIZON_FRAMES` for the table's columns.

    Parameters
    ----------
    pred, gt : (N, T, D) or (T, D)
        Rotation-vector features (:func:`rotation_features`), radians.
    eps
        Std threshold.

    Returns
    -------
    (T,) float64
    """
    pred = np.asarray(pred, dtype=np.float64)
    gt = np.asarray(gt, dtype=np.float64)
    if pred.shape != gt.shape:
        raise ValueError(f"pred {pred.shape} and gt {gt.shape} differ in shape")
    if pred.ndim == 2:
        pred, gt = pred[None], gt[None]
    if pred.ndim != 3:
        raise ValueError(f"expected (N, T, D) or (T, D) arrays, got shape {pred.shape}")
    keep = np.std(gt, axis=1) > eps  # (N, D)
    keep[:, :6] = False
    diff = np.where(keep[:, None, :], gt - pred, 0.0)
    return np.sqrt(np.sum(diff * diff, axis=-1)).mean(axis=0)


def transport_features(positions: ArrayLike) -> NDArray[np.float64]:
    """Smooth features of chain positions for training: (..., J, 3) -> (..., 2 (J - 1)).

    The rotation of every bone relative to its parent bone in labpipe's
    ``transport`` frames (:mod:`labpipe.kinematics`): the minimal rotation
    from the parent's x-axis to the bone, so only its y and z components are
    kept (x is 0). Unlike the reference's vector (:func:`rotation_features`),
    which measures every frame against the *world* x-axis and jumps by up to
    pi whenever a bone swings through -x, these change smoothly with the
    pose; only the first bone (relative to the world) can still jump, when
    the head turns through -x. Models train on these; predictions are
    mapped back to positions (:func:`transport_to_positions`) and, for the
    Table 2 metric, to the reference's vector.
    """
    x = np.asarray(positions, dtype=np.float64)
    j = x.shape[-2]
    ik = inverse_kinematics(x, parents(j), frames="transport")
    return np.ascontiguousarray(ik[..., 1:, 1:3]).reshape(x.shape[:-2] + (2 * (j - 1),))


def transport_to_positions(features: ArrayLike, bone_lengths: ArrayLike) -> NDArray[np.float64]:
    """Forward kinematics of :func:`transport_features`: (..., 2 (J - 1)) -> (..., J, 3), root at the origin."""
    f = np.asarray(features, dtype=np.float64)
    nb = f.shape[-1] // 2
    w = np.zeros(f.shape[:-1] + (nb, 3))
    w[..., 1:3] = f.reshape(f.shape[:-1] + (nb, 2))
    return features_to_positions(w.reshape(f.shape[:-1] + (3 * nb,)), bone_lengths)


# --------------------------------------------------------------------------
# Heading-canonical features
# --------------------------------------------------------------------------
#
# The reference's vector and the transport features both carry the global
# heading in the first bone's rotation relative to the *world* x-axis. The
# Lie-X fish turns continuously (its first bone turns by a median 2.6 rad
# within a 60-frame training window; 21 % of the test frames point within
# 25 degrees of -x, where the minimal rotation from +x is singular), so that
# rotation wraps and jumps, and an error in it swings the whole body. The
# canonical features instead describe each frame in its own heading frame
# and carry the heading as an unwrapped yaw angle, taken relative to one
# frame of the window by a subtraction: CANONICAL_REFERENCE.

CANONICAL_REFERENCE = -2
"""The window frame (counted from the window's end) whose yaw the canonical features are relative to.

-2 is the last frame a sequence-to-sequence encoder reads (the newest frame,
-1, is the decoder's first input): the encoder's input then depends on
nothing the newest frame brings, so a live loop can run the encoder for
frame ``t + 1``'s forecast while it waits for that frame
(:mod:`labpipe.live.predictor`). Bundles written before this constant
existed used -1 and say so by lacking ``features["yaw_reference"]``
(:func:`canonical_reference`).
"""


def canonical_reference(features: dict) -> int:
    """The yaw reference (from the window's end, :data:`CANONICAL_REFERENCE`) of a bundle's ``features`` entry."""
    return int(features.get("yaw_reference", -1))


def heading_pitch(positions: ArrayLike) -> NDArray[np.float64]:
    """Yaw and pitch of the first bone, (..., J, 3) -> (..., 2), radians.

    With ``d`` the first bone (joint 0 -> 1): yaw ``psi = atan2(d_y, d_x)``
    in (-pi, pi], pitch ``theta = atan2(d_z, |d_xy|)`` in [-pi/2, pi/2]
    (z is the tracker's depth axis, about vertical for these overhead
    recordings).
    """
    x = np.asarray(positions, dtype=np.float64)
    d = x[..., 1, :] - x[..., 0, :]
    psi = np.arctan2(d[..., 1], d[..., 0])
    theta = np.arctan2(d[..., 2], np.hypot(d[..., 0], d[..., 1]))
    return np.stack([psi, theta], axis=-1)


def body_frames(psi: ArrayLike, theta: ArrayLike) -> NDArray[np.float64]:
    """The heading frames ``B = Rz(psi) Ry(-theta)``, (...,) -> (..., 3, 3).

    Columns: the first bone's direction, the horizontal axis to its left,
    and their cross product; no roll about the bone.
    """
    psi = np.asarray(psi, dtype=np.float64)
    theta = np.asarray(theta, dtype=np.float64)
    cp, sp, ct, st = np.cos(psi), np.sin(psi), np.cos(theta), np.sin(theta)
    # filled in place rather than stacked: a dozen NumPy calls, cheap enough for the live loop's few poses
    out = np.zeros(np.broadcast_shapes(psi.shape, theta.shape) + (3, 3))
    out[..., 0, 0] = cp * ct
    out[..., 0, 1] = -sp
    out[..., 0, 2] = -cp * st
    out[..., 1, 0] = sp * ct
    out[..., 1, 1] = cp
    out[..., 1, 2] = -sp * st
    out[..., 2, 0] = st
    out[..., 2, 2] = ct
    return out


def canonical_frame_features(positions: ArrayLike) -> NDArray[np.float64]:
    """Per-frame heading-canonical features, (..., J, 3) -> (..., 2 (J - 1)); one frame at a time.

    ``[psi, theta, s]``: the first bone's yaw (wrapped to (-pi, pi]) and
    pitch (:func:`heading_pitch`), then ``s``, the :func:`transport_features`
    of bones ``1 .. J-2`` (2 numbers each) of the frame rotated into its
    own heading frame (``B^T x``, :func:`body_frames`), in which the first
    bone lies on +x and its own transport rotation is 0 (dropped). ``s``
    does not change when the animal turns about the vertical axis.

    Each frame needs only itself, so a live loop can cache these per frame;
    :func:`canonical_features` then unwraps the yaw over a window and makes
    it relative to one frame (a cumulative sum and a subtraction).
    """
    x = np.asarray(positions, dtype=np.float64)
    x = x - x[..., :1, :]
    hp = heading_pitch(x)
    b = body_frames(hp[..., 0], hp[..., 1])
    body = np.einsum("...ij,...ki->...kj", b, x)  # B^T x_k
    shape = transport_features(body)[..., 2:]
    return np.concatenate([hp, shape], axis=-1)


def unwrap_yaw(psi: ArrayLike) -> NDArray[np.float64]:
    """``np.unwrap`` along the last axis, with NaN frames as gaps: (..., T) -> (..., T).

    A NaN (a frame whose first bone is missing) stays NaN, and the next
    finite frame is unwrapped from the last finite one before it, so one
    missing frame does not make every later yaw NaN (as plain ``np.unwrap``
    does). Leading NaN frames stay NaN; the first finite yaw is kept as is.
    """
    psi = np.asarray(psi, dtype=np.float64)
    finite = np.isfinite(psi)
    if finite.all():
        return np.unwrap(psi, axis=-1)
    idx = np.where(finite, np.arange(psi.shape[-1]), 0)
    np.maximum.accumulate(idx, axis=-1, out=idx)  # the last finite frame at or before each frame
    filled = np.take_along_axis(np.where(finite, psi, 0.0), idx, axis=-1)
    # before the first finite frame the fill is 0: a step from 0 to any wrapped yaw is in (-pi, pi], kept as is
    out = np.unwrap(filled, axis=-1)
    out[~finite] = np.nan
    return out


def canonical_features(positions: ArrayLike, reference: int | None = -1) -> NDArray[np.float64]:
    """Heading-canonical features of windows, (..., T, J, 3) -> (..., T, 2 (J - 1)).

    :func:`canonical_frame_features` of every frame, with the yaw unwrapped
    along the time axis (each step taken as the shorter way round) and, for
    an integer ``reference``, made relative to that frame's yaw, so that
    the reference frame has yaw 0 and the heading varies smoothly through
    any number of turns. ``reference=None`` keeps the unwrapped absolute
    yaw (continuous from the first frame's wrapped value), e.g. for whole
    training sequences from which windows are cut later and made relative
    by subtracting their reference frame's yaw.
    """
    f = canonical_frame_features(positions)
    if f.ndim < 2:
        raise ValueError(f"expected (..., T, J, 3) positions, got shape {np.shape(positions)}")
    f[..., 0] = unwrap_yaw(f[..., 0])
    if reference is not None:
        f[..., 0] -= f[..., reference : (reference + 1) or None, 0]
    return f


def canonical_to_positions(features: ArrayLike, bone_lengths: ArrayLike, heading: ArrayLike = 0.0) -> NDArray[np.float64]:
    """Positions of canonical features, (..., 2 (J - 1)) -> (..., J, 3), root at the origin.

    ``heading`` (broadcastable to ``features.shape[:-1]``) is added to the
    yaw: the reference frame's yaw for window-relative features, 0 to stay
    in the window's canonical frame. ``bone_lengths`` as in
    :func:`features_to_positions`.
    """
    f = np.asarray(features, dtype=np.float64)
    psi = f[..., 0] + np.asarray(heading, dtype=np.float64)
    body_f = np.concatenate([np.zeros(f.shape[:-1] + (2,)), f[..., 2:]], axis=-1)
    body = transport_to_positions(body_f, bone_lengths)
    b = body_frames(psi, f[..., 1])
    return np.einsum("...ij,...kj->...ki", b, body)


def canonical_mirror_signs(n_joints: int) -> NDArray[np.float64]:
    """Signs that mirror canonical features left-right, (2 (J - 1),).

    Reflecting the world through a vertical plane (y -> -y) negates the
    yaw, keeps the pitch, and in the heading frame reflects y, which keeps
    each transport rotation's y component and negates its z component.
    """
    signs = np.ones(2 * (n_joints - 1))
    signs[0] = -1.0
    signs[3::2] = -1.0
    return signs


def canonical_to_positions_torch(features, bone_lengths):
    """Differentiable :func:`canonical_to_positions` (heading 0) in torch.

    Parameters
    ----------
    features : Tensor (..., 2 (J - 1))
    bone_lengths : Tensor (J - 1,) or broadcastable to (..., J - 1)
        Length of bone ``k -> k+1``.

    Returns
    -------
    Tensor (..., J, 3), joint 0 at the origin.
    """
    import torch

    from labpipe.lie_torch import so3_exp

    nb = features.shape[-1] // 2
    psi, theta = features[..., 0], features[..., 1]
    cp, sp, ct, st = torch.cos(psi), torch.sin(psi), torch.cos(theta), torch.sin(theta)
    zero = torch.zeros_like(cp)
    b = torch.stack(
        [
            torch.stack([cp * ct, -sp, -cp * st], -1),
            torch.stack([sp * ct, cp, -sp * st], -1),
            torch.stack([st, zero, ct], -1),
        ],
        -2,
    )  # (..., 3, 3)
    lengths = torch.as_tensor(bone_lengths, dtype=features.dtype, device=features.device)
    lengths = lengths.expand(features.shape[:-1] + (nb,))
    w = features[..., 2:].reshape(features.shape[:-1] + (nb - 1, 2))
    w = torch.cat([torch.zeros_like(w[..., :1]), w], dim=-1)  # (..., nb - 1, 3): x component 0
    rel = so3_exp(w)  # (..., nb - 1, 3, 3)
    rot = b
    joints = [torch.zeros_like(b[..., 0])]
    pos = joints[0] + lengths[..., 0:1] * rot[..., :, 0]
    joints.append(pos)
    for k in range(1, nb):  # loop over bones (J - 1 <= 20), all frames at once
        rot = rot @ rel[..., k - 1, :, :]
        pos = pos + lengths[..., k : k + 1] * rot[..., :, 0]
        joints.append(pos)
    return torch.stack(joints, dim=-2)
