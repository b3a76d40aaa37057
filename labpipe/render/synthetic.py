"""A synthetic animal and its video, for tests and the rendering benchmark.

The animal is a 15-joint tree (a spine of 9 joints, two 3-joint limbs)
that swims a slow figure of eight over a textured background, in pixels of
a ``width x height`` video at 25 fps. The video shows a dark body under the
joints, so an overlay drawn on it looks like one on a real recording; its
frames are MPEG-4 (``mp4v``), as a lab camera's export would be compressed.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from labpipe.session import Session
from labpipe.skeleton import Skeleton

SPINE = 9


def animal_skeleton() -> Skeleton:
    """A 15-joint tree in pixels: ``spine_0`` (head) .. ``spine_8`` (tail), two 3-joint limbs."""
    joints = [{"name": "spine_0"}] + [{"name": f"spine_{k}", "parent": f"spine_{k - 1}"} for k in range(1, SPINE)]
    for side in ("left", "right"):
        joints += [{"name": f"{side}_0", "parent": "spine_2"}, {"name": f"{side}_1", "parent": f"{side}_0"},
                   {"name": f"{side}_2", "parent": f"{side}_1"}]
    return Skeleton.from_dict({"name": "synthetic-15", "units": "px", "fps": 25.0, "joints": joints}, "<synthetic>")


def synthetic_session(n_frames: int = 300, size: tuple[int, int] = (1280, 1024), fps: float = 25.0) -> Session:
    """The animal's 2-D keypoints ``(T, 1, 15, 2)`` in pixels of a ``size`` video."""
    w, h = size
    t = np.arange(n_frames) / fps
    phase = 2.0 * np.pi * t / 12.0
    body = 0.08 * min(w, h)                     # px between spine joints * 8
    # Head path: a figure of eight around the centre; the spine trails behind along the path.
    lag = np.arange(SPINE) * 0.025
    ph = phase[:, None] - lag[None, :]
    x = w / 2 + 0.3 * w * np.sin(ph)
    y = h / 2 + 0.25 * h * np.sin(2.0 * ph)
    spine = np.stack([x, y], axis=-1)           # (T, 9, 2)
    heading = spine[:, 0] - spine[:, 1]
    heading /= np.maximum(np.linalg.norm(heading, axis=-1, keepdims=True), 1e-9)
    normal = np.stack([-heading[:, 1], heading[:, 0]], axis=-1)
    limbs = []
    for sign in (1.0, -1.0):
        swing = 0.3 * np.sin(2.0 * np.pi * 1.5 * t)[:, None]
        for k in range(1, 4):
            limbs.append(spine[:, 2] + sign * normal * (0.25 * body * k) - heading * (swing * body * 0.2 * k))
    kp = np.concatenate([spine, np.stack(limbs, axis=1)], axis=1)
    return Session(keypoints=kp[:, None], skeleton=animal_skeleton(), fps=fps, units="px")


def write_synthetic_video(path: str | Path, session: Session, size: tuple[int, int] = (1280, 1024),
                          seed: int = 0) -> Path:
    """Encode a video (``mp4v``) of ``session``'s animal: a dark body on a blurred noise floor."""
    path = Path(path)
    w, h = size
    rng = np.random.default_rng(seed)
    floor = cv2.GaussianBlur(rng.integers(60, 200, (h, w, 3), dtype=np.uint8), (0, 0), 4)
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), float(session.fps), (w, h))
    if not writer.isOpened():
        raise OSError(f"OpenCV cannot write mp4v video to {path}")
    bones = np.array(session.skeleton.bones, dtype=np.int64)
    try:
        for k in range(session.n_frames):
            frame = floor.copy()
            seg = np.rint(session.keypoints[k, 0][bones]).astype(np.int32)
            cv2.polylines(frame, seg, False, (30, 30, 35), 18, cv2.LINE_AA)
            writer.write(frame)
    finally:
        writer.release()
    return path
