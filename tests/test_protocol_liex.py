"""The reference's fish and mouse protocol: preprocessing, rotation features, windows, Table 2 metric.

The proof is :func:`test_zero_velocity_reproduces_readme_numbers`: zero-velocity
on the reference's windows and preprocessing, scored with the reference's
metric, gives the numbers of ``shared/data/liex/README.md`` to two decimals.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from conftest import shared_file

from labpipe import lie
from labpipe.protocols import liex, zero_velocity

README_ZERO_VELOCITY = {
    "fish": (0.35, 0.45, 0.44, 0.27, 0.13, 0.13, 0.14, 0.14),
    "mouse": (0.40, 0.53, 0.73, 0.95, 1.03, 0.94, 1.07, 1.13),
}


def _random_chain(rng: np.random.Generator, shape: tuple[int, ...], n_joints: int) -> np.ndarray:
    """Chains with bones of random direction and length 0.5-2, root anywhere."""
    d = rng.normal(size=shape + (n_joints - 1, 3))
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    bones = d * rng.uniform(0.5, 2.0, size=shape + (n_joints - 1, 1))
    root = rng.normal(size=shape + (1, 3)) * 10
    return np.concatenate([root, root + np.cumsum(bones, axis=-2)], axis=-2)


def _reference_features(positions: np.ndarray) -> np.ndarray:
    """The reference's formula, written independently of labpipe's IK:

    w_j = log(R(findrot(x, d_{j-1}))^T R(findrot(x, d_j))), d_{-1} = x.
    """
    d = np.diff(positions, axis=-2)
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    x = np.broadcast_to([1.0, 0.0, 0.0], d.shape)
    frames = lie.so3_exp(lie.rotation_between(x, d))  # minimal world frame of each bone
    prev = np.concatenate([np.broadcast_to(np.eye(3), frames[..., :1, :, :].shape), frames[..., :-1, :, :]], axis=-3)
    w = lie.so3_log(np.swapaxes(prev, -1, -2) @ frames)
    return w.reshape(w.shape[:-2] + (-1,))


# ---------------------------------------------------------------- splits and preprocessing


def test_splits() -> None:
    fish, mouse = liex.SPLITS["fish"], liex.SPLITS["mouse"]
    assert fish.train == ("S1", "S2", "S3", "S4", "S5", "S7", "S8") and fish.test == "S6"
    assert fish.starts == tuple(range(1, 1402, 200)) and (fish.n_in, fish.n_out) == (50, 100)
    assert mouse.train == ("S1", "S3", "S4") and mouse.test == "S2"
    assert mouse.starts == (1, 243, 374, 499, 624, 749, 878, 1003) and (mouse.n_in, mouse.n_out) == (50, 75)


def test_splits_read_as_records_too() -> None:
    fish = liex.SPLITS["fish"]
    assert fish["test"] == "S6" and fish.get("n_out") == 100 and fish.get("nope", 7) == 7
    assert set(fish.keys()) == {"train", "test", "starts", "n_in", "n_out"}
    assert fish.window_length == 150
    with pytest.raises(KeyError):
        fish["window"]


def test_smooth_causal_is_matlab_filter() -> None:
    x = np.array([3.0, 6.0, 9.0, 12.0, 15.0])
    # y[n] = (x[n] + x[n-1] + x[n-2]) / 3 with zeros before the start
    np.testing.assert_allclose(liex.smooth_causal(x), [1.0, 3.0, 6.0, 9.0, 12.0])
    np.testing.assert_allclose(liex.smooth_causal(x, "fish"), [1.0, 3.0, 6.0, 9.0, 12.0])
    np.testing.assert_array_equal(liex.smooth_causal(x, "mouse"), x)  # the mouse is not smoothed


def test_preprocess_fish_and_mouse(rng: np.random.Generator) -> None:
    raw = rng.normal(size=(10, 4, 3))
    fish = liex.preprocess(raw, "fish")
    assert fish.shape == (7, 4, 3)
    mean3 = raw[1:4].mean(0)  # frame 0 after preprocessing = mean of raw frames 1, 2, 3
    np.testing.assert_allclose(fish[0], mean3 - mean3[0])
    np.testing.assert_array_equal(fish[:, 0], 0.0)
    mouse = liex.preprocess(raw, "mouse")
    np.testing.assert_allclose(mouse, raw - raw[:, :1])
    with pytest.raises(ValueError, match="species"):
        liex.preprocess(raw, "rat")


# ---------------------------------------------------------------- rotation features


def test_rotation_features_hand_case() -> None:
    # bone 0 along +x (no rotation), bone 1 along +y (pi/2 about z), bone 2 along +y again
    p = np.array([[0.0, 0, 0], [1, 0, 0], [1, 2, 0], [1, 3, 0]])
    np.testing.assert_allclose(
        liex.rotation_features(p), [0, 0, 0, 0, 0, np.pi / 2, 0, 0, 0], atol=1e-15
    )
    # the first bone's rotation is measured from the world x-axis
    q = np.array([[0.0, 0, 0], [0, 1, 0], [0, 1, 1]])
    f = liex.rotation_features(q)
    np.testing.assert_allclose(f[:3], [0, 0, np.pi / 2], atol=1e-15)
    np.testing.assert_allclose(lie.so3_exp(f[:3]) @ [1, 0, 0], [0, 1, 0], atol=1e-15)


def test_rotation_features_match_the_reference_formula(rng: np.random.Generator) -> None:
    p = _random_chain(rng, (50,), 6)
    f = liex.rotation_features(p)
    assert f.shape == (50, 15)
    np.testing.assert_allclose(f, _reference_features(p), atol=1e-10)


def test_features_to_positions_inverts_with_per_frame_lengths(rng: np.random.Generator) -> None:
    p = _random_chain(rng, (3, 20), 5)
    centred = p - p[..., :1, :]
    back = liex.features_to_positions(liex.rotation_features(p), liex.chain_bone_lengths(p))
    assert back.shape == (3, 20, 5, 3)
    np.testing.assert_allclose(back, centred, atol=1e-12)


def test_features_to_positions_fixed_lengths_keep_directions(rng: np.random.Generator) -> None:
    p = _random_chain(rng, (20,), 5)
    lengths = np.array([1.0, 1.5, 0.5, 2.0])
    back = liex.features_to_positions(liex.rotation_features(p), lengths)
    np.testing.assert_allclose(liex.chain_bone_lengths(back), np.broadcast_to(lengths, (20, 4)))
    d0 = np.diff(p, axis=-2) / liex.chain_bone_lengths(p)[..., None]
    d1 = np.diff(back, axis=-2) / lengths[:, None]
    np.testing.assert_allclose(d1, d0, atol=1e-12)
    with pytest.raises(ValueError, match="bones"):
        liex.features_to_positions(liex.rotation_features(p), lengths[:3])
    # labpipe's per-joint lengths (root entry first, ignored) give the same result
    per_joint = np.concatenate([[123.0], lengths])
    np.testing.assert_array_equal(liex.features_to_positions(liex.rotation_features(p), per_joint), back)
    # per-window lengths broadcast over frames
    feats2 = np.stack([liex.rotation_features(p)] * 2)
    batch = liex.features_to_positions(feats2, np.stack([lengths, 2 * lengths])[:, None])
    np.testing.assert_allclose(batch[1], 2 * back, atol=1e-12)


# ---------------------------------------------------------------- metric


def test_reference_error_hand_case() -> None:
    gt = np.zeros((2, 4, 12))
    gt[:, :, 0] = np.arange(4)  # joint 0 (dims 0-5): never counted
    gt[:, :, 6] = np.arange(4) * 0.1  # moving: counted
    gt[:, :, 10] = 0.3  # constant over the window: not counted
    pred = np.zeros_like(gt)
    pred[:, :, 1] = 5.0
    pred[:, :, 9] = 9.0  # constant in gt (0): not counted
    np.testing.assert_allclose(liex.reference_error(pred, gt), np.arange(4) * 0.1, atol=1e-15)
    pred[1, :, 6] = 0.2  # window 1: |0.1 t - 0.2| = 0.2, 0.1, 0, 0.1; window 0 still 0, 0.1, 0.2, 0.3
    np.testing.assert_allclose(liex.reference_error(pred, gt), [0.1, 0.1, 0.1, 0.2], atol=1e-15)
    np.testing.assert_allclose(liex.reference_error(gt[0], gt[0]), 0.0)


# ---------------------------------------------------------------- real data


@pytest.fixture(scope="module")
def liex_root() -> Path:
    return shared_file("liex/fish/S6.txt").parents[1]


@pytest.mark.parametrize("species", ["fish", "mouse"])
def test_zero_velocity_reproduces_readme_numbers(species: str, liex_root: Path, record_property) -> None:
    features, positions = liex.test_windows(liex_root, species)
    split = liex.SPLITS[species]
    err = liex.reference_error(zero_velocity(features, split.n_in), features[:, split.n_in :])
    got = [round(float(v), 2) for v in err[list(liex.HORIZON_FRAMES)]]
    record_property(f"zero_velocity_{species}", got)
    print(f"zero-velocity {species}: {got}")
    assert got == list(README_ZERO_VELOCITY[species])


@pytest.mark.parametrize("species, n_joints, n_frames", [("fish", 21, 150), ("mouse", 5, 125)])
def test_test_windows_layout(species: str, n_joints: int, n_frames: int, liex_root: Path) -> None:
    features, positions = liex.test_windows(liex_root, species)
    assert features.shape == (8, n_frames, 3 * (n_joints - 1))
    assert positions.shape == (8, n_frames, n_joints, 3)
    track = liex.load_track(liex.track_path(liex_root, species, liex.SPLITS[species].test), species)
    for k, start in enumerate(liex.SPLITS[species].starts):  # 1-based starts in the preprocessed track
        np.testing.assert_array_equal(positions[k], track[start - 1 : start - 1 + n_frames])
    np.testing.assert_array_equal(positions[..., 0, :], 0.0)
    np.testing.assert_allclose(features, _reference_features(positions), atol=1e-9)


@pytest.mark.parametrize("species, stride", [("fish", 10), ("mouse", 5)])
def test_strided_test_windows_cover_the_test_subject(species: str, stride: int, liex_root: Path) -> None:
    features, positions = liex.test_windows(liex_root, species, stride)
    track = liex.load_track(liex.track_path(liex_root, species, liex.SPLITS[species].test), species)
    length = liex.SPLITS[species].window_length
    assert len(positions) == (len(track) - length) // stride + 1
    np.testing.assert_array_equal(positions[7], track[7 * stride : 7 * stride + length])
    np.testing.assert_array_equal(positions[-1, -1], track[(len(positions) - 1) * stride + length - 1])
    np.testing.assert_allclose(features, _reference_features(positions), atol=1e-9)


def test_fish_preprocessing_on_real_data(liex_root: Path) -> None:
    raw = liex.read_raw(liex.track_path(liex_root, "fish", "S6"), "fish")
    track = liex.load_track(liex.track_path(liex_root, "fish", "S6"), "fish")
    assert raw.shape == (2000, 21, 3) and track.shape == (1997, 21, 3)
    expect = raw[1:4].mean(0)
    np.testing.assert_allclose(track[0], expect - expect[0], rtol=1e-12, atol=1e-9)


@pytest.mark.parametrize("species", ["fish", "mouse"])
def test_real_features_round_trip(species: str, liex_root: Path) -> None:
    features, positions = liex.test_windows(liex_root, species)
    exact = liex.features_to_positions(features, liex.chain_bone_lengths(positions))
    np.testing.assert_allclose(exact, positions, atol=1e-9)
    # fixed lengths (the median over the windows): directions exact, positions approximately
    med = np.median(liex.chain_bone_lengths(positions).reshape(-1, positions.shape[2] - 1), axis=0)
    approx = liex.features_to_positions(features, med)
    err = np.linalg.norm(approx - positions, axis=-1)
    assert np.median(err) < 0.03 * med.sum()
    ref = liex.reference_bone_lengths(liex_root, species)
    np.testing.assert_array_equal(ref, np.round(ref, 2))
    assert ref.shape == (positions.shape[2] - 1,)


def test_train_tracks(liex_root: Path) -> None:
    fish = liex.train_tracks(liex_root, "fish")
    assert [len(x) for x in fish] == [1649, 348, 398, 298, 298]  # S1 S2 S3 S4 S7, 3 frames dropped
    assert all(x.shape[1] == 60 for x in fish)
    assert liex.missing_subjects(liex_root, "fish") == ["S5", "S8"]
    mouse = liex.train_tracks(liex_root, "mouse")
    assert [x.shape for x in mouse] == [(1967, 12), (2071, 12), (2580, 12)]
    split = liex.train_tracks(liex_root, "fish", split_jumps=2000.0)
    assert len(split) > len(fish)  # S3 (frame 300/301) and S7 (133/134) are cut apart, S1 at its glitches
    positions = liex.train_positions(liex_root, "mouse")
    assert [p.shape for p in positions] == [(1967, 5, 3), (2071, 5, 3), (2580, 5, 3)]
    np.testing.assert_allclose(liex.rotation_features(positions[0]), mouse[0])


def test_transport_features_round_trip_and_have_no_twist():
    from labpipe.protocols.liex import transport_features, transport_to_positions

    rng = np.random.default_rng(3)
    steps = rng.normal(size=(30, 4, 3))
    steps /= np.linalg.norm(steps, axis=-1, keepdims=True)
    lengths = np.array([12.0, 11.0, 13.0, 15.0])
    pos = np.concatenate([np.zeros((30, 1, 3)), np.cumsum(steps * lengths[:, None], axis=1)], axis=1)
    f = transport_features(pos)
    assert f.shape == (30, 8)
    np.testing.assert_allclose(transport_to_positions(f, lengths), pos, atol=1e-9)
