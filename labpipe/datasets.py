"""From an experiment's ``[data]`` table to model-space sequences, test windows and metrics.

Every protocol ends in the same :class:`ForecastData`, so every model kind
trains and is evaluated through one harness with one set of metrics:

``h36m``
    Human3.6M exponential maps at 25 fps, z-scored over the training
    subjects, the 54 dims that vary (Martinez et al.'s protocol); test on
    the 8 SRNN windows of subject 5 per action. Metrics: the protocol's
    mean Euler-angle error, and the mean per-joint position error in mm of
    the body-centred poses (FK of the exp-maps).
``liex``
    Lie-X fish or mouse: the reference's preprocessing and its Lie rotation
    vectors in radians (no normalisation, as the reference); test on its 8
    fixed windows of the test subject, or with ``test_stride = k`` on a
    window every k frames of it. Metrics: the reference's Table 2
    number (its definition in :func:`labpipe.protocols.liex.reference_error`)
    and the position error in the data's units after FK with the window's
    own bone lengths.
``sessions``
    a lab's own session files (``[data] train = [...]``, ``test = [...]``,
    paths or globs relative to the experiment file; fitted first if they
    are not): root displacements and bone rotations, z-scored
    (:mod:`labpipe.features`), 2-D or 3-D; test windows slide over the test
    sessions every ``test_stride`` frames (default ``test_output // 2``),
    skipping windows with missing joints. Metric: position error in the
    sessions' units (px for a top-down camera).
``features = "transport"`` (``liex``): bone rotations in labpipe's smooth
    transport frames instead of the reference's world-referenced ones
    (:func:`labpipe.protocols.liex.transport_features`); predictions are
    turned back into the reference's vector for its metric.
``features = "canonical"`` (``liex``): heading-canonical features
    (:func:`labpipe.protocols.liex.canonical_features`): the first bone's
    yaw, unwrapped and relative to the last frame the encoder reads (the
    one before the newest; :data:`labpipe.protocols.liex.CANONICAL_REFERENCE`), its
    pitch, and the body's transport rotations in its own heading frame.
    Training sequences keep the absolute unwrapped yaw; every window cut
    from them is made relative by ``ForecastData.window_transform``. The
    features have a left-right mirror (``mirror_signs``) and a
    differentiable decoder to positions (``positions_torch``) for the
    ``position`` loss.
``features = "xyz"`` (``liex``) gives the XYZ baseline's input:
    root-centred joint coordinates, evaluated in position units only.

Validation windows come from held-out blocks (``validation_fraction`` of
the frames, every k-th block of ``validation_block`` frames, by default twice
the training window; ``validation =
"tail"`` holds out each sequence's tail instead) of the training
sequences: training subjects only, never the test subject.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from labpipe.errors import InputError
from labpipe.experiment import Experiment
from labpipe.metrics import mpjpe
from labpipe.skeleton import load_skeleton

Evaluator = Callable[[str, np.ndarray, np.ndarray], dict[str, np.ndarray]]


@dataclass
class ForecastData:
    """Model-space data of one experiment.

    Attributes
    ----------
    input_size
        D, the width of a frame in model space.
    fps
        Frame rate of the sequences (horizons in ms use it).
    train, validation
        (T, D) float32 sequences; validation is held out from the training subjects.
    test
        Group name (an action, or the test subject) -> (N, T_in + T_out, D) windows.
    evaluate
        ``evaluate(group, pred, windows)``: ``pred`` (N, T_out, D) for the
        windows of ``group``; returns metric name -> (T_out,) errors.
    features
        JSON description of the feature space (kind, normalisation), stored
        in the bundle so ``predict`` maps sessions the same way.
    skeleton_toml
        The skeleton the features describe.
    """

    input_size: int
    fps: float
    train: list[np.ndarray]
    validation: list[np.ndarray]
    test: dict[str, np.ndarray]
    evaluate: Evaluator
    features: dict[str, Any]
    skeleton_toml: str
    notes: list[str] = field(default_factory=list)
    #: per-dimension weights of the ``linearized`` loss, (D,), or None where it is not defined: for the Lie-X
    #: features the length of chain a dim moves, for Human3.6M each body dim's variance (radians, not z-scores)
    loss_weights: np.ndarray | None = None
    #: ``window_transform(windows, t_in)``: makes windows (N, L, D) cut from ``train`` / ``validation``
    #: window-relative (their frame ``t_in - 1`` is the reference); None where sequences are model space already
    window_transform: Callable[[np.ndarray, int], np.ndarray] | None = None
    #: (D,) signs that mirror a model-space frame left-right (augmentation), or None
    mirror_signs: np.ndarray | None = None
    #: differentiable model features (..., D) -> positions (..., J, 3) in units of the median bone length, for
    #: the ``position`` loss; None where it is not defined
    positions_torch: Callable[[Any], Any] | None = None


def split_validation(seqs: list[np.ndarray], fraction: float, block: int) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Hold out every k-th block of ``block`` frames of every sequence for validation (k = 1 / fraction).

    Interleaved blocks sample the whole recording: a held-out *tail* can be
    unrepresentative (Lie-X fish S1 ends in a run of frozen, repeated
    frames, which made tail validation reward standing still). Training
    keeps the frames between held-out blocks as separate pieces, so no
    training window overlaps a validation frame.
    """
    if not 0 <= fraction < 1:
        raise ValueError(f"validation_fraction must be in [0, 1), got {fraction}")
    if fraction == 0:
        return list(seqs), []
    every = max(2, int(round(1 / fraction)))
    train, val = [], []
    for s in seqs:
        n_blocks = len(s) // block
        if n_blocks >= every:
            held = set(range(every // 2, n_blocks, every))
        elif n_blocks >= 3:  # short: one block from the middle
            held = {n_blocks // 2}
        else:  # too short for blocks: its tail
            t, v = split_tail([s], fraction)
            train += t
            val += v
            continue
        start = 0
        for b in sorted(held):
            train.append(s[start : b * block])
            val.append(s[b * block : (b + 1) * block])
            start = (b + 1) * block
        train.append(s[start:])
    return [t for t in train if len(t)], val


def split_tail(seqs: list[np.ndarray], fraction: float) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Cut the last ``fraction`` of every sequence off for validation."""
    if not 0 <= fraction < 1:
        raise ValueError(f"validation_fraction must be in [0, 1), got {fraction}")
    train, val = [], []
    for s in seqs:
        cut = int(round(len(s) * (1 - fraction)))
        train.append(s[:cut])
        if fraction > 0:
            val.append(s[cut:])
    return train, val


def _split(exp: Experiment, seqs: list[np.ndarray]) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Training/validation split as the experiment says (``validation = "blocks"`` or ``"tail"``)."""
    fraction = exp.data.get("validation_fraction", 0.1)
    how = exp.data.get("validation", "blocks")
    if how == "tail":
        return split_tail(seqs, fraction)
    if how != "blocks":
        raise InputError(exp.path, f"[data] validation must be 'blocks' or 'tail', found {how!r}")
    block = exp.data.get("validation_block", 2 * (exp.windows.input + exp.windows.output))
    if not isinstance(block, int) or isinstance(block, bool) or block < exp.windows.input + exp.windows.output:
        raise InputError(exp.path, f"[data] validation_block must be an integer of at least one training window "
                                   f"({exp.windows.input + exp.windows.output} frames), found {block!r}")
    return split_validation(seqs, fraction, block)


def build_data(exp: Experiment) -> ForecastData:
    """Load and prepare the data an experiment names."""
    builders = {"h36m": _h36m, "liex": _liex, "sessions": _sessions}
    if exp.protocol not in builders:
        raise InputError(exp.path, f"protocol {exp.protocol!r} is not available for training yet")
    return builders[exp.protocol](exp)


def _root(exp: Experiment, default: str) -> Path:
    root = exp.resolve(exp.data.get("root", default))
    if not root.is_dir():
        raise InputError(exp.path, f"[data] root {root} is not a folder")
    return root


def _h36m(exp: Experiment) -> ForecastData:
    from labpipe.io.h36m import expmap_to_positions
    from labpipe.protocols import h36m as P

    root = _root(exp, "../shared/data/h36m")
    actions = tuple(exp.data.get("actions", P.ACTIONS))
    test_actions = tuple(exp.data.get("test_actions", ("walking", "eating", "smoking", "greeting", "posing", "walkingdog")))
    unknown = sorted(set(actions + test_actions) - set(P.ACTIONS))
    if unknown:
        raise InputError(exp.path, f"[data] unknown Human3.6M actions: {', '.join(unknown)}")
    full = P.load_sequences(root, P.TRAIN_SUBJECTS, actions, downsample=False)
    if not full:
        raise InputError(root, "no Human3.6M training files found")
    stats = P.NormStats.from_sequences(list(full.values()))
    seqs = [s[::2] for s in full.values()]
    train, val = _split(exp, [stats.normalize(s).astype(np.float32) for s in seqs])
    test_seqs = P.load_sequences(root, (P.TEST_SUBJECT,), test_actions)
    t_in, t_out = exp.windows.input, exp.windows.test_output
    raw_windows: dict[str, np.ndarray] = {}
    test: dict[str, np.ndarray] = {}
    for action in test_actions:
        w = P.srnn_windows(test_seqs, action)[:, 50 - t_in : 50 + t_out]
        raw_windows[action] = w
        test[action] = stats.normalize(w).astype(np.float32)
    skeleton = load_skeleton("h36m-32")
    # The Euler metric is in radians, but the network works in z-scored dims, where a joint angle that barely
    # moves (std 0.09 rad) counts 70 times more than one that moves a lot (std 0.74 rad). The ``linearized``
    # loss weights each body dim by its variance, so that it is the squared error in radians, what the metric
    # measures to first order; the root's dims (0-5, zeroed by the metric but fed back to the decoder) keep
    # weight 1, and the body's weights average 1.
    body = stats.dims_to_use >= 6
    var = stats.std[stats.dims_to_use] ** 2
    weights = np.where(body, var / var[body].mean(), 1.0).astype(np.float32)

    def evaluate(group: str, pred: np.ndarray, windows: np.ndarray) -> dict[str, np.ndarray]:
        truth = raw_windows[group][:, t_in:]
        pred99 = stats.unnormalize(pred.astype(np.float64))
        body = lambda x: expmap_to_positions(x, skeleton, root="origin")  # noqa: E731
        return {
            "euler": P.mean_euler_error(pred99, truth),
            "mpjpe_mm": mpjpe(body(pred99), body(truth)),
        }

    return ForecastData(
        input_size=len(stats.dims_to_use),
        fps=P.FPS,
        train=train,
        validation=val,
        test=test,
        evaluate=evaluate,
        features={"kind": "h36m_expmap", "norm": stats.to_dict()},
        skeleton_toml=skeleton.to_toml(),
        loss_weights=weights,
    )


def _liex(exp: Experiment) -> ForecastData:
    from labpipe.protocols import liex as P

    species = exp.data.get("species")
    if species not in P.SPLITS:
        raise InputError(exp.path, f"[data] species must be one of {', '.join(P.SPLITS)}, found {species!r}")
    root = _root(exp, "../shared/data/liex")
    kind = exp.data.get("features", "lie")
    if kind not in ("lie", "transport", "canonical", "xyz"):
        raise InputError(exp.path, f"[data] features must be 'lie', 'transport', 'canonical' or 'xyz', found {kind!r}")
    skeleton = load_skeleton(f"liex-{species}")
    t_in, t_out = exp.windows.input, exp.windows.test_output
    stride = exp.data.get("test_stride")  # None: the reference's 8 windows
    if stride is not None and (not isinstance(stride, int) or isinstance(stride, bool) or stride < 1):
        raise InputError(exp.path, f"[data] test_stride must be a whole number of frames >= 1, found {stride!r}")
    feats, positions = P.test_windows(root, species, stride)
    if feats.shape[1] < 50 + t_out:
        raise InputError(exp.path, f"[windows] test_output {t_out} exceeds the protocol's {feats.shape[1] - 50} frames")
    feats = feats[:, 50 - t_in : 50 + t_out]
    positions = positions[:, 50 - t_in : 50 + t_out]
    parents = skeleton.parents
    n_joints = skeleton.n_joints

    from labpipe.kinematics import estimate_bone_lengths

    train_pos = P.train_positions(root, species)  # read once: features and loss weights both need it
    if kind == "lie":
        train_seqs = [P.rotation_features(p) for p in train_pos]
        windows = feats.astype(np.float32)
    elif kind == "transport":
        train_seqs = [P.transport_features(p) for p in train_pos]
        windows = P.transport_features(positions).astype(np.float32)
    elif kind == "canonical":
        train_seqs = [P.canonical_features(p, reference=None) for p in train_pos]  # absolute unwrapped yaw
        ref = t_in + P.CANONICAL_REFERENCE  # the window frame the yaw is relative to
        windows = P.canonical_features(positions, reference=ref).astype(np.float32)
        ref_heading = P.heading_pitch(positions[:, ref])[:, 0]  # (N,) that frame's yaw
    else:
        train_seqs = [p.reshape(len(p), -1) for p in train_pos]
        windows = positions.reshape(len(positions), positions.shape[1], -1).astype(np.float32)
    train, val = _split(exp, [s.astype(np.float32) for s in train_seqs])

    def evaluate(group: str, pred: np.ndarray, windows_: np.ndarray) -> dict[str, np.ndarray]:
        truth_pos = positions[:, t_in:]
        if kind == "xyz":
            return {"mpjpe": mpjpe(pred.reshape(pred.shape[:2] + (n_joints, 3)), truth_pos)}
        lengths = estimate_bone_lengths(positions[:, :t_in], parents, time_axis=1)  # (N, J) from observed frames
        if kind == "transport":
            pred_pos = P.transport_to_positions(pred.astype(np.float64), lengths[:, None, :])
            pred_ref = P.rotation_features(pred_pos)  # the reference's vector of the predicted poses
        elif kind == "canonical":
            pred_pos = P.canonical_to_positions(pred.astype(np.float64), lengths[:, None, :], ref_heading[:, None])
            pred_ref = P.rotation_features(pred_pos)
        else:
            pred_pos = P.features_to_positions(pred.astype(np.float64), lengths[:, None, :])
            pred_ref = pred.astype(np.float64)
        return {
            "reference": P.reference_error(pred_ref, feats[:, t_in:].astype(np.float64)),
            "mpjpe": mpjpe(pred_pos, truth_pos),
        }

    weights = None
    median_lengths = np.nanmedian(np.stack([estimate_bone_lengths(p, parents) for p in train_pos]), axis=0)
    extra: dict[str, Any] = {}
    if kind == "canonical":
        extra["window_transform"] = _relative_yaw
        extra["mirror_signs"] = P.canonical_mirror_signs(n_joints).astype(np.float32)
        unit = float(np.mean(median_lengths[1:]))
        extra["positions_torch"] = _CanonicalDecoder(median_lengths[1:] / unit)
    if kind in ("lie", "transport"):
        # the paper's "linearized Lie" idea: a bone's rotation moves every joint below it, so an error in
        # it costs in proportion to the chain it carries (the reference computes such weights too)
        carried = np.cumsum(median_lengths[1:][::-1])[::-1]  # bone k carries bones k .. J-1
        per_dim = 3 if kind == "lie" else 2
        weights = np.repeat(carried / carried.max(), per_dim).astype(np.float32)
    return ForecastData(
        input_size=windows.shape[-1],
        fps=skeleton.fps,
        train=train,
        validation=val,
        test={species: windows},
        evaluate=evaluate,
        features={"kind": f"liex_{kind}", "species": species}
        | ({"yaw_reference": P.CANONICAL_REFERENCE} if kind == "canonical" else {}),
        skeleton_toml=skeleton.to_toml(),
        loss_weights=weights,
        **extra,
    )


def _relative_yaw(windows: np.ndarray, t_in: int) -> np.ndarray:
    """Canonical windows cut from sequences with the absolute yaw: make the yaw relative to the reference frame.

    The reference is window frame ``t_in + CANONICAL_REFERENCE`` (the last
    frame the encoder reads; :data:`labpipe.protocols.liex.CANONICAL_REFERENCE`).
    """
    from labpipe.protocols.liex import CANONICAL_REFERENCE

    ref = t_in + CANONICAL_REFERENCE
    out = np.array(windows, copy=True)
    out[..., 0] -= out[..., ref : ref + 1, 0]
    return out


class _CanonicalDecoder:
    """Canonical features -> positions (torch) with fixed bone lengths in units of their mean (picklable)."""

    def __init__(self, lengths: np.ndarray) -> None:
        self.lengths = np.asarray(lengths, dtype=np.float64)

    def __call__(self, features):
        import torch

        from labpipe.protocols.liex import canonical_to_positions_torch

        lengths = torch.as_tensor(self.lengths, dtype=features.dtype, device=features.device)
        return canonical_to_positions_torch(features, lengths)


def _session_files(exp: Experiment, key: str) -> list[Path]:
    import glob

    specs = exp.data.get(key, [])
    if isinstance(specs, str):
        specs = [specs]
    files: list[Path] = []
    for spec in specs:
        matched = sorted(glob.glob(str(exp.resolve(spec))))
        if not matched:
            raise InputError(exp.path, f"[data] {key}: {spec!r} matches no file")
        files += [Path(m) for m in matched]
    if not files:
        raise InputError(exp.path, f"[data] {key} lists no session files")
    return files


def finite_segments(seq: np.ndarray, min_len: int) -> list[np.ndarray]:
    """The runs of frames of ``seq`` (T, F) with no NaN, at least ``min_len`` long."""
    ok = np.isfinite(seq).all(axis=1)
    edges = np.flatnonzero(np.diff(np.concatenate([[0], ok.astype(np.int8), [0]])))
    return [seq[a:b] for a, b in zip(edges[::2], edges[1::2]) if b - a >= min_len]


def _sessions(exp: Experiment) -> ForecastData:
    from labpipe.features import LieFeatures
    from labpipe.fit import fit_session
    from labpipe.session import read_session

    def load(path: Path):
        s = read_session(path)
        return s if s.fit is not None else fit_session(s)

    train_sessions = [(p, load(p)) for p in _session_files(exp, "train")]
    test_sessions = [(p, load(p)) for p in _session_files(exp, "test")]
    first_path, first = train_sessions[0]
    for p, s in train_sessions + test_sessions:
        if s.skeleton.joint_names != first.skeleton.joint_names or list(s.skeleton.parents) != list(first.skeleton.parents):
            raise InputError(p, f"skeleton {s.skeleton.name!r} differs from {first_path}'s {first.skeleton.name!r}")
        if s.fps != first.fps or s.n_dims != first.n_dims or s.units != first.units:
            raise InputError(p, f"{s.fps:g} fps, {s.n_dims}-D, {s.units} differs from {first_path} "
                                f"({first.fps:g} fps, {first.n_dims}-D, {first.units})")
    t_in, t_out = exp.windows.input, exp.windows.test_output
    feats = LieFeatures(parents=first.skeleton.parents.copy(), dims=first.n_dims)
    train_raw = [seg for _, s in train_sessions for i in range(s.n_individuals)
                 for seg in finite_segments(feats.raw(s)[:, i], 2)]
    feats.fit_stats(train_raw)
    need = t_in + exp.windows.output
    normed = [feats.normalize(seg).astype(np.float32) for seg in train_raw]
    train, val = _split(exp, [seg for seg in normed if len(seg) >= need])
    stride = int(exp.data.get("test_stride", max(1, t_out // 2)))
    test: dict[str, np.ndarray] = {}
    meta: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
    for p, s in test_sessions:
        z = feats.normalize(feats.raw(s))  # (T, I, F)
        windows, roots, lengths, truth = [], [], [], []
        for i in range(s.n_individuals):
            kp = s.keypoints[:, i]
            both = np.concatenate([z[:, i], kp.reshape(len(kp), -1)], axis=1)
            starts = np.arange(0, len(both) - (t_in + t_out) + 1, stride)
            ok = [a for a in starts if np.isfinite(both[a : a + t_in + t_out]).all()]
            for a in ok:
                windows.append(z[a : a + t_in + t_out, i])
                roots.append(kp[a + t_in - 1, feats.roots])
                lengths.append(s.fit.bone_lengths[i])
                truth.append(kp[a + t_in : a + t_in + t_out])
        if windows:
            test[p.stem] = np.stack(windows).astype(np.float32)
            meta[p.stem] = (np.stack(roots), np.stack(lengths), np.stack(truth))
    if not test:
        raise InputError(exp.path, f"no test window of {t_in + t_out} frames without missing joints in the test sessions")

    def evaluate(group: str, pred: np.ndarray, windows: np.ndarray) -> dict[str, np.ndarray]:
        roots, lengths, truth = meta[group]
        pos = feats.decode(pred.astype(np.float64), roots, lengths)
        return {"mpjpe": mpjpe(pos, truth)}

    return ForecastData(
        input_size=feats.size,
        fps=first.fps,
        train=train,
        validation=val,
        test=test,
        evaluate=evaluate,
        features=feats.to_dict(),
        skeleton_toml=first.skeleton.to_toml(),
    )
