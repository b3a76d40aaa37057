"""Training harness on a small synthetic Lie-X-style dataset: determinism, resume, bundle, predict."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from labpipe.bundle import load_bundle
from labpipe.experiment import load_experiment
from labpipe.io import read
from labpipe.predict import predict_session
from labpipe.prediction import write_prediction
from labpipe.runner import run_experiment
from labpipe.evaluate import evaluate_model
from labpipe.models import build_model

FRAMES = {"S1": 400, "S2": 1200, "S3": 300, "S4": 300}


def synthetic_mouse(n: int, seed: int) -> np.ndarray:
    """A 5-joint chain that swims along a wavy path, bones of 12 units, in the Lie-X text layout."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) / 25.0
    phase = rng.uniform(0, 2 * np.pi)
    root = np.stack([40 * np.cos(0.3 * t + phase), 40 * np.sin(0.3 * t + phase), -850 + 2 * np.sin(t)], -1)
    joints = [root]
    for k in range(1, 5):
        a = 0.3 * t + phase + np.pi / 2 + 0.4 * np.sin(2 * t + k)
        step = np.stack([np.cos(a), np.sin(a), 0.1 * np.sin(t + k)], -1)
        step /= np.linalg.norm(step, axis=-1, keepdims=True)
        joints.append(joints[-1] + 12 * step)
    return np.stack(joints, 1) + rng.normal(scale=0.05, size=(n, 5, 3))


@pytest.fixture(scope="module")
def data_root(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("liex")
    (root / "mouse").mkdir()
    for k, (name, n) in enumerate(FRAMES.items()):
        x = synthetic_mouse(n, k).reshape(n, -1)
        (root / "mouse" / f"{name}.txt").write_text("".join(" ".join(f"{v:.3f}" for v in r) + " \n" for r in x))
    return root


def experiment(tmp_path: Path, root: Path, epochs: int = 2, kind: str = "hmr", training: str = "",
               data: str = "") -> Path:
    p = tmp_path / f"exp_{kind}_{epochs}.toml"
    p.write_text(f"""
[experiment]
name = "tiny"
seed = 7
device = "cpu"
[data]
protocol = "liex"
species = "mouse"
root = "{root}"
validation_fraction = 0.3
{data}
[windows]
input = 50
output = 5
test_output = 25
[model]
kind = "{kind}"
{"hidden_size = 16" if kind == "hmr" else ""}
[training]
batch_size = 4
iterations_per_epoch = 6
validation_windows = 8
max_epochs = {epochs}
{training}
""")
    return p


def test_same_seed_same_metrics(tmp_path: Path, data_root: Path):
    exp = load_experiment(experiment(tmp_path, data_root))
    a = run_experiment(exp, tmp_path / "a")
    b = run_experiment(exp, tmp_path / "b")
    assert a.results == b.results
    for k in a.training.best_state:
        assert torch.equal(a.training.best_state[k], b.training.best_state[k])
    assert len(a.training.curve) == 2 and a.training.curve[0]["validation"] > 0


def test_resume_gives_the_uninterrupted_result(tmp_path: Path, data_root: Path):
    straight = run_experiment(load_experiment(experiment(tmp_path, data_root, epochs=3)), tmp_path / "s")
    run_experiment(load_experiment(experiment(tmp_path, data_root, epochs=1)), tmp_path / "r")
    resumed = run_experiment(load_experiment(experiment(tmp_path, data_root, epochs=3)), tmp_path / "r", resume=True)
    assert [c["epoch"] for c in resumed.training.curve] == [0, 1, 2]
    assert resumed.results == straight.results


def test_lr_decay_follows_the_epoch_also_on_resume(tmp_path: Path, data_root: Path):
    decay = "lr_decay = 0.5"
    straight = run_experiment(load_experiment(experiment(tmp_path, data_root, 3, training=decay)), tmp_path / "s")
    state = torch.load(tmp_path / "s" / "checkpoint.pt", weights_only=True)
    assert state["optimizer"]["param_groups"][0]["lr"] == pytest.approx(1e-3 * 0.5**2)  # epoch 2's rate
    run_experiment(load_experiment(experiment(tmp_path, data_root, 1, training=decay)), tmp_path / "r")
    resumed = run_experiment(load_experiment(experiment(tmp_path, data_root, 3, training=decay)), tmp_path / "r",
                             resume=True)
    assert resumed.results == straight.results
    plain = run_experiment(load_experiment(experiment(tmp_path, data_root, 3)), tmp_path / "p")
    assert plain.results != straight.results


def test_horizon_weighted_linearized_loss_trains(tmp_path: Path, data_root: Path):
    weighted = 'loss = "linearized"\nhorizon_weighting = "zero_velocity"'
    run = run_experiment(load_experiment(experiment(tmp_path, data_root, 2, training=weighted)), tmp_path / "w")
    vals = [c["validation"] for c in run.training.curve]
    assert len(vals) == 2 and all(np.isfinite(v) and v > 0 for v in vals)


def test_bundle_predicts_a_session(tmp_path: Path, data_root: Path):
    run = run_experiment(load_experiment(experiment(tmp_path, data_root)), tmp_path / "m")
    bundle = load_bundle(run.bundle_path)
    assert bundle.kind == "hmr" and bundle.metrics["test"]["mouse"]["mpjpe"]["80"] > 0
    session = read(data_root / "mouse" / "S2.txt")
    pred = predict_session(bundle, session, horizon_ms=200)
    assert pred.positions.shape == (1200 - 49, 5, 1, 5, 3) and np.isfinite(pred.positions).all()
    # a forecast starts near the last observed pose
    first = np.linalg.norm(pred.positions[:-1, 0, 0] - session.keypoints[pred.frame_index[:-1] + 1, 0], axis=-1).mean()
    assert first < 12.0
    out = write_prediction(pred, tmp_path / "p.h5", str(run.bundle_path), "S2.txt")
    assert out.exists()


def test_test_stride_cuts_windows_all_along_the_test_subject(tmp_path: Path, data_root: Path):
    from labpipe.datasets import build_data
    from labpipe.errors import InputError
    from labpipe.protocols import liex as P

    reference = build_data(load_experiment(experiment(tmp_path, data_root)))
    dense = build_data(load_experiment(experiment(tmp_path, data_root, data="test_stride = 100")))
    track = P.load_track(data_root / "mouse" / "S2.txt", "mouse")
    length = P.SPLITS["mouse"].window_length
    assert len(reference.test["mouse"]) == 8
    assert len(dense.test["mouse"]) == (len(track) - length) // 100 + 1
    # window k starts at preprocessed frame 100 k: 50 observed + 25 test frames of the track there (lie features)
    np.testing.assert_allclose(dense.test["mouse"][3], P.rotation_features(track[300 : 300 + 75]), atol=1e-6)
    zv = build_model("zero_velocity", input_size=dense.input_size)
    errors = evaluate_model(zv, dense, 50, 25)["mouse"]["mpjpe"]
    assert len(errors) == 25 and np.isfinite(errors).all()
    for bad in ("0", "2.5", '"5"'):
        with pytest.raises(InputError, match="test_stride"):
            build_data(load_experiment(experiment(tmp_path, data_root, data=f"test_stride = {bad}")))


def test_non_learned_baselines_skip_training(tmp_path: Path, data_root: Path):
    run = run_experiment(load_experiment(experiment(tmp_path, data_root, kind="zero_velocity")), tmp_path / "z")
    assert run.training.curve == [] and "mouse" in run.results
