"""Training losses: the weights that make each protocol's loss measure what its benchmark measures."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from test_evaluate_cli import h36m_experiment

from labpipe.datasets import ForecastData, build_data
from labpipe.experiment import load_experiment
from labpipe.protocols import h36m as P
from labpipe.train import _loss, zero_velocity_frame_weights


def test_h36m_linearized_loss_is_the_error_in_radians(tmp_path: Path):
    """On Human3.6M the ``linearized`` loss weights each body dim by its variance: z-scored errors become radians."""
    exp = h36m_experiment(tmp_path, ["walking"], """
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
