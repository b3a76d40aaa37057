"""An ensemble of trained forecasters: the members' predictions averaged frame by frame.

Why
---
Training an HMR on Human3.6M ends in a different local optimum for every
seed, and the test errors of seeds of one design differ by more than the
differences between designs (``docs/benchmarks.md``, "HMR: Human3.6M").
Averaging the forecasts of several seeds removes that part of the error
which is the seed's own: in model space the mean of K forecasts has at
most the mean of their squared errors (Jensen), and less wherever the
members disagree. In joint positions, after the non-linear forward
kinematics, there is no such guarantee: on the Lie-X fish validation
windows one four-seed ensemble scored worse than each of its members
(``docs/benchmarks.md``, "HMR: fish and mouse, seed spread"). Measure it.

What is averaged
----------------
The members' outputs ``(B, horizon, D)`` in *model space*, the arithmetic
mean over members at every frame and dimension. The features are rotation
vectors (exp-maps, normalised or not) or heading-canonical angles, so the
mean is again a pose of the same skeleton: forward kinematics puts every
bone at its own length whatever rotations it is given, and the ensemble
keeps the Lie-algebra model's anatomy exactly as a single member does.

Singularities: the mean of two rotation vectors is close to the rotation
"between" them only while they are close to each other and far from the
``|omega| = pi`` wrap, where one rotation has two vectors pointing opposite
ways. Members trained on the same data forecast continuations of the same
observed window and stay on its branch; an ensemble of models of different
features or skeletons would not mean anything and is refused when it is
built (:func:`labpipe.ensemble.ensemble_bundle`).

Shapes: ``observed`` ``(B, T_in, D)``; every member sees the same window;
``T_in`` must be at least every member's ``min_observed``.
"""

from __future__ import annotations

from typing import Any, ClassVar

import torch
from torch import nn

from labpipe.models.registry import Forecaster

__all__ = ["Ensemble"]


class Ensemble(Forecaster):
    """The mean forecast of several trained forecasters on one feature space.

    Parameters
    ----------
    input_size : int
        ``D``, the same for every member.
    members : list of dict
        ``{"kind": str, "config": dict}`` per member, as each member's
        bundle records it; ``build_model(kind, **config)`` rebuilds it. The
        weights of member ``i`` are ``members.{i}.*`` in the state_dict.
        At least two; members may be of different kinds (an HMR beside a
        Res-GRU) but not ensembles themselves.
    """

    kind: ClassVar[str] = "ensemble"

    def __init__(self, input_size: int, members: list[dict[str, Any]]) -> None:
        super().__init__(input_size)
        from labpipe.models.registry import build_model

        if not isinstance(members, list) or len(members) < 2:
            raise ValueError(f"an ensemble needs at least 2 members, got {len(members) if isinstance(members, list) else members!r}")
        nets = []
        for i, m in enumerate(members):
            if not isinstance(m, dict) or set(m) != {"kind", "config"}:
                raise ValueError(f"member {i}: expected {{'kind': ..., 'config': ...}}, got {m!r}")
            if m["kind"] == self.kind:
                raise ValueError(f"member {i} is an ensemble itself; list its members instead")
            cfg = dict(m["config"])
            if int(cfg.get("input_size", -1)) != self.input_size:
                raise ValueError(f"member {i} has input_size {cfg.get('input_size')}, the ensemble {self.input_size}")
            nets.append(build_model(m["kind"], **cfg))
        self.members = nn.ModuleList(nets)
        self.config["members"] = [{"kind": n.kind, "config": dict(n.config)} for n in nets]
        # the window has to satisfy the most demanding member (shadows the class attribute per instance)
        self.min_observed = max(n.min_observed for n in nets)  # type: ignore[misc]

    def forward(self, observed: torch.Tensor, horizon: int) -> torch.Tensor:
        """Mean of the members' ``(B, horizon, D)`` forecasts of ``observed`` ``(B, T_in, D)``."""
        horizon = self._check_input(observed, horizon)
        return torch.stack([m(observed, horizon) for m in self.members]).mean(dim=0)
