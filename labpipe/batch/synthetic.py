"""Synthetic recordings for testing and benchmarking batches, in the Lie-X text layout.

A synthetic mouse is the ``liex-mouse`` chain (5 joints, 4 bones of 12 mm)
whose root wanders smoothly and whose bones bend smoothly, sampled at 25
fps: cheap to make, deterministic for a seed, and read by the same reader
(``format = "liex"``) as the real Lie-X sessions, so a batch over them
exercises exactly the real path.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from labpipe.session import atomic_write

BONE_MM = 12.0


def synthetic_mouse(frames: int, seed: int) -> np.ndarray:
    """Joint positions ``(frames, 5, 3)`` in mm of a smoothly moving 5-joint chain."""
    rng = np.random.default_rng(seed)
    t = np.arange(frames) / 25.0
    # Smooth paths: a few random sinusoids per coordinate.
    def wave(scale: float, size: tuple[int, ...]) -> np.ndarray:
        """(T, *size) sums of three random sinusoids of amplitude about ``scale``."""
        freq = rng.uniform(0.05, 0.6, size + (3,))
        phase = rng.uniform(0, 2 * np.pi, size + (3,))
        amp = rng.uniform(0.3, 1.0, size + (3,)) * scale
        tt = t.reshape((-1,) + (1,) * (len(size) + 1))
        return np.sum(amp * np.sin(2 * np.pi * freq * tt + phase), axis=-1)

    root = wave(40.0, (3,))                       # (T, 3) mm
    yaw = wave(1.5, (1,))[:, 0]                   # heading
    bend = wave(0.35, (4,))                       # (T, 4) per-bone bend
    pitch = wave(0.15, (4,))
    pos = np.empty((frames, 5, 3))
    pos[:, 0] = root + np.array([0.0, 0.0, -850.0])
    heading = yaw.copy()
    for b in range(4):
        heading = heading + bend[:, b]
        d = np.stack([np.cos(heading) * np.cos(pitch[:, b]), np.sin(heading) * np.cos(pitch[:, b]),
                      np.sin(pitch[:, b])], axis=-1)
        pos[:, b + 1] = pos[:, b] + BONE_MM * d
    return pos


def write_liex(path: Path, positions: np.ndarray) -> Path:
    """Write ``(T, J, 3)`` positions as a Lie-X text track (one frame per line), atomically."""
    lines = "\n".join(" ".join(f"{v:.4f}" for v in frame.ravel()) + " " for frame in positions) + "\n"
    return atomic_write(path, lambda tmp: tmp.write_text(lines))


def make_sessions(folder: Path, n: int, frames: int = 300, seed: int = 0, prefix: str = "syn") -> list[Path]:
    """``n`` synthetic mouse recordings ``folder/PREFIX_0000.txt`` ... (folder created)."""
    folder.mkdir(parents=True, exist_ok=True)
    return [write_liex(folder / f"{prefix}_{k:04d}.txt", synthetic_mouse(frames, seed + k)) for k in range(n)]
