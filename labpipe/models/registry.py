"""The forecaster interface and the registry that builds forecasters by name.

Every motion forecaster in :mod:`labpipe.models` is a :class:`Forecaster`:
a :class:`torch.nn.Module` that reads a window of observed frames and
returns the frames that follow it.

Shapes and conventions
----------------------
``observed`` is ``(B, T_in, D)``: ``B`` windows, ``T_in`` observed frames,
``D`` numbers per frame in *model space* (normalised exp-maps, rotation
vectors of a kinematic chain, or joint coordinates; the models do not care
which). ``forward(observed, horizon)`` returns ``(B, horizon, D)``, the
``horizon`` frames after frame ``T_in - 1``.

The learned sequence-to-sequence models follow the HMR reference wiring:
the encoder reads frames ``0 .. T_in - 2``, the decoder's first input is the
last observed frame ``T_in - 1``, and every later decoder step reads the
model's own previous prediction (no teacher forcing, in training and at test
time alike), so ``forward`` is the same computation in both modes except for
dropout.

Rebuilding a model
------------------
Each instance carries ``config``: a JSON-serialisable dict of plain ints,
floats, strings and bools (an ensemble's ``members``: a list of such
``{"kind", "config"}`` dicts), ``input_size`` included, such that
``build_model(model.kind, **model.config)`` constructs the same architecture
(the same ``state_dict`` keys and shapes); the weights are then restored
with ``load_state_dict``.
"""

from __future__ import annotations

from typing import Any, ClassVar

import torch
from torch import nn

__all__ = ["Forecaster", "MODEL_KINDS", "BUNDLE_KINDS", "build_model", "model_class"]

#: The kinds an experiment trains ([model] kind), in the order the paper's tables use; :func:`build_model` takes these and "ensemble".
MODEL_KINDS: tuple[str, ...] = (
    "hmr",
    "zero_velocity",
    "constant_velocity",
    "kalman",
    "res_gru",
    "lstm3lr",
    "erd",
    "xyz_lstm",
)

#: What a bundle may hold: an experiment's kind, or an ``ensemble`` of trained bundles
#: (:mod:`labpipe.models.ensemble`, made by ``labpipe ensemble``, never by an experiment).
BUNDLE_KINDS: tuple[str, ...] = (*MODEL_KINDS, "ensemble")


class Forecaster(nn.Module):
    """Base class of every forecaster: observed frames in, future frames out.

    Attributes
    ----------
    kind : str
        Class attribute: the registry name (one of :data:`MODEL_KINDS`).
    trainable : bool
        Class attribute: ``False`` for the non-learned baselines, which have
        no parameters (and need no optimiser or checkpoint).
    min_observed : int
        Class attribute: the fewest observed frames ``T_in`` the model
        accepts.
    config : dict
        JSON-serialisable keyword arguments, ``input_size`` included, that
        rebuild the architecture through :func:`build_model`.
    input_size : int
        ``D``, the number of values per frame.
    """

    kind: ClassVar[str] = ""
    trainable: ClassVar[bool] = True
    min_observed: ClassVar[int] = 2

    def __init__(self, input_size: int) -> None:
        super().__init__()
        input_size = int(input_size)
        if input_size < 1:
            raise ValueError(f"input_size must be >= 1, got {input_size}")
        self.input_size = input_size
        self.config: dict[str, Any] = {"input_size": input_size}

    def forward(self, observed: torch.Tensor, horizon: int) -> torch.Tensor:  # pragma: no cover
        """Predict ``horizon`` frames after ``observed``.

        Parameters
        ----------
        observed : Tensor
            ``(B, T_in, D)`` observed frames in model space.
        horizon : int
            Number of future frames to predict (>= 0).

        Returns
        -------
        Tensor
            ``(B, horizon, D)``: predicted frames ``T_in .. T_in + horizon - 1``.
        """
        raise NotImplementedError

    def _check_input(self, observed: torch.Tensor, horizon: int) -> int:
        """Validate ``observed`` and ``horizon``; return ``horizon`` as an int."""
        if observed.dim() != 3:
            raise ValueError(f"observed must be (B, T_in, D), got shape {tuple(observed.shape)}")
        if observed.shape[-1] != self.input_size:
            raise ValueError(
                f"{self.kind}: observed has D={observed.shape[-1]} values per frame, "
                f"the model was built for input_size={self.input_size}"
            )
        if observed.shape[1] < self.min_observed:
            raise ValueError(
                f"{self.kind}: needs at least {self.min_observed} observed frames, "
                f"got T_in={observed.shape[1]}"
            )
        if not observed.is_floating_point():
            raise TypeError(f"observed must be a floating-point tensor, got {observed.dtype}")
        horizon = int(horizon)
        if horizon < 0:
            raise ValueError(f"horizon must be >= 0, got {horizon}")
        return horizon

    def extra_repr(self) -> str:
        return ", ".join(f"{k}={v!r}" for k, v in self.config.items())


def _classes() -> dict[str, type[Forecaster]]:
    # Imported here, not at module top, because the model modules import
    # Forecaster from this one.
    from labpipe.models import baselines, ensemble, hmr

    table: dict[str, type[Forecaster]] = {
        cls.kind: cls
        for cls in (
            hmr.HMR,
            baselines.ZeroVelocity,
            baselines.ConstantVelocity,
            baselines.KalmanCA,
            baselines.ResGRU,
            baselines.LSTM3LR,
            baselines.ERD,
            baselines.XYZLSTM,
            ensemble.Ensemble,
        )
    }
    assert tuple(table) == BUNDLE_KINDS, (tuple(table), BUNDLE_KINDS)
    return table


def model_class(kind: str) -> type[Forecaster]:
    """The :class:`Forecaster` subclass registered under ``kind``.

    Raises
    ------
    ValueError
        If ``kind`` is not one of :data:`BUNDLE_KINDS`.
    """
    table = _classes()
    if kind not in table:
        raise ValueError(f"unknown model kind {kind!r}; choose one of {', '.join(BUNDLE_KINDS)}")
    return table[kind]


def build_model(kind: str, input_size: int, **params: Any) -> Forecaster:
    """Build a forecaster by name.

    Parameters
    ----------
    kind : str
        One of :data:`BUNDLE_KINDS` (``ensemble`` takes ``members``).
    input_size : int
        ``D``, values per frame in model space (12 for the mouse chain, 60
        for the fish, 54 for normalised H3.6M exp-maps, ...).
    **params
        Architecture keyword arguments of that kind's class (hidden sizes,
        layers, dropout, noise levels, ...); omitted ones take the
        paper/reference defaults. ``build_model(kind, **model.config)``
        rebuilds ``model``'s architecture.

    Returns
    -------
    Forecaster
        A freshly initialised model (seed with ``torch.manual_seed`` first
        for reproducible weights).

    Raises
    ------
    ValueError
        Unknown ``kind``, or a parameter out of range.
    TypeError
        A parameter that ``kind`` does not take.
    """
    cls = model_class(kind)
    try:
        return cls(input_size=input_size, **params)
    except TypeError as exc:
        raise TypeError(f"build_model({kind!r}): {exc}") from exc
