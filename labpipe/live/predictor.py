"""Incremental forecasters for the live loop: one pose in, a forecast out.

The live loop hands every received pose, ``(I, J, D)`` in the session's
units (NaN for a joint the tracker lost), to a forecaster's :meth:`push`
and asks :meth:`forecast` for the poses of the next ``H`` model frames,
``(H, I, J, D)``. Three forecasters share that interface:

:class:`ModelForecaster`
    a trained bundle (HMR or any learned baseline). Each pose is turned into
    the bundle's model features **once**, when it arrives, and kept in a
    ring buffer of the last ``T_in`` frames; a forecast runs the network
    over that buffer (the HMR encoder reads the whole window at once, so
    the window itself is the model's work, not re-work) and maps the
    predicted features back to positions. For HMR three things keep the
    pose's path short: the encoder's per-frame terms (embedding, input
    term, first-step recurrent products: :meth:`labpipe.models.hmr.HMR.frame_terms`)
    are cached per frame; the encoder, which reads every window frame but
    the newest, runs *ahead* (:meth:`ModelForecaster.prepare`, called by the
    loop once a frame's messages are written) for the next window; and the
    decoder runs in NumPy (:class:`labpipe.models.hmr_numpy.HMRDecoderNumpy`),
    so a pose meets its features, the decoder and the decoding to positions.
:class:`KalmanForecaster`
    the constant-acceleration Kalman filter closed-loop tools use today,
    on joint positions, over the same kind of ring buffer (the filter's
    state after the window is a fixed linear map of it,
    :func:`labpipe.models.baselines.kalman_ca_weights`, so the offline
    scoring and the live loop use exactly the same predictor).
:class:`ObservedForecaster`
    no prediction: the pose just seen, repeated. Rules on it are what
    observed-pose triggering does.

Frame rates. A forecaster counts frames, not seconds: model frame ``t + h``
is ``h / fps`` seconds after frame ``t`` at the *model's* frame rate (the
bundle's ``fps``). A live source must deliver poses at that rate (a
replay faster than real time still steps one model frame per pose).

Missing joints. A forecast needs every joint of every frame in the window
(the networks were trained on complete frames); while any is missing
:meth:`forecast` returns ``None`` and the loop counts the frame as without
forecast, until ``T_in`` complete frames have passed again.
"""

from __future__ import annotations

import math
from typing import Protocol

import numpy as np
import torch
from numpy.typing import NDArray

from labpipe.bundle import Bundle, check_skeleton
from labpipe.errors import LabpipeError
from labpipe.live.chain import ChainOrder, params_positions, pose_params
from labpipe.live.score import KALMAN_MEASUREMENT_NOISE, KALMAN_PROCESS_NOISE, KALMAN_WINDOW
from labpipe.protocols.liex import body_frames, canonical_reference
from labpipe.skeleton import Skeleton

__all__ = [
    "Ring",
    "LiveForecaster",
    "ModelForecaster",
    "KalmanForecaster",
    "ObservedForecaster",
    "horizon_frames",
]


ArrayLikeRow = NDArray | float


def horizon_frames(horizon_ms: float, fps: float) -> int:
    """Model frames needed to reach ``horizon_ms`` (at least 1)."""
    return max(1, int(math.ceil(horizon_ms * fps / 1000.0 - 1e-9)))


class Ring:
    """The last ``n`` rows of a stream, always readable as one contiguous array.

    Every row is written twice, at ``i`` and ``i + n`` of a ``2n`` buffer,
    so the last ``n`` rows are the slice ``[head, head + n)``: reading the
    window costs no copy and no ``np.roll``.

    Parameters
    ----------
    n : int
        Window length (frames).
    shape : tuple
        Shape of one row (e.g. ``(I, D)`` model features of one frame).
    dtype
        Storage type (float32 for network inputs).
    """

    def __init__(self, n: int, shape: tuple[int, ...], dtype: np.dtype | type = np.float64) -> None:
        if n < 1:
            raise ValueError(f"ring length must be >= 1, got {n}")
        self.n = int(n)
        self._buf = np.full((2 * self.n,) + tuple(shape), np.nan, dtype=dtype)
        self._next = 0  # slot the next row goes to, in [0, n)
        self.count = 0  # rows pushed so far (saturates at no limit)

    def push(self, row: ArrayLikeRow) -> None:
        self._buf[self._next] = row
        self._buf[self._next + self.n] = row
        self._next = (self._next + 1) % self.n
        self.count += 1

    @property
    def full(self) -> bool:
        return self.count >= self.n

    def window(self) -> NDArray:
        """The last ``n`` rows, oldest first, ``(n, *shape)`` (a view: copy to keep)."""
        return self._buf[self._next : self._next + self.n]

    def last(self, k: int = 1) -> NDArray:
        """The last ``k <= n`` rows, oldest first."""
        return self._buf[self._next + self.n - k : self._next + self.n]

    def reset(self) -> None:
        self._buf[:] = np.nan
        self._next = 0
        self.count = 0


class LiveForecaster(Protocol):
    """What the live loop needs of a forecaster (module docstring)."""

    name: str
    horizon_s: NDArray[np.float64]  # (H,) seconds after the newest pose

    def push(self, pose: NDArray[np.float64]) -> None: ...

    def forecast(self) -> NDArray[np.float64] | None: ...

    def prepare(self) -> None:
        """Work for the next forecast that can be done before the next pose arrives (may do nothing)."""

    def reset(self) -> None: ...


class _CompleteCounter:
    """Frames since the last frame with a missing joint (so a window is complete when >= T_in)."""

    def __init__(self) -> None:
        self.run = 0

    def update(self, pose: NDArray[np.float64]) -> None:
        self.run = self.run + 1 if np.isfinite(pose).all() else 0


# --------------------------------------------------------------------------
# Frame codecs: pose -> model features of one frame, predicted features -> poses
# --------------------------------------------------------------------------


class _LiexCodec:
    """The ``liex_lie`` / ``liex_transport`` features (:mod:`labpipe.protocols.liex`), one frame at a time.

    Per frame: the reference's causal smoothing (fish: mean of the last 3
    raw frames, the first frame standing in for the frames before the
    recording, as :func:`labpipe.predict.encode_session` does), root-centring,
    then the bundle's rotation features. Decoding places the predicted
    posture at the last smoothed root position with the median bone lengths
    of the window (the protocol's choice: lengths from the observed frames).
    """

    def __init__(self, kind: str, species: str, n_ind: int, n_joints: int, t_in: int) -> None:
        from labpipe.protocols import liex as P

        self.kind = kind
        self.taps = P.SMOOTH_WINDOW if species == "fish" else 1
        self.chain = ChainOrder(P.parents(n_joints))
        # rotation_features: reference frames, all 3 components; transport_features: y and z
        self.frames, self.cols = ("reference", [0, 1, 2]) if kind == "liex_lie" else ("transport", [1, 2])
        self.raw = Ring(self.taps, (n_ind, n_joints, 3))
        self.lengths = Ring(t_in, (n_ind, n_joints))
        self.root = np.zeros((n_ind, 3))

    def _smooth(self, pose: NDArray[np.float64]) -> NDArray[np.float64]:
        """The newest smoothed pose ``(I, J, 3)``; also sets :attr:`root`."""
        if self.raw.count == 0:  # edge padding: the first frame fills the smoothing taps
            for _ in range(self.taps - 1):
                self.raw.push(pose)
        self.raw.push(pose)
        smooth = self.raw.window().mean(axis=0) if self.taps > 1 else np.asarray(pose, dtype=np.float64)
        self.root = smooth[:, 0].copy()
        return smooth

    def encode(self, pose: NDArray[np.float64]) -> NDArray[np.float64]:
        smooth = self._smooth(pose)
        params = np.array([pose_params(s - s[:1], self.chain, self.frames) for s in smooth])  # (I, J, 6)
        self.lengths.push(params[..., 3])
        return params[:, 1:, self.cols].reshape(len(smooth), -1)  # (I, F), rotation_/transport_features

    def decode(self, feats: NDArray[np.float64]) -> NDArray[np.float64]:
        """``(H, I, F)`` features -> ``(H, I, J, 3)`` positions."""
        lengths = _window_median(self.lengths.window())  # (I, J)
        h, i, _ = feats.shape
        params = np.zeros((h, i, len(self.chain.parents), 6))
        params[:, :, 1:, self.cols] = feats.reshape(h, i, -1, len(self.cols))
        params[:, :, 1:, 3] = lengths[None, :, 1:]
        return params_positions(params, self.chain) + self.root[None, :, None, :]

    def reset(self) -> None:
        self.raw.reset()
        self.lengths.reset()


def _window_median(rows: NDArray[np.float64]) -> NDArray[np.float64]:
    """``np.median(rows, axis=0)`` for a window of finite rows, in two NumPy calls instead of a dozen."""
    n = len(rows)
    k = n // 2
    if n % 2:
        return np.partition(rows, k, axis=0)[k]
    return np.partition(rows, (k - 1, k), axis=0)[k - 1 : k + 1].mean(axis=0)


class _CanonicalCodec(_LiexCodec):
    """The ``liex_canonical`` features, one frame at a time (:mod:`labpipe.predict`).

    Per frame, from that frame only: the first bone's yaw and pitch, and the
    transport rotations of the other bones in the frame's own heading frame
    (:func:`labpipe.protocols.liex.canonical_frame_features`). The yaw is
    unwrapped as it arrives (the previous unwrapped yaw plus the wrapped
    step, which is what ``np.unwrap`` does over a sequence) and kept in
    float64 beside the float32 features; a forecast makes it relative to the
    window's reference frame (``ref`` from the window's end: -2 in current
    bundles, :data:`labpipe.protocols.liex.CANONICAL_REFERENCE`; one
    subtraction over the window), and decoding adds that frame's yaw back.
    """

    def __init__(self, species: str, n_ind: int, n_joints: int, t_in: int, ref: int = -1) -> None:
        super().__init__("liex_transport", species, n_ind, n_joints, t_in)
        if ref not in (-1, -2):
            raise LabpipeError(f"this labpipe reads canonical features relative to window frame -1 or -2, not {ref}")
        self.ref = ref
        self.yaw = Ring(t_in, (n_ind,))
        # per individual, from its last frame with a yaw (a missing first bone leaves a NaN frame, not a NaN future)
        self._last_wrapped: list[float | None] = [None] * n_ind
        self._last_unwrapped = [math.nan] * n_ind
        self.anchor = np.full(n_ind, np.nan)  # each individual's first yaw: cached model terms are relative to it

    def encode(self, pose: NDArray[np.float64]) -> NDArray[np.float64]:
        # Plain floats per individual: a handful of NumPy calls per frame instead of ~30 (each of
        # which costs more than its arithmetic here, and more again when the loop has slept).
        smooth = self._smooth(pose)
        n_ind = len(smooth)
        out = np.empty((n_ind, 2 + 2 * (len(self.chain.parents) - 2)))
        lengths = np.empty((n_ind, len(self.chain.parents)))
        psis = []
        for i, s in enumerate(smooth.tolist()):
            ox, oy, oz = s[0]
            rel = [(x - ox, y - oy, z - oz) for x, y, z in s]
            dx, dy, dz = rel[1]
            psi, theta = math.atan2(dy, dx), math.atan2(dz, math.hypot(dx, dy))  # liex.heading_pitch
            cp, sp, ct, st = math.cos(psi), math.sin(psi), math.cos(theta), math.sin(theta)
            # B^T x_k with B = liex.body_frames(psi, theta): the body in its heading frame
            body = [(cp * ct * x + sp * ct * y + st * z, -sp * x + cp * y, -cp * st * x - sp * st * y + ct * z)
                    for x, y, z in rel]
            params = pose_params(body, self.chain, "transport")  # (J, 6)
            lengths[i] = params[:, 3]
            out[i, 0], out[i, 1] = psi, theta
            out[i, 2:] = params[2:, 1:3].ravel()
            psis.append(psi)
        self.lengths.push(lengths)
        self._unwrap(psis)
        return out

    def _unwrap(self, psi: list[float]) -> None:
        """Push the unwrapped yaw of each individual (:func:`labpipe.protocols.liex.unwrap_yaw`, one frame at a time)."""
        row = []
        for i, now in enumerate(psi):
            before = self._last_wrapped[i]
            if now != now:  # NaN: this frame has no yaw; the next one continues from the last that had
                row.append(math.nan)
                continue
            if before is None:
                unwrapped = now
                self.anchor[i] = now
            else:
                d = now - before
                step = (d + math.pi) % (2 * math.pi) - math.pi  # as np.mod: the sign of the divisor
                if step == -math.pi and d > 0:  # np.unwrap keeps a step of exactly +pi as +pi
                    step = math.pi
                unwrapped = self._last_unwrapped[i] + step
            self._last_wrapped[i] = now
            self._last_unwrapped[i] = unwrapped
            row.append(unwrapped)
        self.yaw.push(row)

    def ref_yaw(self) -> NDArray[np.float64]:
        """``(I,)`` unwrapped yaw of the current window's reference frame."""
        return self.yaw.last(-self.ref)[0]

    def window(self, feats: NDArray[np.float32]) -> NDArray[np.float32]:
        """The network input: the window with its yaw made relative to the reference frame."""
        out = feats.copy()
        yaw = self.yaw.window()  # (T, I) float64
        out[:, :, 0] = yaw - self.ref_yaw()
        return out

    def decode(self, feats: NDArray[np.float64]) -> NDArray[np.float64]:
        lengths = _window_median(self.lengths.window())  # (I, J)
        h, i, _ = feats.shape
        params = np.zeros((h, i, len(self.chain.parents), 6))
        params[:, :, 2:, 1:3] = feats[..., 2:].reshape(h, i, -1, 2)
        params[:, :, 1:, 3] = lengths[None, :, 1:]
        frames = body_frames(feats[..., 0] + self.ref_yaw()[None], feats[..., 1])  # (H, I, 3, 3)
        # the body drawn with its first bone on +x, turned into the world by its heading frame
        return params_positions(params, self.chain, root_rotation=frames) + self.root[None, :, None, :]

    def reset(self) -> None:
        super().reset()
        self.yaw.reset()
        n_ind = len(self._last_wrapped)
        self._last_wrapped = [None] * n_ind
        self._last_unwrapped = [math.nan] * n_ind
        self.anchor = np.full(n_ind, np.nan)


class _SessionLieCodec:
    """The ``session_lie`` features (:mod:`labpipe.features`), one frame at a time.

    Per frame: inverse kinematics in transport frames gives the bone
    rotations; the root's displacement since the previous frame is the
    travel. Decoding integrates the predicted displacements from the newest
    root position and runs forward kinematics with the median bone lengths
    of the window (the fitted session's lengths are the median over the
    whole recording, which a live loop does not have).
    """

    def __init__(self, bundle: Bundle, n_ind: int, n_joints: int, t_in: int) -> None:
        from labpipe.features import LieFeatures

        self.lf = LieFeatures.from_dict(bundle.features)
        self.chain = ChainOrder(self.lf.parents)
        self.lengths = Ring(t_in, (n_ind, n_joints))
        self.prev_root: NDArray[np.float64] | None = None
        self.root = np.zeros((n_ind, len(self.lf.roots), self.lf.dims))

    def encode(self, pose: NDArray[np.float64]) -> NDArray[np.float64]:
        lf = self.lf
        xyz = pose if lf.dims == 3 else np.concatenate([pose, np.zeros(pose.shape[:-1] + (1,))], axis=-1)
        params = np.stack([pose_params(p, self.chain) for p in xyz])  # (I, J, 6), transport frames
        root = params[:, lf.roots, 3 : 3 + lf.dims]  # (I, R, D)
        vel = np.zeros_like(root) if self.prev_root is None else root - self.prev_root
        self.prev_root = root
        self.root = root
        self.lengths.push(params[..., 3])
        rot = params[:, lf.bones][..., lf.components]
        raw = np.concatenate([vel.reshape(len(pose), -1), rot.reshape(len(pose), -1)], axis=-1)
        return lf.normalize(raw)

    def decode(self, feats: NDArray[np.float64]) -> NDArray[np.float64]:
        lengths = _window_median(self.lengths.window())  # (I, J)
        pos = self.lf.decode(np.swapaxes(feats, 0, 1), self.root, lengths)  # (I, H, J, D)
        return np.swapaxes(pos, 0, 1)

    def reset(self) -> None:
        self.lengths.reset()
        self.prev_root = None


def _codec(bundle: Bundle, skeleton: Skeleton, n_ind: int, t_in: int, source: str):
    kind = bundle.features.get("kind")
    if kind == "liex_canonical":
        return _CanonicalCodec(bundle.features["species"], n_ind, skeleton.n_joints, t_in,
                               canonical_reference(bundle.features))
    if kind in ("liex_lie", "liex_transport"):
        return _LiexCodec(kind, bundle.features["species"], n_ind, skeleton.n_joints, t_in)
    if kind == "session_lie":
        return _SessionLieCodec(bundle, n_ind, skeleton.n_joints, t_in)
    if kind == "h36m_expmap":
        raise LabpipeError(
            f"{source}: this model reads Human3.6M exponential maps, which a live pose stream does not carry; "
            "train a model on keypoint sessions (protocol 'sessions') for live use"
        )
    raise LabpipeError(f"{source}: this labpipe cannot run models with features of kind {kind!r} live")


class ModelForecaster:
    """A trained bundle, fed one pose at a time (module docstring).

    Parameters
    ----------
    bundle : Bundle
        From :func:`labpipe.bundle.load_bundle`.
    skeleton : Skeleton
        The live stream's skeleton; refused unless it is the bundle's.
    horizon_ms : float
        Furthest lead time the rules need; the network decodes
        ``ceil(horizon_ms * fps / 1000)`` frames and no more.
    n_individuals : int
        Animals per pose (each is forecast independently, batched).
    source : str
        Name used in error messages (the bundle path).
    threads : int
        torch intra-op threads for the forward pass (1 keeps the loop's
        latency steady on a small machine).
    """

    def __init__(self, bundle: Bundle, skeleton: Skeleton, horizon_ms: float, n_individuals: int = 1,
                 source: str = "<bundle>", threads: int = 1) -> None:
        check_skeleton(bundle, skeleton.to_toml(), source)
        self.name = bundle.kind
        self.t_in = int(bundle.experiment.get("windows", {}).get("input", 50))
        self.fps = float(bundle.fps)
        self.horizon = horizon_frames(horizon_ms, self.fps)
        self.horizon_s = np.arange(1, self.horizon + 1) / self.fps
        self.codec = _codec(bundle, skeleton, n_individuals, self.t_in, source)
        torch.set_num_threads(max(1, int(threads)))
        self.model = bundle.build("cpu")
        for p in self.model.parameters():
            p.requires_grad_(False)
        self.feats: Ring | None = None
        self.last_features: NDArray[np.float32] | None = None
        self.complete = _CompleteCounter()
        self.canonical = isinstance(self.codec, _CanonicalCodec)
        # HMR: per-frame encoder terms cached as frames arrive (HMR.frame_terms), the encoder run ahead
        # (prepare) and the decoder in NumPy (labpipe.models.hmr_numpy)
        self.cache_terms = hasattr(self.model, "frame_terms")
        self.terms: Ring | None = None
        self._prepared: tuple[int, tuple[NDArray[np.float32], ...]] | None = None  # (feats.count, encoder states)
        # the encoder's input must not depend on the newest frame (canonical features: yaw reference -2)
        self.can_prepare = self.cache_terms and (not self.canonical or self.codec.ref == -2)
        if self.cache_terms:
            from labpipe.models.hmr_numpy import HMRDecoderNumpy

            self.decoder = HMRDecoderNumpy(self.model)
            # The terms are affine in the frame (linear layers, no nonlinearity): read the map off the
            # network once, at 0 and at each unit vector, and apply it per frame as one small product
            # (microseconds, where the torch call costs ~0.1 ms).
            d = self.model.input_size
            with torch.inference_mode():
                basis = torch.cat([torch.zeros(1, d), torch.eye(d)])[:, None]  # (D + 1, 1, D)
                t = self.model.frame_terms(basis)[:, 0].double().numpy()  # (D + 1, 30 H)
            self._terms_bias = t[0]
            self._terms_map = t[1:] - t[0]  # (D, 30 H)
            self._yaw_terms = self._terms_map[0].astype(np.float32)  # the part along the yaw input (canonical)

    def push(self, pose: NDArray[np.float64]) -> None:
        """Add the newest pose ``(I, J, D)``; its features (and the model's per-frame terms) are computed here, once."""
        self.complete.update(pose)
        f = self.codec.encode(pose)
        if self.feats is None:
            self.feats = Ring(self.t_in, f.shape, np.float32)
        self.feats.push(f)
        if self.cache_terms:
            row = f.astype(np.float64)
            if self.canonical:
                row[:, 0] = self.codec.yaw.last()[0] - self.codec.anchor  # window-relative later, by a shift
            t = (self._terms_bias + row @ self._terms_map).astype(np.float32)  # (I, 30 H)
            if self.terms is None:
                self.terms = Ring(self.t_in, t.shape, np.float32)
            self.terms.push(t)

    def _encode(self, terms: NDArray[np.float32], ref_yaw: NDArray[np.float64] | None) -> tuple[NDArray[np.float32], ...]:
        """HMR's encoder over a window of cached terms ``(K, I, 30 H)``; ``ref_yaw`` (canonical) is the reference frame's yaw."""
        terms = np.swapaxes(terms, 0, 1)  # (I, K, 30 H)
        if ref_yaw is not None:
            # the model sees yaw - reference yaw: terms are affine in the input, so shift them
            shift = (ref_yaw - self.codec.anchor).astype(np.float32)  # (I,)
            terms = terms - shift[:, None, None] * self._yaw_terms
        with torch.inference_mode():
            states = self.model.encode_terms(torch.from_numpy(np.ascontiguousarray(terms)))
        return tuple(s.numpy() for s in states)

    def prepare(self) -> None:
        """Run the encoder for the *next* frame's forecast now, while the loop waits for that frame.

        HMR's encoder reads frames ``0 .. T_in - 2`` of the window; the
        newest frame only starts the decoder. So once frame ``t`` is in, the
        encoder input of frame ``t + 1``'s window is known in full (for
        canonical features, whose yaw is relative to the window's frame -2,
        including its yaw), and :meth:`forecast` after the next
        :meth:`push` then runs only the decoder. Does nothing for other
        models, for canonical bundles relative to frame -1 (older bundles),
        or while the frames are incomplete; a prepared state is used only
        if exactly one pose was pushed since.
        """
        self._prepared = None
        if not self.can_prepare or self.feats is None or self.complete.run < self.t_in - 1:
            return
        ref = self.codec.yaw.last()[0] if self.canonical else None  # the next window's frame -2: this one
        self._prepared = (self.feats.count, self._encode(self.terms.last(self.t_in - 1), ref))

    def forecast(self) -> NDArray[np.float64] | None:
        """``(H, I, J, D)`` poses at ``horizon_s`` after the newest pose, or ``None`` (module docstring)."""
        if self.feats is None or self.complete.run < self.t_in:
            return None
        if self.cache_terms:
            ref = self.codec.ref_yaw() if self.canonical else None
            if self._prepared is not None and self._prepared[0] == self.feats.count - 1:
                states = self._prepared[1]
            else:
                states = self._encode(self.terms.window()[:-1], ref)
            last = self.feats.last()[0].copy()  # (I, F): the decoder's first input
            if self.canonical:
                last[:, 0] = self.codec.yaw.last()[0] - ref
            pred = self.decoder(*states, last, self.horizon)
        else:
            win = self.feats.window()  # (T, I, F)
            if self.canonical:  # window-relative yaw
                win = self.codec.window(win)
            window = torch.from_numpy(np.ascontiguousarray(np.swapaxes(win, 0, 1)))  # (I, T, F)
            with torch.inference_mode():
                pred = self.model(window, self.horizon).numpy()  # (I, H, F)
        self.last_features = np.swapaxes(pred, 0, 1)  # (H, I, F), the model's own outputs
        return self.codec.decode(self.last_features.astype(np.float64))

    def reset(self) -> None:
        self.codec.reset()
        self.feats = None
        self.terms = None
        self._prepared = None
        self.complete = _CompleteCounter()


class KalmanForecaster:
    """Constant-acceleration Kalman filter on every joint coordinate (module docstring).

    Parameters
    ----------
    fps : float
        Frame rate of the stream; the filter steps one frame per pose.
    horizon_ms : float
        Furthest lead time needed.
    window : int
        Frames the filter runs over.
    process_noise, measurement_noise : float
        ``q`` (session units² per frame⁵, white-noise jerk) and ``r``
        (session units², tracking noise variance); see
        :class:`labpipe.models.baselines.KalmanCA`. The defaults are the
        offline scoring's (:func:`labpipe.live.score.kalman_forecast`: tuned
        on a training mouse, mm at 25 fps), so live and offline Kalman
        triggers are the same predictor.
    """

    def __init__(self, fps: float, horizon_ms: float, window: int = KALMAN_WINDOW,
                 process_noise: float = KALMAN_PROCESS_NOISE, measurement_noise: float = KALMAN_MEASUREMENT_NOISE) -> None:
        from labpipe.models.baselines import kalman_ca_weights

        self.name = "kalman"
        self.fps = float(fps)
        self.t_in = int(window)
        self.horizon = horizon_frames(horizon_ms, self.fps)
        self.horizon_s = np.arange(1, self.horizon + 1) / self.fps
        m = kalman_ca_weights(self.t_in, process_noise, measurement_noise)  # (3, T)
        tau = np.arange(1, self.horizon + 1, dtype=np.float64)
        coeff = np.stack([np.ones_like(tau), tau, 0.5 * tau * tau], axis=1)  # (H, 3)
        self.weights = coeff @ m  # (H, T): forecast = weights @ window, per coordinate
        self.positions: Ring | None = None
        self.complete = _CompleteCounter()

    def push(self, pose: NDArray[np.float64]) -> None:
        self.complete.update(pose)
        if self.positions is None:
            self.positions = Ring(self.t_in, pose.shape)
        self.positions.push(pose)

    def forecast(self) -> NDArray[np.float64] | None:
        if self.positions is None or self.complete.run < self.t_in:
            return None
        win = self.positions.window()  # (T, I, J, D)
        return (self.weights @ win.reshape(self.t_in, -1)).reshape((self.horizon,) + win.shape[1:])  # (H, I, J, D)

    def prepare(self) -> None:
        """Nothing to prepare: a forecast is one small product."""

    def reset(self) -> None:
        self.positions = None
        self.complete = _CompleteCounter()


class ObservedForecaster:
    """No prediction: the newest pose stands for every horizon (observed-pose triggering)."""

    def __init__(self, fps: float, horizon_ms: float = 0.0) -> None:
        self.name = "observed"
        self.fps = float(fps)
        self.horizon = horizon_frames(horizon_ms, self.fps)
        self.horizon_s = np.arange(1, self.horizon + 1) / self.fps
        self._last: NDArray[np.float64] | None = None

    def push(self, pose: NDArray[np.float64]) -> None:
        self._last = pose

    def forecast(self) -> NDArray[np.float64] | None:
        if self._last is None or not np.isfinite(self._last).all():
            return None
        return np.broadcast_to(self._last, (self.horizon,) + self._last.shape)

    def prepare(self) -> None:
        """Nothing to prepare."""

    def reset(self) -> None:
        self._last = None
