"""HMR's decoder in NumPy, for one forecast at a time in the live loop.

At batch 1 the residual LSTM decoder of :class:`labpipe.models.hmr.HMR` is
a few dozen tiny tensor operations per predicted frame, and torch's
per-operation dispatch costs more than their arithmetic: measured on the
2-core benchmark machine, five frames of the mouse-size decoder take
~0.86 ms in torch and ~0.36 ms here when the loop has slept 10 ms between
calls (as a 100 Hz loop does; ~0.2 and ~0.15 ms back to back).
:class:`HMRDecoderNumpy` evaluates the same equations (the module
docstring of :mod:`labpipe.models.hmr`, "Decoder") with each layer's two
weight matrices stacked, so that a layer's step is one matrix product and
five ufuncs. Evaluation only: no dropout, no gradients; a test pins it to
the torch decoder to float32 rounding.

Shapes: ``B`` batch (individuals in the live loop), ``K`` encoder frames,
``D`` values per frame, ``H`` hidden size; float32 throughout.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from scipy.special import expit

__all__ = ["HMRDecoderNumpy"]

F32 = NDArray[np.float32]


def _np(t) -> F32:
    return np.ascontiguousarray(t.detach().cpu().numpy(), dtype=np.float32)


class HMRDecoderNumpy:
    """The decoder of a built :class:`~labpipe.models.hmr.HMR`, as NumPy arrays.

    Parameters
    ----------
    model : HMR
        Its decoder and output weights are copied (later changes to the
        module are not seen).

    Notes
    -----
    Per layer, ``[x; h] @ [W_ih; W_hh]^T + (b_ih + b_hh)`` gives the four
    pre-activations in torch's ``LSTMCell`` order ``(i, f, g, o)``; then
    ``c' = σ(f) c + σ(i) tanh(g)`` and ``h' = σ(o) tanh(c')``.
    """

    def __init__(self, model) -> None:
        self.hidden_size = int(model.hidden_size)
        self.input_size = int(model.input_size)
        self.layers = [(np.ascontiguousarray(np.concatenate([_np(c.weight_ih).T, _np(c.weight_hh).T], axis=0)),
                        _np(c.bias_ih) + _np(c.bias_hh)) for c in model.decoder]  # ((D or H) + H, 4H), (4H,)
        self.w_out = np.ascontiguousarray(_np(model.out.weight).T)  # (H, D)
        self.b_out = _np(model.out.bias)

    def __call__(self, h: F32, c: F32, g: F32, cg: F32, last: F32, horizon: int) -> F32:
        """:meth:`HMR._decode`: the encoder's final states and the newest frame -> ``(B, horizon, D)``.

        Parameters
        ----------
        h, c : ndarray
            ``(B, K, H)`` final frame states of the encoder.
        g, cg : ndarray
            ``(B, H)`` final global states.
        last : ndarray
            ``(B, D)`` the newest observed frame (the decoder's first input).
        horizon : int
            Frames to predict.
        """
        hd = self.hidden_size
        # layer 1 starts from the mean frame state, layers 2..L from the global state
        states = [(h.mean(axis=1, dtype=np.float32), c.mean(axis=1, dtype=np.float32))]
        states += [(g, cg)] * (len(self.layers) - 1)
        y = np.ascontiguousarray(last, dtype=np.float32)
        out = np.empty((y.shape[0], horizon, self.input_size), dtype=np.float32)
        for t in range(horizon):
            inp = y
            for k, (w, b) in enumerate(self.layers):
                hs, cs = states[k]
                pre = np.concatenate([inp, hs], axis=1) @ w
                pre += b
                sg = expit(pre)
                cs = sg[:, hd : 2 * hd] * cs + sg[:, :hd] * np.tanh(pre[:, 2 * hd : 3 * hd])
                hs = sg[:, 3 * hd :] * np.tanh(cs)
                states[k] = (hs, cs)
                inp = hs
            y = inp @ self.w_out + self.b_out + y  # residual: the network predicts the velocity
            out[:, t] = y
        return out
