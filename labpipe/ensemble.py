"""Combining trained bundles into one ensemble bundle (``labpipe ensemble``).

The ensemble bundle is an ordinary bundle of kind ``ensemble``
(:class:`labpipe.models.Ensemble`): ``predict``, ``evaluate``, ``live`` and
``batch`` use it as they use any bundle. It holds every member's weights
under ``members.{i}.*``, the members' common feature definition, skeleton
and frame rate, and the first member's experiment table with an
``ensemble`` entry that lists each member (its bundle path as given, its
experiment name and seed) for the record.

Members must describe the same forecasting problem: the same feature
space and normalisation statistics (an average of numbers that mean
different things is no forecast), the same skeleton, frame rate and
observed window. Anything else is refused with the member that differs.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Sequence

from labpipe.bundle import MANIFEST, Bundle, load_bundle, save_bundle
from labpipe.errors import InputError, LabpipeError

__all__ = ["ensemble_bundle", "write_ensemble"]


def _window_input(bundle: Bundle) -> int | None:
    return bundle.experiment.get("windows", {}).get("input")


def _same(a: object, b: object) -> bool:
    # compare as JSON: the manifests hold plain data, and float statistics must agree to the last digit
    return json.dumps(a, sort_keys=True) == json.dumps(b, sort_keys=True)


def ensemble_bundle(bundles: Sequence[Bundle], sources: Sequence[str]) -> Bundle:
    """One bundle whose model is the mean forecast of ``bundles``.

    Parameters
    ----------
    bundles
        Two or more loaded bundles of the same features, skeleton, frame
        rate and observed window (``[windows] input``).
    sources
        The name of each bundle (its folder), for the record and for error
        messages.

    Raises
    ------
    InputError
        Fewer than two members, a member that is an ensemble itself, or a
        member that differs from the first; the message names it and what
        differs.
    """
    if len(bundles) != len(sources):
        raise ValueError("one source name per bundle")
    if len(bundles) < 2:
        raise LabpipeError(f"an ensemble needs at least 2 bundles, got {len(bundles)}")
    first = bundles[0]
    members = []
    for b, src in zip(bundles, sources):
        if b.kind == "ensemble":
            raise InputError(src, "is an ensemble already; give its member bundles instead")
        checks = (
            ("features", b.features, first.features),
            ("skeleton", b.skeleton_toml, first.skeleton_toml),
            ("frame rate", b.fps, first.fps),
            ("observed window ([windows] input)", _window_input(b), _window_input(first)),
            ("input size", b.model_config.get("input_size"), first.model_config.get("input_size")),
        )
        for what, mine, theirs in checks:
            if not _same(mine, theirs):
                raise InputError(src, f"its {what} differs from {sources[0]}'s; members must forecast the same "
                                      f"feature space")
        members.append({"kind": b.kind, "config": dict(b.model_config)})
    state = {f"members.{i}.{k}": v for i, b in enumerate(bundles) for k, v in b.state_dict.items()}
    record = [{"bundle": src, "experiment": b.experiment.get("experiment", {}).get("name"),
               "seed": b.experiment.get("experiment", {}).get("seed")} for b, src in zip(bundles, sources)]
    bundle = Bundle(
        kind="ensemble",
        model_config={"input_size": int(first.model_config["input_size"]), "members": members},
        features=first.features,
        skeleton_toml=first.skeleton_toml,
        experiment=dict(first.experiment) | {"ensemble": record},
        fps=first.fps,
        curve=[],
        metrics={},
        state_dict=state,
    )
    bundle.build()  # every member's weights must fit its architecture: fail here, not at predict time
    return bundle


def write_ensemble(folders: Sequence[str | Path], output: str | Path, overwrite: bool = False) -> Path:
    """Load the bundles in ``folders``, combine them (:func:`ensemble_bundle`) and save the result in ``output``.

    ``output`` may not be one of the members, and an existing bundle there
    is replaced only with ``overwrite``: the members stay as they were
    whatever fails.
    """
    output = Path(output)
    resolved = [Path(f).resolve() for f in folders]
    if len(set(resolved)) != len(resolved):
        raise LabpipeError("the same bundle is given twice; an ensemble averages different models")
    if output.resolve() in resolved:
        raise InputError(output, "is one of the members; write the ensemble to a new folder")
    if (output / MANIFEST).exists() and not overwrite:
        raise InputError(output, "holds a bundle already; use --overwrite to replace it")
    bundles = [load_bundle(f) for f in folders]
    return save_bundle(ensemble_bundle(bundles, [str(f) for f in folders]), output)
