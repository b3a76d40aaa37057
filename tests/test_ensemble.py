"""Ensemble bundles: the mean of the members' forecasts, saved and loaded like any bundle, refused when members differ."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from cli.main import main
from labpipe.bundle import Bundle, load_bundle, save_bundle
from labpipe.ensemble import ensemble_bundle, write_ensemble
from labpipe.errors import InputError, LabpipeError
from labpipe.io import read
from labpipe.kinematics import bone_lengths
from labpipe.models import Ensemble, build_model
from labpipe.predict import predict_session
from labpipe.skeleton import load_skeleton

MOUSE = load_skeleton("liex-mouse")


def member(seed: int, kind: str = "hmr", **overrides) -> Bundle:
    """An untrained but randomly initialised forecaster of the Lie-X mouse features (12 numbers per frame)."""
    torch.manual_seed(seed)
    params = {"hidden_size": 16} if kind == "hmr" else {}
    model = build_model(kind, input_size=12, **params)
    for p in model.parameters():  # the decoders start at zero-velocity; perturb so members forecast differently
        p.data += 0.05 * torch.randn_like(p)
    fields = dict(
        kind=kind,
        model_config=dict(model.config),
        features={"kind": "liex_lie", "species": "mouse"},
        skeleton_toml=MOUSE.to_toml(),
        experiment={"experiment": {"name": f"m{seed}", "seed": seed}, "windows": {"input": 50}},
        fps=25.0,
        state_dict=model.state_dict(),
    )
    return Bundle(**(fields | overrides))


def test_forecast_is_the_mean_of_the_members():
    a, b, c = member(1), member(2), member(3, kind="res_gru")
    ens = ensemble_bundle([a, b, c], ["a", "b", "c"]).build()
    x = torch.randn(4, 50, 12)
    with torch.no_grad():
        each = [m.build()(x, 7) for m in (a, b, c)]
        got = ens(x, 7)
    assert got.shape == (4, 7, 12)
    torch.testing.assert_close(got, (each[0] + each[1] + each[2]) / 3)
    assert not torch.allclose(each[0], each[1])  # the test means something only if the members differ


def test_saved_ensemble_loads_and_predicts_a_session(tmp_path: Path, rng):
    for k in (1, 2):
        save_bundle(member(k), tmp_path / f"m{k}")
    out = write_ensemble([tmp_path / "m1", tmp_path / "m2"], tmp_path / "ens")
    bundle = load_bundle(out)
    assert bundle.kind == "ensemble" and [m["seed"] for m in bundle.experiment["ensemble"]] == [1, 2]
    assert isinstance(bundle.build(), Ensemble)
    # a session of the mouse skeleton: a 5-joint chain with bones of 10 units wandering in 3D
    n = 80
    steps = rng.normal(size=(n, 4, 3)).cumsum(0) * 0.05 + np.array([1.0, 0.0, 0.0])
    steps /= np.linalg.norm(steps, axis=-1, keepdims=True)
    joints = np.concatenate([np.zeros((n, 1, 3)), 10 * steps.cumsum(1)], 1) + np.array([0, 0, -800.0])
    (tmp_path / "s.txt").write_text("".join(" ".join(f"{v:.4f}" for v in r) + " \n" for r in joints.reshape(n, -1)))
    session = read(tmp_path / "s.txt")
    pred = predict_session(bundle, session, horizon_ms=200)
    assert pred.positions.shape[0] == n - 49 and np.isfinite(pred.positions).all()
    # averaging rotation vectors still gives poses of the skeleton: every bone keeps the observed length
    lengths = bone_lengths(pred.positions[:, :, 0], MOUSE.parents)
    np.testing.assert_allclose(lengths[..., 1:], 10.0, rtol=1e-4)


def test_cli_writes_the_ensemble_and_refuses_to_overwrite(tmp_path: Path):
    for k in (1, 2):
        save_bundle(member(k), tmp_path / f"m{k}")
    runner = CliRunner()
    args = ["ensemble", str(tmp_path / "m1"), str(tmp_path / "m2"), "-o", str(tmp_path / "ens")]
    r = runner.invoke(main, args)
    assert r.exit_code == 0, r.output
    assert "ensemble of 2 bundles" in r.output
    before = (tmp_path / "ens" / "model.json").read_bytes()
    r = runner.invoke(main, args)
    assert r.exit_code == 1 and "--overwrite" in r.output
    assert (tmp_path / "ens" / "model.json").read_bytes() == before
    assert runner.invoke(main, [*args, "--overwrite"]).exit_code == 0
    info = runner.invoke(main, ["info", str(tmp_path / "ens")])
    assert info.exit_code == 0 and "ensemble of 2" in info.output
    assert f"from {tmp_path / 'm2'} (seed 2)" in info.output


@pytest.mark.parametrize(
    "change, needle",
    [
        ({"features": {"kind": "liex_canonical", "species": "mouse"}}, "features differs"),
        ({"skeleton_toml": load_skeleton("liex-fish").to_toml()}, "skeleton differs"),
        ({"fps": 30.0}, "frame rate differs"),
        ({"experiment": {"windows": {"input": 40}}}, "observed window"),
    ],
)
def test_members_of_another_problem_are_refused(change: dict, needle: str):
    with pytest.raises(InputError, match=needle) as info:
        ensemble_bundle([member(1), member(2, **change)], ["runs/a", "runs/b"])
    assert "runs/b" in str(info.value)


def test_degenerate_ensembles_are_refused(tmp_path: Path):
    with pytest.raises(LabpipeError, match="at least 2"):
        ensemble_bundle([member(1)], ["a"])
    nested = ensemble_bundle([member(1), member(2)], ["a", "b"])
    with pytest.raises(InputError, match="ensemble already"):
        ensemble_bundle([nested, member(3)], ["e", "c"])
    save_bundle(member(1), tmp_path / "m1")
    save_bundle(member(2), tmp_path / "m2")
    with pytest.raises(LabpipeError, match="twice"):
        write_ensemble([tmp_path / "m1", tmp_path / "m1"], tmp_path / "e")
    before = (tmp_path / "m1" / "weights.pt").read_bytes()
    with pytest.raises(InputError, match="one of the members"):
        write_ensemble([tmp_path / "m1", tmp_path / "m2"], tmp_path / "m1", overwrite=True)
    assert (tmp_path / "m1" / "weights.pt").read_bytes() == before
    with pytest.raises(ValueError, match="at least 2"):
        Ensemble(12, members=[{"kind": "zero_velocity", "config": {"input_size": 12}}])
    with pytest.raises(ValueError, match="input_size"):
        Ensemble(12, members=[{"kind": "zero_velocity", "config": {"input_size": 12}},
                              {"kind": "zero_velocity", "config": {"input_size": 6}}])


def test_members_weights_must_fit_their_architecture():
    bad = member(2)
    bad.state_dict = {k: v[..., :1] if v.dim() > 1 else v for k, v in bad.state_dict.items()}
    with pytest.raises(RuntimeError):
        ensemble_bundle([member(1), bad], ["a", "b"])
