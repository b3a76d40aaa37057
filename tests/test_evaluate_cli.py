"""`labpipe evaluate` with the zero-velocity model reproduces the paper's zero-velocity rows.

This pins the whole protocol as a user runs it (experiment file -> data ->
SRNN windows -> Euler metric -> table), not only the library functions.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from click.testing import CliRunner

from conftest import shared_file
from labpipe.cli.main import main

PAPER_ZERO_VELOCITY = {
    "greeting": [0.54, 0.89, 1.30, 1.49, 1.79, 1.74, 1.77, 1.80],
    "posing": [0.28, 0.57, 1.13, 1.37, 1.81, 2.14, 2.23, 2.78],
    "walkingdog": [0.60, 0.98, 1.36, 1.50, 1.74, 1.80, 1.87, 1.96],
    "walking": [0.39, 0.68, 0.99, 1.15],
}
FRAMES = [1, 3, 7, 9, 13, 15, 17, 24]


def test_zero_velocity_rows_through_the_cli(tmp_path: Path):
    root = shared_file("h36m/S5/greeting_1.txt.gz").parents[1]
    exp = tmp_path / "h36m_zv.toml"
    exp.write_text(f"""
[experiment]
name = "h36m_zv"
[data]
protocol = "h36m"
root = "{root}"
actions = ["walking"]   # training actions only feed the normalisation statistics
test_actions = ["greeting", "posing", "walkingdog", "walking"]
[windows]
input = 50
test_output = 100
[model]
kind = "zero_velocity"
""")
    out = tmp_path / "zv.json"
    r = CliRunner().invoke(main, ["evaluate", str(exp), "--model", "zero_velocity", "--json", str(out)], catch_exceptions=False)
    assert r.exit_code == 0, r.output
    assert "| greeting | 0.54 | 0.89 | 1.30 |" in r.output
    results = json.loads(out.read_text())["results"]
    for action, row in PAPER_ZERO_VELOCITY.items():
        ours = np.round([results[action]["euler"][k] for k in FRAMES[: len(row)]], 2)
        np.testing.assert_array_equal(ours, row, err_msg=action)


def test_h36m_linearized_loss_is_the_error_in_radians(tmp_path: Path):
    """On Human3.6M the ``linearized`` loss weights each body dim by its variance: z-scored errors become radians."""
    import torch

    from labpipe.datasets import build_data
    from labpipe.experiment import load_experiment
    from labpipe.protocols import h36m as P
    from labpipe.train import _loss

    root = shared_file("h36m/S5/greeting_1.txt.gz").parents[1]
    exp = tmp_path / "h36m_lin.toml"
    exp.write_text(f"""
[experiment]
name = "h36m_lin"
[data]
protocol = "h36m"
root = "{root}"
actions = ["walking"]
test_actions = ["walking"]
[model]
kind = "hmr"
[training]
loss = "linearized"
""")
    data = build_data(load_experiment(exp))
    stats = P.NormStats.from_dict(data.features["norm"])
    w = data.loss_weights
    body = stats.dims_to_use >= 6
    assert w.shape == (data.input_size,)
    np.testing.assert_array_equal(w[~body], 1.0)  # the root's dims stay z-scored
    assert abs(float(w[body].mean()) - 1.0) < 1e-5
    # an error of 0.1 rad on every body dim costs the same in the loss, whatever the dim's spread
    std = stats.std[stats.dims_to_use]
    err = np.where(body, 0.1 / std, 0.0).astype(np.float32)  # z-scored
    target = torch.zeros(1, 1, data.input_size)
    per_dim = [float(_loss("linearized", torch.from_numpy(np.where(np.arange(len(err)) == d, err, 0))[None, None],
                           target, torch.from_numpy(w))) for d in np.flatnonzero(body)]
    np.testing.assert_allclose(per_dim, per_dim[0], rtol=1e-4)


def test_horizon_weighting_of_a_model_space_loss():
    """Per-frame weights of the l2 and linearized losses: 1 / zero-velocity's loss at each predicted frame."""
    import torch

    from labpipe.datasets import ForecastData
    from labpipe.train import _loss, zero_velocity_frame_weights

    rng = np.random.default_rng(3)
    seqs = [np.cumsum(rng.normal(size=(400, 4)), axis=0).astype(np.float32) for _ in range(3)]  # random walks
    data = ForecastData(input_size=4, fps=25.0, train=seqs, validation=[], test={}, evaluate=None, features={},
                        skeleton_toml="")
    dim_w = torch.tensor([1.0, 2.0, 0.5, 0.5])
    for loss in ("l2", "linearized"):
        w = zero_velocity_frame_weights(data, 20, 8, seed=1, loss=loss, dim_weights=dim_w, count=512)
        assert w.shape == (8,) and abs(float(w.mean()) - 1) < 1e-5
        assert np.all(np.diff(w.numpy()) < 0)  # a random walk's squared error grows with the horizon
        # a unit random walk's squared error after h + 1 steps is h + 1 per dim: the weights go as 1 / (h + 1)
        np.testing.assert_allclose(w[0] / w, np.arange(1, 9), rtol=0.15)
