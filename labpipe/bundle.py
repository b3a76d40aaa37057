"""Model bundles: everything ``predict`` and ``live`` need, in one folder, loaded safely.

A bundle is a folder::

    model.json     what the model is: format version, labpipe version, model kind
                   and config, the experiment, the skeleton (TOML text), the
                   feature definition and normalisation statistics, the
                   training curve and metrics, and the sha256 of weights.pt
    weights.pt     the state_dict, saved with torch.save and loaded with
                   ``weights_only=True`` (tensors and plain containers only:
                   a crafted file cannot run code)

Loading checks, before any weight is used, that the format version is one
this labpipe reads and that ``weights.pt`` has the hash ``model.json``
recorded: a bundle from another version or a file altered after training is
refused with a message that says which.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from labpipe import __version__
from labpipe.errors import InputError, LabpipeError, first_line

BUNDLE_FORMAT = 1
MANIFEST = "model.json"
WEIGHTS = "weights.pt"


@dataclass
class Bundle:
    """A trained forecaster and what it needs to run.

    Attributes
    ----------
    kind, model_config
        ``labpipe.models.build_model(kind, **model_config)`` rebuilds the network.
    features
        How frames become model inputs (see :mod:`labpipe.datasets`), with
        any normalisation statistics, as plain JSON data.
    skeleton_toml
        The skeleton the model was trained on; sessions on another skeleton
        are refused.
    experiment
        The experiment TOML table, for the record.
    fps
        Frame rate the model works at; horizons in ms are converted with it.
    curve, metrics
        Training curve (one entry per epoch) and evaluation results.
    state_dict
        The weights.
    """

    kind: str
    model_config: dict[str, Any]
    features: dict[str, Any]
    skeleton_toml: str
    experiment: dict[str, Any]
    fps: float
    curve: list[dict[str, Any]] = field(default_factory=list)
    metrics: dict[str, Any] = field(default_factory=dict)
    state_dict: dict[str, torch.Tensor] = field(default_factory=dict)
    labpipe_version: str = __version__

    def build(self, device: str | torch.device = "cpu") -> torch.nn.Module:
        """The network with its weights, in eval mode."""
        from labpipe.models import build_model

        model = build_model(self.kind, **self.model_config)
        if self.state_dict:
            model.load_state_dict(self.state_dict)
        return model.to(device).eval()


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def save_bundle(bundle: Bundle, folder: str | Path) -> Path:
    """Write ``bundle`` into ``folder`` (created if needed).

    Each file is written to a temporary name and renamed; the weights go
    first and the manifest, which records their hash, last, so an
    interrupted save leaves either the old bundle or one that loading
    refuses (hash mismatch) — never a silently mixed one. Other files in the
    folder (the training checkpoint) are left alone.
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    tag = f"{os.getpid()}.tmp"
    weights_tmp = folder / f".{WEIGHTS}.{tag}"
    manifest_tmp = folder / f".{MANIFEST}.{tag}"
    try:
        torch.save({k: v.detach().cpu() for k, v in bundle.state_dict.items()}, weights_tmp)
        manifest = {
            "format": "labpipe-model",
            "bundle_format": BUNDLE_FORMAT,
            "labpipe_version": bundle.labpipe_version,
            "kind": bundle.kind,
            "model_config": bundle.model_config,
            "features": bundle.features,
            "skeleton": bundle.skeleton_toml,
            "experiment": bundle.experiment,
            "fps": bundle.fps,
            "curve": bundle.curve,
            "metrics": bundle.metrics,
            "weights_sha256": _sha256(weights_tmp),
        }
        manifest_tmp.write_text(json.dumps(manifest, indent=1, sort_keys=True))
        os.replace(weights_tmp, folder / WEIGHTS)
        os.replace(manifest_tmp, folder / MANIFEST)
    finally:
        weights_tmp.unlink(missing_ok=True)
        manifest_tmp.unlink(missing_ok=True)
    return folder


def load_bundle(folder: str | Path) -> Bundle:
    """Read and verify a bundle; refuses foreign, newer, or altered bundles."""
    folder = Path(folder)
    manifest_path = folder / MANIFEST
    if not folder.is_dir() or not manifest_path.exists():
        raise InputError(folder, f"not a model bundle (expected a folder with {MANIFEST} and {WEIGHTS})")
    try:
        m = json.loads(manifest_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputError(manifest_path, f"not valid JSON ({exc})") from None
    if m.get("format") != "labpipe-model":
        raise InputError(manifest_path, "not a labpipe model manifest")
    fmt = m.get("bundle_format")
    if fmt != BUNDLE_FORMAT:
        raise InputError(
            manifest_path,
            f"bundle format {fmt} written by labpipe {m.get('labpipe_version')}; this labpipe {__version__} "
            f"reads format {BUNDLE_FORMAT} (retrain, or use the labpipe version that wrote it)",
        )
    weights = folder / WEIGHTS
    if not weights.exists():
        raise InputError(weights, "missing: the bundle has no weights")
    if _sha256(weights) != m.get("weights_sha256"):
        raise InputError(weights, "sha256 differs from the one recorded at training: the file was altered or corrupted")
    try:
        state = torch.load(weights, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - torch raises many types for bad files
        raise InputError(weights, f"cannot load weights safely ({first_line(exc, 200)})") from None
    try:
        return Bundle(
            kind=m["kind"],
            model_config=m["model_config"],
            features=m["features"],
            skeleton_toml=m["skeleton"],
            experiment=m.get("experiment", {}),
            fps=float(m["fps"]),
            curve=m.get("curve", []),
            metrics=m.get("metrics", {}),
            state_dict=state,
            labpipe_version=m.get("labpipe_version", "?"),
        )
    except KeyError as exc:
        raise InputError(manifest_path, f"missing field {exc}") from None


def check_skeleton(bundle: Bundle, skeleton_toml: str, what: str) -> None:
    """Refuse to run a model on data of another skeleton."""
    from labpipe.skeleton import Skeleton

    ours = Skeleton.from_toml(bundle.skeleton_toml, "<bundle>")
    theirs = Skeleton.from_toml(skeleton_toml, what)
    if ours.joint_names != theirs.joint_names or list(ours.parents) != list(theirs.parents):
        raise LabpipeError(
            f"{what}: skeleton {theirs.name!r} ({theirs.n_joints} joints) is not the one the model was "
            f"trained on ({ours.name!r}, {ours.n_joints} joints)"
        )
