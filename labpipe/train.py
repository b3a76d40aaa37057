"""Training a forecaster on an experiment: windows, loss, Adam, checkpoints, early stopping.

The loop (``train``):

* every epoch draws ``iterations_per_epoch`` random batches from the
  training sequences (a sequence uniformly at random, then a start
  uniformly at random; ``input + output`` frames per window), predicts the
  ``output`` frames from the ``input`` observed ones (the model feeds back
  its own predictions, as in evaluation), and steps Adam on the loss in
  model space, with gradient clipping actually applied;
* protocols whose features are window-relative (``ForecastData.window_transform``,
  the Lie-X ``canonical`` features) make every drawn window relative to its
  reference frame (the last one the encoder reads); ``augment_mirror = true`` mirrors a random half of
  each batch left-right (``ForecastData.mirror_signs``); ``augment_speed =
  [low, high]`` plays each training window at a random speed
  (:func:`sample_windows_rescaled`);
* ``loss = "position"`` is the mean per-joint Euclidean distance of the
  forward kinematics of prediction and truth (``ForecastData.positions_torch``,
  in units of the mean bone length), so the training loss and the early
  stopping both measure what the benchmark measures; ``loss =
  "linearized"`` weights each dim by the protocol's ``loss_weights``;
* ``horizon_weighting = "zero_velocity"`` divides each predicted frame's
  loss by zero-velocity's on the training data
  (:func:`zero_velocity_frame_weights`), so that every horizon counts
  alike, as in the benchmark's columns;
* ``lr_decay = 0.95`` (1: off) multiplies Adam's learning rate by 0.95 every
  epoch;
* ``ema = 0.999`` (0: off) keeps an exponential moving average of the
  weights, updated after every step; the average is what is validated and
  kept (less variance than the last step's weights on small data);
* after each epoch the loss on a fixed set of validation windows (drawn
  once, with the experiment's seed, from the held-out tails of the training
  sequences) decides the best epoch and early stopping;
* a checkpoint (weights, optimiser, epoch, random states, curve) is written
  atomically after every epoch; ``resume=True`` continues from it and ends
  with the same result an uninterrupted run would have had.

Determinism: with the same seed, data, device and labpipe version, two runs
give the same weights and metrics on the CPU (torch's deterministic
algorithms are requested; CUDA kernels may still differ in the last bits).
"""

from __future__ import annotations

import copy
import json
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch

from labpipe.datasets import ForecastData
from labpipe.errors import LabpipeError
from labpipe.experiment import Experiment
from labpipe.models import build_model

CHECKPOINT = "checkpoint.pt"
RNG_STATE = "checkpoint_rng.json"
#: progress(epoch, iteration, iterations, running_train_loss, last_validation_loss)
Progress = Callable[[int, int, int, float, float | None], None]


@dataclass
class TrainResult:
    model: torch.nn.Module
    best_state: dict[str, torch.Tensor]
    curve: list[dict[str, Any]]
    best_epoch: int
    wall_s: float
    windows_per_s: float


def pick_device(name: str) -> torch.device:
    """``auto`` takes CUDA when present, else the CPU; ``cuda`` without a GPU is an error."""
    if name == "cuda" and not torch.cuda.is_available():
        raise LabpipeError("device 'cuda' asked for, but torch sees no CUDA device (use --device cpu or auto)")
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def sample_windows(
    sequences: list[np.ndarray], length: int, count: int, rng: np.random.Generator
) -> np.ndarray:
    """``count`` random windows of ``length`` frames, (count, length, D) float32.

    A sequence is chosen uniformly among those long enough, then a start
    uniformly among its valid starts (as the reference's ``get_batch``).
    """
    usable = [s for s in sequences if len(s) >= length]
    if not usable:
        longest = max((len(s) for s in sequences), default=0)
        raise LabpipeError(f"no sequence has {length} frames for a training window (longest: {longest})")
    which = rng.integers(0, len(usable), size=count)
    out = np.empty((count, length, usable[0].shape[1]), dtype=np.float32)
    for k, (i, u) in enumerate(zip(which, rng.random(count))):
        s = usable[i]
        start = int(u * (len(s) - length + 1))
        out[k] = s[start : start + length]
    return out


def sample_windows_rescaled(
    sequences: list[np.ndarray], length: int, count: int, rng: np.random.Generator, speeds: tuple[float, float]
) -> np.ndarray:
    """Like :func:`sample_windows`, but each window is played at a random speed (time-scale augmentation).

    A speed ``s`` is drawn log-uniformly from ``speeds`` (``s < 1`` slows
    the motion down); the window covers ``(length - 1) s`` frames of a
    sequence long enough for it, read at ``length`` evenly spaced times by
    linear interpolation between neighbouring frames. Meant for smooth
    features (canonical, transport, positions), not for the reference's
    vector, which jumps by up to pi. Where no sequence is long enough for
    the drawn speed, the window keeps speed 1.
    """
    lo, hi = float(speeds[0]), float(speeds[1])
    if not 0 < lo <= hi:
        raise LabpipeError(f"augment_speed must be two speeds 0 < low <= high, got {speeds}")
    lens = np.array([len(s) for s in sequences])
    out = np.empty((count, length, sequences[0].shape[1]), dtype=np.float32)
    for k in range(count):  # loop over the batch's windows
        speed = float(np.exp(rng.uniform(np.log(lo), np.log(hi))))
        span = (length - 1) * speed
        usable = np.flatnonzero(lens >= np.floor(span) + 2)
        if len(usable) == 0:
            out[k] = sample_windows(sequences, length, 1, rng)[0]
            continue
        seq = sequences[int(usable[rng.integers(0, len(usable))])]
        start = rng.random() * (len(seq) - 1 - span)
        t = start + speed * np.arange(length)
        i = np.minimum(np.floor(t).astype(np.int64), len(seq) - 2)
        frac = (t - i)[:, None]
        out[k] = (1 - frac) * seq[i] + frac * seq[i + 1]
    return out


def _per_frame_loss(kind: str, pred: torch.Tensor, target: torch.Tensor, dim_weights: torch.Tensor | None = None,
                    positions: Callable[[torch.Tensor], torch.Tensor] | None = None) -> torch.Tensor:
    """The loss of predictions (B, T, D) against the truth at every predicted frame, (T,).

    ``dim_weights`` (D,) weight the ``linearized`` loss's dims and are ignored by the other losses.
    """
    if kind == "position":
        if positions is None:
            raise LabpipeError("loss 'position' needs a differentiable decoder to positions, which these features lack "
                               "(the Lie-X 'canonical' features have one)")
        d = positions(pred) - positions(target)  # (B, T, J, 3)
        return torch.sqrt((d * d).sum(-1) + 1e-8).mean(dim=(0, 2))
    diff = pred - target
    if kind == "l1":
        return diff.abs().mean(dim=(0, 2))
    if kind == "linearized":
        if dim_weights is None:
            raise LabpipeError("loss 'linearized' needs per-dimension weights, which this protocol does not define")
        return (dim_weights * diff * diff).mean(dim=(0, 2))
    return (diff * diff).mean(dim=(0, 2))


def _loss(kind: str, pred: torch.Tensor, target: torch.Tensor, dim_weights: torch.Tensor | None = None,
          positions: Callable[[torch.Tensor], torch.Tensor] | None = None,
          frame_weights: torch.Tensor | None = None) -> torch.Tensor:
    """The training loss: :func:`_per_frame_loss` averaged over frames, each weighted by ``frame_weights``
    (>= T,), mean 1 over the trained frames (``horizon_weighting``), where given."""
    per_frame = _per_frame_loss(kind, pred, target, dim_weights, positions)
    if frame_weights is not None:
        per_frame = per_frame * frame_weights[: len(per_frame)]
    return per_frame.mean()


def train(
    exp: Experiment,
    data: ForecastData,
    out_dir: Path,
    device: str | None = None,
    resume: bool = False,
    progress: Progress | None = None,
) -> TrainResult:
    """Train the experiment's model on ``data``; checkpoints go to ``out_dir``.

    Non-learned models (zero-velocity, Kalman, ...) skip the loop and
    return at once with an empty curve.
    """
    torch.manual_seed(exp.seed)
    torch.use_deterministic_algorithms(True, warn_only=True)
    dev = pick_device(device or exp.device)
    model = build_model(exp.kind, input_size=data.input_size, **exp.model).to(dev)
    if not getattr(model, "trainable", True):
        return TrainResult(model.eval(), model.state_dict(), [], 0, 0.0, 0.0)

    t_in, t_out = exp.windows.input, exp.windows.output
    cfg = exp.training
    val_rng = np.random.default_rng(exp.seed + 1)
    val_seqs = data.validation or data.train
    prepare = data.window_transform or (lambda w, _t: w)
    val_np = prepare(sample_windows(val_seqs, t_in + t_out, cfg.validation_windows, val_rng), t_in)
    val_windows = torch.from_numpy(np.ascontiguousarray(val_np, dtype=np.float32)).to(dev)
    dim_w = None if data.loss_weights is None else torch.as_tensor(data.loss_weights, device=dev)
    frame_w = None
    to_pos = data.positions_torch
    if cfg.augment_mirror and data.mirror_signs is None:
        raise LabpipeError("augment_mirror needs mirror signs, which these features do not define")
    mirror = None if not cfg.augment_mirror else torch.as_tensor(data.mirror_signs, dtype=torch.float32, device=dev)
    if cfg.horizon_weighting == "zero_velocity":
        frame_w = zero_velocity_frame_weights(data, t_in, t_out, exp.seed + 2, cfg.loss, dim_w).to(dev)
    opt = (torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay) if cfg.weight_decay > 0
           else torch.optim.Adam(model.parameters(), lr=cfg.lr))
    ema = None  # exponential moving average of the weights: what is validated and kept when cfg.ema > 0
    if cfg.ema > 0:
        ema = copy.deepcopy(model)
        for p in ema.parameters():
            p.requires_grad_(False)
    rng = np.random.default_rng(exp.seed)
    curve: list[dict[str, Any]] = []
    best, best_epoch, best_state, start_epoch = float("inf"), -1, None, 0
    out_dir.mkdir(parents=True, exist_ok=True)
    ckpt = out_dir / CHECKPOINT
    if resume and ckpt.exists():
        state = torch.load(ckpt, map_location=dev, weights_only=True)
        model.load_state_dict(state["model"])
        opt.load_state_dict(state["optimizer"])
        best_state = state["best_model"]
        if ema is not None:
            ema.load_state_dict(state.get("ema", state["model"]))
        torch.set_rng_state(state["torch_rng"])
        extra = json.loads((out_dir / RNG_STATE).read_text())
        rng.bit_generator.state = extra["numpy_rng"]
        curve, best, best_epoch = extra["curve"], extra["best"], extra["best_epoch"]
        start_epoch = len(curve)

    t0 = time.perf_counter()
    n_windows = 0
    for epoch in range(start_epoch, cfg.max_epochs):
        if epoch - best_epoch > cfg.patience and best_epoch >= 0:
            break
        model.train()
        for group in opt.param_groups:  # a function of the epoch alone, so a resumed run follows the same schedule
            group["lr"] = cfg.lr * cfg.lr_decay ** epoch
        running = 0.0
        for it in range(cfg.iterations_per_epoch):
            if cfg.augment_speed:
                drawn = sample_windows_rescaled(data.train, t_in + t_out, cfg.batch_size, rng, tuple(cfg.augment_speed))
            else:
                drawn = sample_windows(data.train, t_in + t_out, cfg.batch_size, rng)
            drawn = prepare(drawn, t_in)
            batch = torch.from_numpy(np.ascontiguousarray(drawn, dtype=np.float32)).to(dev)
            if mirror is not None:
                flip = torch.from_numpy(rng.random(cfg.batch_size) < 0.5).to(dev)
                batch = torch.where(flip[:, None, None], batch * mirror, batch)
            pred = model(batch[:, :t_in], t_out)
            loss = _loss(cfg.loss, pred, batch[:, t_in:], dim_w, to_pos, frame_w)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.clip_norm)
            opt.step()
            if ema is not None:
                with torch.no_grad():
                    for pe, pm in zip(ema.parameters(), model.parameters()):
                        pe.lerp_(pm, 1.0 - cfg.ema)
            running += (loss.item() - running) / (it + 1)
            n_windows += cfg.batch_size
            if progress is not None:
                progress(epoch, it + 1, cfg.iterations_per_epoch, running, curve[-1]["validation"] if curve else None)
        scored = ema if ema is not None else model
        val = validation_loss(scored, val_windows, t_in, cfg.loss, dim_w, to_pos, frame_w)
        curve.append({"epoch": epoch, "train": running, "validation": val})
        if val < best:
            best, best_epoch = val, epoch
            best_state = {k: v.detach().clone() for k, v in scored.state_dict().items()}
        _save_checkpoint(out_dir, model, opt, best_state, rng, curve, best, best_epoch, ema)
        if progress is not None:
            progress(epoch, cfg.iterations_per_epoch, cfg.iterations_per_epoch, running, val)
    wall = time.perf_counter() - t0
    if best_state is None:
        best_state = model.state_dict()
    model.load_state_dict(best_state)
    return TrainResult(model.eval(), best_state, curve, best_epoch, wall, n_windows / wall if wall > 0 else 0.0)


@torch.no_grad()
def zero_velocity_frame_weights(data: ForecastData, t_in: int, t_out: int, seed: int, loss: str = "position",
                                dim_weights: torch.Tensor | None = None, count: int = 1024) -> torch.Tensor:
    """Per-frame weights that score every predicted frame relative to zero-velocity, (t_out,), mean 1.

    ``w_h`` is proportional to ``1 / e_h``, where ``e_h`` is zero-velocity's
    loss at frame ``h`` (``loss``, with the ``linearized`` loss's
    ``dim_weights``) over ``count`` windows of the *training* sequences
    (drawn with their own generator, so the training draws do not change).
    The weighted loss is then about the mean over frames of the model's
    loss as a fraction of zero-velocity's, so that frame 1 counts as much
    as frame 25 although its errors are some ten times smaller (a hundred
    times, squared).
    """
    rng = np.random.default_rng(seed)
    w = sample_windows(data.train, t_in + t_out, count, rng)
    if data.window_transform is not None:
        w = data.window_transform(w, t_in)
    w = torch.from_numpy(np.ascontiguousarray(w, dtype=np.float32))
    truth = w[:, t_in:]
    held = w[:, t_in - 1 : t_in].expand_as(truth)
    if loss == "position":  # without _per_frame_loss's 1e-8 under the root: the weights stay what they were
        if data.positions_torch is None:
            raise LabpipeError("horizon weighting of the position loss needs a differentiable decoder to positions")
        d = data.positions_torch(truth) - data.positions_torch(held)
        e = torch.sqrt((d * d).sum(-1)).mean(dim=(0, 2)).clamp_min(1e-6)  # (t_out,)
    else:
        e = _per_frame_loss(loss, held, truth, dim_weights).clamp_min(1e-12)
    weights = 1.0 / e
    return weights / weights.mean()


@torch.no_grad()
def validation_loss(model: torch.nn.Module, windows: torch.Tensor, t_in: int, loss: str,
                    dim_weights: torch.Tensor | None = None,
                    positions: Callable[[torch.Tensor], torch.Tensor] | None = None,
                    frame_weights: torch.Tensor | None = None, batch: int = 256) -> float:
    """Mean loss of ``model`` on fixed windows (eval mode, no dropout), weighted as in training."""
    model.eval()
    t_out = windows.shape[1] - t_in
    total = 0.0
    for lo in range(0, len(windows), batch):
        w = windows[lo : lo + batch]
        total += float(_loss(loss, model(w[:, :t_in], t_out), w[:, t_in:], dim_weights, positions,
                             frame_weights)) * len(w)
    return total / len(windows)


def _save_checkpoint(out_dir, model, opt, best_state, rng, curve, best, best_epoch, ema=None) -> None:
    tmp = out_dir / f".{CHECKPOINT}.{os.getpid()}.tmp"
    state = {
        "model": model.state_dict(),
        "optimizer": opt.state_dict(),
        "best_model": best_state,
        "torch_rng": torch.get_rng_state(),
    }
    if ema is not None:
        state["ema"] = ema.state_dict()
    torch.save(state, tmp)
    extra = {"numpy_rng": rng.bit_generator.state, "curve": curve, "best": best, "best_epoch": best_epoch}
    tmp_json = out_dir / f".{RNG_STATE}.{os.getpid()}.tmp"
    tmp_json.write_text(json.dumps(extra, default=int))
    os.replace(tmp, out_dir / CHECKPOINT)
    os.replace(tmp_json, out_dir / RNG_STATE)
