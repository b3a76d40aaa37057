"""Experiments: one TOML file says what to train, on what, and how.

Schema (documented with examples in ``docs/experiments.md``)::

    [experiment]
    name = "mouse-hmr"
    seed = 123456789
    device = "auto"            # auto | cpu | cuda

    [data]
    protocol = "liex"          # liex | h36m | sessions
    species = "mouse"          # liex: fish or mouse
    root = "../../shared/data" # folder of the data, relative to this file
    actions = ["walking"]      # h36m: training actions (default: all 15)
    test_actions = ["walking", "eating", "smoking"]
    features = "lie"           # liex: lie | transport | canonical | xyz (the XYZ baseline's raw coordinates)
    validation_fraction = 0.1  # of each training sequence held out for validation
    validation = "blocks"      # interleaved held-out blocks, or "tail"
    # sessions: train = ["a.h5"], test = ["c.h5"] (validation comes from train)

    [windows]
    input = 50                 # observed frames (the encoder reads input - 1)
    output = 10                # frames predicted in training
    test_output = 75           # frames predicted in evaluation

    [model]
    kind = "hmr"               # any of labpipe.models.MODEL_KINDS
    # further keys are the model's own parameters (hidden_size, ...)

    [training]
    loss = "l2"                # l2 | l1 | linearized (l2 weighted by the chain each dim moves, liex; in radians, h36m)
                               # | position (mean joint distance after FK; liex canonical features)
    lr = 0.001
    lr_decay = 1.0             # the learning rate is lr * lr_decay ** epoch (1: constant, as the reference)
    batch_size = 16
    iterations_per_epoch = 500
    validation_windows = 256
    max_epochs = 50
    patience = 10              # stop after this many epochs without improvement
    clip_norm = 5.0            # gradient clipping, applied (the reference computes it and drops it)
    weight_decay = 0.0         # decoupled weight decay (AdamW); 0 is plain Adam
    augment_mirror = false     # mirror half of each batch left-right (liex canonical features)
    augment_speed = []         # [low, high]: play each training window at a random speed (log-uniform)
    horizon_weighting = "none" # none | zero_velocity (each frame's loss relative to zero-velocity's there)
    ema = 0.0                  # > 0: validate and keep an exponential moving average of the weights (decay per step)

Validation windows always come from the training subjects (held-out
blocks or the tail of each training sequence), never from the test subject: the
reference early-stops on its test set, labpipe does not.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from labpipe.errors import InputError
from labpipe.tomlfile import load_toml

PROTOCOLS = ("liex", "h36m", "sessions")
LOSSES = ("l2", "l1", "linearized", "position")


@dataclass(frozen=True)
class Windows:
    input: int = 50
    output: int = 10
    test_output: int = 100


@dataclass(frozen=True)
class Training:
    loss: str = "l2"
    lr: float = 1e-3
    lr_decay: float = 1.0
    batch_size: int = 16
    iterations_per_epoch: int = 500
    validation_windows: int = 256
    max_epochs: int = 50
    patience: int = 10
    clip_norm: float = 5.0
    weight_decay: float = 0.0
    augment_mirror: bool = False
    augment_speed: tuple = ()
    horizon_weighting: str = "none"
    ema: float = 0.0


@dataclass(frozen=True)
class Experiment:
    """A parsed, validated experiment file.

    ``data`` keeps the protocol-specific keys as given (paths resolved
    against the experiment file's folder); ``model`` is the ``[model]``
    table without ``kind``.
    """

    name: str
    path: Path
    seed: int
    device: str
    protocol: str
    data: dict[str, Any]
    windows: Windows
    kind: str
    model: dict[str, Any]
    training: Training
    raw: dict[str, Any] = field(default_factory=dict)

    @property
    def folder(self) -> Path:
        return self.path.parent

    def resolve(self, p: str | Path) -> Path:
        """A path from the file, relative to the experiment file's folder."""
        p = Path(p)
        return p if p.is_absolute() else (self.folder / p).resolve()


def load_experiment(path: str | Path, overrides: dict[str, Any] | None = None) -> Experiment:
    """Parse ``path``; ``overrides`` maps dotted keys (``"training.max_epochs"``) to values."""
    path = Path(path)
    raw = load_toml(path)
    for key, value in (overrides or {}).items():
        section, _, name = key.partition(".")
        raw.setdefault(section, {})[name] = value
    return _parse(raw, path.resolve())


def _table(raw: dict[str, Any], name: str, path: Path) -> dict[str, Any]:
    t = raw.get(name, {})
    if not isinstance(t, dict):
        raise InputError(path, f"[{name}] must be a table")
    return dict(t)


def _fields(cls: type, table: dict[str, Any], section: str, path: Path) -> Any:
    allowed = cls.__dataclass_fields__
    unknown = set(table) - set(allowed)
    if unknown:
        raise InputError(path, f"[{section}] has unknown keys: {', '.join(sorted(unknown))}")
    values = {}
    for k, v in table.items():
        want = type(allowed[k].default)
        if want is float and isinstance(v, int) and not isinstance(v, bool):
            v = float(v)
        if want is tuple and isinstance(v, list):
            v = tuple(v)
        if not isinstance(v, want) or isinstance(v, bool) != (want is bool):
            raise InputError(path, f"[{section}] {k} must be a {want.__name__}, found {v!r}")
        values[k] = v
    return cls(**values)


def _parse(raw: dict[str, Any], path: Path) -> Experiment:
    unknown = set(raw) - {"experiment", "data", "windows", "model", "training"}
    if unknown:
        raise InputError(path, f"unknown sections: {', '.join(sorted(unknown))}")
    exp = _table(raw, "experiment", path)
    data = _table(raw, "data", path)
    model = _table(raw, "model", path)
    protocol = data.get("protocol")
    if protocol not in PROTOCOLS:
        raise InputError(path, f"[data] protocol must be one of {', '.join(PROTOCOLS)}, found {protocol!r}")
    kind = model.pop("kind", None)
    from labpipe.models import MODEL_KINDS

    if kind not in MODEL_KINDS:
        raise InputError(path, f"[model] kind must be one of {', '.join(MODEL_KINDS)}, found {kind!r}")
    windows = _fields(Windows, _table(raw, "windows", path), "windows", path)
    training = _fields(Training, _table(raw, "training", path), "training", path)
    sp = training.augment_speed
    if sp and (len(sp) != 2 or not all(isinstance(v, (int, float)) and not isinstance(v, bool) and v > 0 for v in sp)
               or sp[0] > sp[1]):
        raise InputError(path, f"[training] augment_speed must be [low, high] with 0 < low <= high, found {sp!r}")
    if not (isinstance(training.lr_decay, (int, float)) and 0.0 < training.lr_decay <= 1.0):
        raise InputError(path, f"[training] lr_decay must be in (0, 1], found {training.lr_decay!r}")
    if not 0.0 <= training.ema < 1.0:
        raise InputError(path, f"[training] ema must be in [0, 1), found {training.ema!r}")
    if training.horizon_weighting not in ("none", "zero_velocity"):
        raise InputError(path, f"[training] horizon_weighting must be 'none' or 'zero_velocity', "
                               f"found {training.horizon_weighting!r}")
    if training.loss not in LOSSES:
        raise InputError(path, f"[training] loss must be one of {', '.join(LOSSES)}, found {training.loss!r}")
    if windows.input < 2 or windows.output < 1 or windows.test_output < 1:
        raise InputError(path, "[windows] input must be >= 2 and outputs >= 1")
    device = exp.get("device", "auto")
    if device not in ("auto", "cpu", "cuda"):
        raise InputError(path, f"[experiment] device must be auto, cpu or cuda, found {device!r}")
    seed = exp.get("seed", 0)
    if not isinstance(seed, int) or isinstance(seed, bool):
        raise InputError(path, f"[experiment] seed must be an integer, found {seed!r}")
    return Experiment(
        name=str(exp.get("name", path.stem)),
        path=path,
        seed=seed,
        device=device,
        protocol=protocol,
        data=data,
        windows=windows,
        kind=kind,
        model=model,
        training=training,
        raw=raw,
    )
