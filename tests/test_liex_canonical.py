"""Heading-canonical Lie-X features: round trip, invariances, torch decoder, training and prediction with them."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from labpipe.protocols import liex


def _turning_chain(rng: np.random.Generator, n: int = 80, joints: int = 6) -> np.ndarray:
    """A chain whose head turns through several full circles (so the world yaw wraps), bones 8-14 units."""
    t = np.arange(n)
    yaw = 0.25 * t + 0.3 * np.sin(0.5 * t)
    pitch = 0.2 * np.sin(0.1 * t)
    lengths = rng.uniform(8, 14, size=joints - 1)
    d = [np.stack([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), np.sin(pitch)], -1)]
    for k in range(1, joints - 1):
        a = yaw + 0.3 * np.sin(0.4 * t + k)
        e = 0.1 * np.cos(0.3 * t + k)
        d.append(np.stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)], -1))
    bones = np.stack(d, 1) * lengths[:, None]
    return np.concatenate([np.zeros((n, 1, 3)), np.cumsum(bones, axis=1)], axis=1)


def test_round_trip_through_many_turns(rng):
    pos = _turning_chain(rng)
    f = liex.canonical_features(pos, reference=49)
    assert f.shape == (80, 10) and abs(f[49, 0]) < 1e-12
    assert np.abs(np.diff(f[:, 0])).max() < 0.6  # unwrapped: no 2 pi jumps although the world yaw wraps
    heading = liex.heading_pitch(pos[49])[0]
    back = liex.canonical_to_positions(f, liex.chain_bone_lengths(pos), heading)
    np.testing.assert_allclose(back, pos, atol=1e-9)


def test_per_frame_part_needs_only_its_frame(rng):
    pos = _turning_chain(rng)
    whole = liex.canonical_frame_features(pos)
    one = liex.canonical_frame_features(pos[17])
    np.testing.assert_allclose(one, whole[17], atol=1e-12)
    # window-relative = per-frame features, yaw unwrapped and minus the reference frame's yaw
    win = liex.canonical_features(pos[10:60], reference=-1)
    manual = whole[10:60].copy()
    manual[:, 0] = np.unwrap(manual[:, 0]) - np.unwrap(manual[:, 0])[-1]
    np.testing.assert_allclose(win, manual, atol=1e-12)


def test_invariant_to_yaw_and_mirrored_by_signs(rng):
    pos = _turning_chain(rng)
    f = liex.canonical_features(pos, reference=-1)
    a = 2.1
    rz = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    np.testing.assert_allclose(liex.canonical_features(pos @ rz.T, reference=-1), f, atol=1e-9)
    mirrored = liex.canonical_features(pos * np.array([1.0, -1.0, 1.0]), reference=-1)
    np.testing.assert_allclose(mirrored, f * liex.canonical_mirror_signs(pos.shape[1]), atol=1e-9)


def test_torch_decoder_matches_numpy_and_has_gradients(rng):
    pos = _turning_chain(rng)
    f = liex.canonical_features(pos, reference=-1)
    lengths = np.median(liex.chain_bone_lengths(pos), axis=0)
    want = liex.canonical_to_positions(f, lengths)
    ft = torch.tensor(f, requires_grad=True)
    got = liex.canonical_to_positions_torch(ft, torch.tensor(lengths))
    np.testing.assert_allclose(got.detach().numpy(), want, atol=1e-9)
    got.sum().backward()
    assert torch.isfinite(ft.grad).all() and ft.grad.abs().sum() > 0


def test_zero_initialised_hmr_is_zero_velocity():
    from labpipe.models import build_model

    m = build_model("hmr", input_size=8, hidden_size=16, output_init="zero").eval()
    x = torch.randn(3, 20, 8)
    with torch.no_grad():
        y = m(x, 7)
    torch.testing.assert_close(y, x[:, -1:].expand(-1, 7, -1))


def _canonical_experiment(tmp_path: Path, root: Path) -> Path:
    p = tmp_path / "canonical.toml"
    p.write_text(f"""
[experiment]
name = "tiny_canonical"
seed = 3
device = "cpu"
[data]
protocol = "liex"
species = "mouse"
root = "{root}"
features = "canonical"
validation_fraction = 0.3
validation_block = 60
[windows]
input = 50
output = 5
test_output = 25
[model]
kind = "hmr"
hidden_size = 16
output_init = "zero"
[training]
loss = "position"
augment_mirror = true
batch_size = 4
iterations_per_epoch = 5
validation_windows = 8
max_epochs = 2
""")
    return p


def test_train_evaluate_predict_with_canonical_features(tmp_path: Path):
    from test_train import FRAMES, synthetic_mouse

    from labpipe.bundle import load_bundle
    from labpipe.datasets import build_data
    from labpipe.evaluate import evaluate_model
    from labpipe.experiment import load_experiment
    from labpipe.io import read
    from labpipe.models import build_model
    from labpipe.predict import predict_session
    from labpipe.runner import run_experiment

    root = tmp_path / "liex"
    (root / "mouse").mkdir(parents=True)
    for k, (name, n) in enumerate(FRAMES.items()):
        x = synthetic_mouse(n, k).reshape(n, -1)
        (root / "mouse" / f"{name}.txt").write_text("".join(" ".join(f"{v:.3f}" for v in r) + " \n" for r in x))
    exp = load_experiment(_canonical_experiment(tmp_path, root))
    data = build_data(exp)
    assert data.input_size == 8 and data.features["kind"] == "liex_canonical"
    # the yaw is relative to the last frame the encoder reads (frame t_in - 2), in test and training windows
    assert data.features["yaw_reference"] == -2
    assert np.abs(data.test["mouse"][:, 48, 0]).max() == 0.0 and np.abs(data.test["mouse"][:, 49, 0]).max() > 0.0
    drawn = data.window_transform(np.cumsum(np.ones((3, 60, 8), np.float32), axis=1), 50)
    np.testing.assert_array_equal(drawn[:, 48, 0], 0.0)
    # zero-velocity in canonical features is zero-velocity in positions: the lie-feature baseline's numbers
    lie = build_data(load_experiment(_canonical_experiment(tmp_path, root), {"data.features": "lie", "training.loss": "l2",
                                                                              "training.augment_mirror": False}))
    zv = lambda d: evaluate_model(build_model("zero_velocity", input_size=d.input_size), d, 50, 25)["mouse"]["mpjpe"]  # noqa: E731
    np.testing.assert_allclose(zv(data), zv(lie), rtol=1e-5)
    run = run_experiment(exp, tmp_path / "run", data=data)
    assert len(run.training.curve) == 2 and np.isfinite(run.training.curve[-1]["validation"])
    bundle = load_bundle(run.bundle_path)
    assert bundle.features["yaw_reference"] == -2
    session = read(root / "mouse" / "S2.txt")
    pred = predict_session(bundle, session, horizon_ms=200)
    assert pred.positions.shape == (1200 - 49, 5, 1, 5, 3) and np.isfinite(pred.positions).all()
    first = np.linalg.norm(pred.positions[:-1, 0, 0] - session.keypoints[pred.frame_index[:-1] + 1, 0], axis=-1).mean()
    assert first < 12.0  # a forecast starts near the last observed pose, in the session's own heading


def test_position_loss_needs_a_decoder():
    from labpipe.errors import LabpipeError
    from labpipe.train import _loss

    with pytest.raises(LabpipeError, match="position"):
        _loss("position", torch.zeros(1, 2, 3), torch.zeros(1, 2, 3))


def test_speed_augmentation_resamples_linearly():
    from labpipe.train import sample_windows_rescaled

    rng = np.random.default_rng(0)
    seq = np.arange(300, dtype=np.float32)[:, None] * np.ones((1, 2), np.float32)
    w = sample_windows_rescaled([seq], 40, 50, rng, (0.5, 2.0))
    steps = np.diff(w[..., 0], axis=1)
    assert w.shape == (50, 40, 2)
    np.testing.assert_allclose(steps, steps[:, :1].repeat(39, 1), atol=1e-3)  # one speed per window
    assert 0.5 - 1e-4 <= steps.min() and steps.max() <= 2.0 + 1e-4 and steps.min() < 0.8 and steps.max() > 1.3
    assert w.min() >= 0 and w.max() <= 299
    # sequences too short for a fast window keep speed 1
    short = sample_windows_rescaled([seq[:45]], 40, 5, rng, (3.0, 3.0))
    np.testing.assert_allclose(np.diff(short[..., 0], axis=1), 1.0)


def test_augment_speed_is_checked(tmp_path: Path):
    from labpipe.errors import InputError
    from labpipe.experiment import load_experiment

    p = _canonical_experiment(tmp_path, tmp_path)
    assert load_experiment(p, {"training.augment_speed": [0.5, 2]}).training.augment_speed == (0.5, 2)
    with pytest.raises(InputError, match="augment_speed"):
        load_experiment(p, {"training.augment_speed": [2.0, 0.5]})


def test_zero_velocity_frame_weights_favour_early_frames(tmp_path: Path):
    from test_train import FRAMES, synthetic_mouse

    from labpipe.datasets import build_data
    from labpipe.experiment import load_experiment
    from labpipe.train import zero_velocity_frame_weights

    root = tmp_path / "liex"
    (root / "mouse").mkdir(parents=True)
    for k, (name, n) in enumerate(FRAMES.items()):
        x = synthetic_mouse(n, k).reshape(n, -1)
        (root / "mouse" / f"{name}.txt").write_text("".join(" ".join(f"{v:.3f}" for v in r) + " \n" for r in x))
    data = build_data(load_experiment(_canonical_experiment(tmp_path, root)))
    w = zero_velocity_frame_weights(data, 50, 10, seed=1, count=64).numpy()
    assert w.shape == (10,) and abs(w.mean() - 1) < 1e-5 and np.all(np.diff(w) < 0)


def test_ema_weights_are_kept_and_resume_exactly(tmp_path: Path):
    from test_train import FRAMES, synthetic_mouse

    from labpipe.experiment import load_experiment
    from labpipe.runner import run_experiment

    root = tmp_path / "liex"
    (root / "mouse").mkdir(parents=True)
    for k, (name, n) in enumerate(FRAMES.items()):
        x = synthetic_mouse(n, k).reshape(n, -1)
        (root / "mouse" / f"{name}.txt").write_text("".join(" ".join(f"{v:.3f}" for v in r) + " \n" for r in x))
    p = _canonical_experiment(tmp_path, root)
    straight = run_experiment(load_experiment(p, {"training.ema": 0.9, "training.max_epochs": 3}), tmp_path / "s")
    run_experiment(load_experiment(p, {"training.ema": 0.9, "training.max_epochs": 1}), tmp_path / "r")
    resumed = run_experiment(load_experiment(p, {"training.ema": 0.9, "training.max_epochs": 3}), tmp_path / "r", resume=True)
    assert resumed.results == straight.results
    plain = run_experiment(load_experiment(p, {"training.max_epochs": 3}), tmp_path / "p")
    assert plain.results != straight.results  # the average, not the last step, was kept
