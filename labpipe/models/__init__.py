"""Motion forecasters: HMR and the baselines of the paper's tables.

Every model is a :class:`Forecaster` (a ``torch.nn.Module``) with
``forward(observed, horizon)`` mapping ``(B, T_in, D)`` observed frames in
model space to the ``(B, horizon, D)`` frames that follow, a
JSON-serialisable ``config`` that rebuilds it through :func:`build_model`,
and a ``trainable`` flag (False for the non-learned baselines).

>>> import torch
>>> from labpipe.models import build_model
>>> model = build_model("hmr", input_size=12).eval()
>>> model(torch.zeros(1, 50, 12), horizon=10).shape
torch.Size([1, 10, 12])

Kinds (:data:`MODEL_KINDS`): ``hmr`` (:class:`HMR`), ``zero_velocity``,
``constant_velocity``, ``kalman`` (constant-acceleration Kalman filter),
``res_gru``, ``lstm3lr``, ``erd`` and ``xyz_lstm``; see
:mod:`labpipe.models.hmr` and :mod:`labpipe.models.baselines`. A bundle may
also hold an ``ensemble`` of trained forecasters (:class:`Ensemble`, the mean
of their forecasts; :data:`BUNDLE_KINDS`).
"""

from labpipe.models.registry import BUNDLE_KINDS, MODEL_KINDS, Forecaster, build_model, model_class
from labpipe.models.hmr import HMR, neighbour_sums
from labpipe.models.ensemble import Ensemble
from labpipe.models.baselines import (
    ERD,
    LSTM3LR,
    XYZLSTM,
    ConstantVelocity,
    KalmanCA,
    ResGRU,
    ZeroVelocity,
    kalman_ca_weights,
)

__all__ = [
    "MODEL_KINDS",
    "BUNDLE_KINDS",
    "Ensemble",
    "Forecaster",
    "build_model",
    "model_class",
    "HMR",
    "neighbour_sums",
    "ZeroVelocity",
    "ConstantVelocity",
    "KalmanCA",
    "kalman_ca_weights",
    "ResGRU",
    "LSTM3LR",
    "ERD",
    "XYZLSTM",
]
