r"""Hierarchical Motion Recurrent network (HMR), Liu, Wu, Jin et al., CVPR 2019.

HMR is a sequence-to-sequence forecaster whose *encoder* is not a chain of
recurrent steps over time but a sentence-state LSTM: every observed frame
has its own state, and all frames are refined *together*, in parallel, for
``N`` recurrent steps. At each step a frame exchanges information with its
temporal neighbours (local motion context) and with one sequence-level
state (global motion context). The *decoder* is an ordinary stacked LSTM,
initialised from the encoder's summary, that predicts one frame at a time
and feeds each prediction back as its next input.

Notation and shapes
-------------------
``B`` batch, ``K = T_in - 1`` encoder frames (the frames ``0 .. T_in - 2``),
``D`` values per frame (12 for the mouse, 60 for the fish, 54 for H3.6M),
``H`` hidden size, ``w`` context window, ``N`` recurrent steps, ``L``
decoder layers. Vectors below are per batch element; the code carries a
leading ``B``. ``σ`` is the logistic sigmoid, ``⊙`` the element-wise product.
``drop`` is dropout with probability ``dropout``, active only in training
mode.

Encoder, initialisation (``x_k`` is ``(D,)``, everything else ``(H,)``)::

    e_k     = drop(W_e x_k + b_e)                              k = 1..K
    h_k^0   = c_k^0 = e_k
    g^0     = mean_k h_k^0 ,   c_g^0 = mean_k c_k^0

Encoder, recurrent step ``n = 1..N``. Every quantity on the right-hand side
is from step ``n-1``, so all K frames and the global state update in
parallel. Neighbour sums over the context window, zero-padded at the ends
(any ``w >= 1``; a frame near an end simply has fewer neighbours)::

    h_k^←  = Σ_{s=1..w} h_{k-s}^{n-1} ,   h_k^→ = Σ_{s=1..w} h_{k+s}^{n-1}
    c_k^←  = Σ_{s=1..w} c_{k-s}^{n-1} ,   c_k^→ = Σ_{s=1..w} c_{k+s}^{n-1}

Frame (local) update. Each of the six gates and the candidate has its own
weights; ``ξ_k = [h_k^{n-1}; h_k^←; h_k^→]`` is ``(3H,)``, ``W_γ`` is
``H × 3H``, ``Z_γ`` and ``X_γ`` are ``H × H``::

    γ_k  = σ(W_γ ξ_k + Z_γ g^{n-1} + X_γ e_k + b_γ)      γ ∈ {f, l, r, q, i, o}
    u_k  = tanh(W_u ξ_k + Z_u g^{n-1} + X_u e_k + b_u)   (input candidate)
    c_k^n = l_k ⊙ c_k^← + r_k ⊙ c_k^→ + f_k ⊙ c_k^{n-1}
            + q_k ⊙ c_g^{n-1} + i_k ⊙ u_k
    h_k^n = o_k ⊙ tanh(c_k^n)

``f, l, r, q`` are the forget gates on the frame's own, left, right and
global cells, ``i`` the input gate, ``o`` the output gate. With
``local_gate_softmax=True`` the five cell-mixing gates ``(f, l, r, q, i)``
are additionally normalised with a softmax across the five (the
sentence-state LSTM's choice), which keeps ``c_k`` a convex combination and
bounded over many steps; the default keeps the paper's independent sigmoids.
(With sigmoids the five terms can grow the cell by about ``(2w + 3) / 2``
per step: harmless at the default ``N = 3, w = 1``, where ``|c|`` stays
near 1, but at ``N = 10`` or wide windows ``|c|`` reaches 10²–10⁶ and
saturates ``tanh``; use ``local_gate_softmax=True`` there.)

Global (sequence-level) update, again from step ``n-1`` states only::

    h̄      = mean_k h_k^{n-1}
    f̂_k    = σ(Z_fk g^{n-1} + U_fk h_k^{n-1} + b_fk)          k = 1..K
    f̂_g    = σ(Z_fg g^{n-1} + U_fg h̄ + b_fg)
    o_g    = σ(Z_og g^{n-1} + U_og h̄ + b_og)
    (a_1, ..., a_K, a_g) = softmax(f̂_1, ..., f̂_K, f̂_g)     per hidden unit,
                                                              across the K+1
    c_g^n  = Σ_k a_k ⊙ c_k^{n-1} + a_g ⊙ c_g^{n-1}
    g^n    = o_g ⊙ tanh(c_g^n)

By default the softmax reads the sigmoid gate values, as the paper and the
sentence-state LSTM write it; ``softmax_input="logit"`` feeds it the
pre-activations instead (a sharper, attention-like pooling). Between steps
(not after the last) the frame hidden states ``h_k^n`` are passed through
``drop`` (training only); cells and the global state are not dropped.

Decoder (``L`` stacked LSTM layers of width ``H``; ``y_0`` is the last
observed frame ``x_{T_in - 1}``)::

    layer 1 : hidden ← mean_k h_k^N ,  cell ← mean_k c_k^N
    layers 2..L : hidden ← g^N ,       cell ← c_g^N
    s_t     = LSTM(y_t, s_{t-1})                     t = 0 .. horizon-1
    y_{t+1} = W_o s_t^{top} + b_o + y_t              (residual: a velocity)

and the forecast is ``(y_1, ..., y_horizon)``, ``(B, horizon, D)``.

Implementation
--------------
All seven local pre-activations (six gates and the candidate) come from
three fused matrix products: the input term ``X e_k + b`` (``H → 7H``) once
per forward, the global term ``Z g`` together with the three global gates'
``Z`` (``H → 10H``) once per step on ``(B, H)``, and the recurrent term
``W ξ_k`` (``3H → 7H``) once per step for all frames at once. Neighbour
sums use a zero-padded cumulative sum (a shifted slice for ``w = 1``), so
no Python loop runs over frames; the only loops are over the ``N``
recurrent steps and the decoder's output frames.

Defaults
--------
``hidden_size=100``, ``recurrent_steps=3``, ``context_window=1``,
``dropout=0.1`` are the reference's later configuration (generation B:
hidden 100, 3 steps, keep probability 0.9). The earlier configuration
(hidden 300, 10 steps, no dropout) is available through the arguments; it
costs about 30 times more encoder arithmetic per forward.

Deliberate differences from the reference code (see
``docs/hmr-reference.md`` §4, §8): the embedded input enters every gate and
the candidate; every gate has its own weights (no shared input/output gate,
no redundant duplicate of the self-weights); the frame gates of the global
update are softmax-normalised; any context window works; dropout is off in
evaluation mode; the decoder's hidden and cell states get the roles their
names say.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from labpipe.models.registry import Forecaster

__all__ = ["HMR", "neighbour_sums"]

_N_LOCAL = 7  # f, l, r, q, i, o gates and the u candidate
_N_MIX = 5  # f, l, r, q, i: the gates that mix cells into c_k


def neighbour_sums(x: torch.Tensor, window: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Sums of the ``window`` previous and next frames, zero-padded at the ends.

    Parameters
    ----------
    x : Tensor
        ``(B, K, C)`` per-frame features.
    window : int
        ``w >= 1``; may exceed ``K`` (then every frame sees all the others on
        each side that exist).

    Returns
    -------
    left, right : Tensor
        ``(B, K, C)`` each: ``left[:, k] = Σ_{s=1..w} x[:, k-s]`` and
        ``right[:, k] = Σ_{s=1..w} x[:, k+s]``, where out-of-range frames
        count as zero.
    """
    if window < 1:
        raise ValueError(f"context window must be >= 1, got {window}")
    k = x.shape[1]
    w = window
    xp = F.pad(x, (0, 0, w, w))  # (B, K + 2w, C); xp[:, j] = x[:, j - w]
    if w == 1:
        return xp[:, 0:k], xp[:, 2 : k + 2]
    # cs[:, j] = Σ_{i < j} xp[:, i], so a window sum is a difference of two slices.
    cs = F.pad(xp, (0, 0, 1, 0)).cumsum(dim=1)  # (B, K + 2w + 1, C)
    left = cs[:, w : w + k] - cs[:, 0:k]
    right = cs[:, 2 * w + 1 : 2 * w + 1 + k] - cs[:, w + 1 : w + 1 + k]
    return left, right


class HMR(Forecaster):
    """Hierarchical Motion Recurrent network: S-LSTM encoder, residual LSTM decoder.

    Parameters
    ----------
    input_size : int
        ``D``, values per frame.
    hidden_size : int
        ``H``, width of the frame, global and decoder states (default 100).
    recurrent_steps : int
        ``N``, encoder refinement steps (default 3).
    context_window : int
        ``w``, neighbours on each side that a frame reads (default 1; any
        ``w >= 1``).
    dropout : float
        Dropout probability on the embedded frames and on the frame hidden
        states between encoder steps; training mode only (default 0.1).
    decoder_layers : int
        ``L``, stacked decoder LSTM layers (default 2).
    softmax_input : {"gate", "logit"}
        What the softmax of the global update normalises across frames: the
        sigmoid gate values (paper, default) or their pre-activations.
    local_gate_softmax : bool
        Also softmax-normalise the five cell-mixing local gates across the
        five (default False: independent sigmoids, as in the paper).
    output_init : {"uniform", "zero"}
        Output layer ``W_o, b_o`` initialised ``U(-0.04, 0.04)`` (reference,
        default) or to zero: the untrained model is then exactly
        zero-velocity and gradients still reach every weight (through ``W_o``).

    Notes
    -----
    The module docstring lists every equation. ``forward`` needs
    ``T_in >= 2``: one frame for the encoder and the last for the decoder.
    """

    kind = "hmr"
    trainable = True
    min_observed = 2

    def __init__(
        self,
        input_size: int,
        hidden_size: int = 100,
        recurrent_steps: int = 3,
        context_window: int = 1,
        dropout: float = 0.1,
        decoder_layers: int = 2,
        softmax_input: str = "gate",
        local_gate_softmax: bool = False,
        output_init: str = "uniform",
    ) -> None:
        super().__init__(input_size)
        hidden_size, recurrent_steps = int(hidden_size), int(recurrent_steps)
        context_window, decoder_layers = int(context_window), int(decoder_layers)
        dropout = float(dropout)
        if hidden_size < 1:
            raise ValueError(f"hidden_size must be >= 1, got {hidden_size}")
        if recurrent_steps < 1:
            raise ValueError(f"recurrent_steps must be >= 1, got {recurrent_steps}")
        if context_window < 1:
            raise ValueError(f"context_window must be >= 1, got {context_window}")
        if decoder_layers < 1:
            raise ValueError(f"decoder_layers must be >= 1, got {decoder_layers}")
        if not 0.0 <= dropout < 1.0:
            raise ValueError(f"dropout must be in [0, 1), got {dropout}")
        if output_init not in ("uniform", "zero"):
            raise ValueError(f"output_init must be 'uniform' or 'zero', got {output_init!r}")
        if softmax_input not in ("gate", "logit"):
            raise ValueError(f"softmax_input must be 'gate' or 'logit', got {softmax_input!r}")
        self.config.update(
            hidden_size=hidden_size,
            recurrent_steps=recurrent_steps,
            context_window=context_window,
            dropout=dropout,
            decoder_layers=decoder_layers,
            softmax_input=str(softmax_input),
            local_gate_softmax=bool(local_gate_softmax),
            output_init=str(output_init),
        )
        self.output_init = output_init
        self.hidden_size = hidden_size
        self.recurrent_steps = recurrent_steps
        self.context_window = context_window
        self.decoder_layers = decoder_layers
        self.softmax_input = softmax_input
        self.local_gate_softmax = bool(local_gate_softmax)

        h, d = hidden_size, self.input_size
        self.embed = nn.Linear(d, h)  # W_e, b_e
        # Local pre-activations, blocks [f, l, r, q, i, o, u] of H rows each.
        self.local_x = nn.Linear(h, _N_LOCAL * h)  # X_γ e_k + b_γ
        self.local_h = nn.Parameter(torch.empty(_N_LOCAL * h, 3 * h))  # W_γ [h; h←; h→]
        # Z for the 7 local blocks and the 3 global gates [f̂_k, f̂_g, o_g].
        self.global_z = nn.Parameter(torch.empty((_N_LOCAL + 3) * h, h))
        self.global_frame = nn.Linear(h, h)  # U_fk h_k + b_fk
        self.global_mean = nn.Linear(h, 2 * h)  # [U_fg; U_og] h̄ + [b_fg; b_og]
        self.drop = nn.Dropout(dropout)
        self.decoder = nn.ModuleList(
            [nn.LSTMCell(d if layer == 0 else h, h) for layer in range(decoder_layers)]
        )
        self.out = nn.Linear(h, d)  # W_o, b_o
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """Initialise the weights.

        Embedding and output layer ``U(-0.04, 0.04)`` as in the reference
        (the small output layer makes the untrained residual decoder start
        close to a zero-velocity forecast; ``output_init="zero"`` zeroes it,
        so that training starts from exactly zero-velocity); gate weights and biases
        ``U(-1/sqrt(H), 1/sqrt(H))``, the usual LSTM scale.
        """
        bound = 1.0 / math.sqrt(self.hidden_size)
        for p in (self.local_h, self.global_z):
            nn.init.uniform_(p, -bound, bound)
        for lin in (self.local_x, self.global_frame, self.global_mean):
            nn.init.uniform_(lin.weight, -bound, bound)
            nn.init.uniform_(lin.bias, -bound, bound)
        for lin in (self.embed, self.out):
            nn.init.uniform_(lin.weight, -0.04, 0.04)
            nn.init.uniform_(lin.bias, -0.04, 0.04)
        for cell in self.decoder:
            cell.reset_parameters()
        if self.output_init == "zero":
            nn.init.zeros_(self.out.weight)
            nn.init.zeros_(self.out.bias)

    def _softmax_in(self, pre: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(pre) if self.softmax_input == "gate" else pre

    def frame_terms(self, frames: torch.Tensor) -> torch.Tensor:
        """Everything of the encoder that depends on one frame alone (evaluation mode).

        With dropout off, the embedding ``e_k``, the input term
        ``X e_k + b``, the global gate term ``U_fk e_k + b_fk`` and the first
        step's recurrent products ``W_self e_k``, ``W_left e_k``,
        ``W_right e_k`` (``h^0 = e``, and a neighbour sum of products is the
        product of the neighbour sum) are fixed per frame. A live loop
        computes them once per frame as it arrives and hands the window of
        them to :meth:`encode_terms`, which then skips the first step's
        ``3H x 7H`` product over all frames (about a third of the encoder's
        arithmetic at ``N = 3``).

        Parameters
        ----------
        frames : Tensor
            ``(B, K, D)``.

        Returns
        -------
        Tensor
            ``(B, K, 30 H)``: ``[e, X e + b, U_fk e + b_fk, W_self e, W_left e, W_right e]``.
        """
        if self.training:
            raise RuntimeError("frame_terms caches evaluation-mode terms; call model.eval() first")
        hd = self.hidden_size
        e = self.embed(frames)
        w_self, w_left, w_right = self.local_h.split(hd, dim=1)  # (7H, H) blocks of W_γ
        return torch.cat([e, self.local_x(e), self.global_frame(e), F.linear(e, w_self),
                          F.linear(e, w_left), F.linear(e, w_right)], dim=-1)

    def encode_terms(self, terms: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """:meth:`encode` from a window of :meth:`frame_terms`, ``(B, K, 30 H)``; the same result."""
        hd = self.hidden_size
        sizes = [hd, _N_LOCAL * hd, hd, _N_LOCAL * hd, _N_LOCAL * hd, _N_LOCAL * hd]
        e, x_term, fk0, w_self, w_left, w_right = terms.split(sizes, dim=-1)
        left, _ = neighbour_sums(w_left, self.context_window)
        _, right = neighbour_sums(w_right, self.context_window)
        return self._refine(e, x_term, first=(w_self + left + right, fk0))

    def encode(
        self, frames: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Run the HMR encoder over a window of frames.

        Parameters
        ----------
        frames : Tensor
            ``(B, K, D)`` encoder frames, ``K >= 1``.

        Returns
        -------
        h, c : Tensor
            ``(B, K, H)`` final frame hidden and cell states ``h^N, c^N``.
        g, c_g : Tensor
            ``(B, H)`` final global hidden and cell states ``g^N, c_g^N``.
        """
        if frames.shape[1] < 1:
            raise ValueError("the HMR encoder needs at least one frame")
        e = self.drop(self.embed(frames))  # (B, K, H)
        return self._refine(e, self.local_x(e))

    def _refine(
        self, e: torch.Tensor, x_term: torch.Tensor,
        first: tuple[torch.Tensor, torch.Tensor] | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """The ``N`` recurrent steps from the embedded frames ``e`` and their input term.

        ``first``, if given, holds the first step's recurrent term
        ``W ξ_k`` and global gate term ``U_fk h_k + b_fk`` computed ahead
        (:meth:`encode_terms`).
        """
        hd = self.hidden_size
        k = e.shape[1]
        h, c = e, e
        g, cg = h.mean(dim=1), c.mean(dim=1)  # (B, H)
        for step in range(self.recurrent_steps):
            hc_left, hc_right = neighbour_sums(torch.cat([h, c], dim=-1), self.context_window)
            h_left, c_left = hc_left.split(hd, dim=-1)
            h_right, c_right = hc_right.split(hd, dim=-1)

            z = F.linear(g, self.global_z)  # (B, 10H)
            z_local, z_global = z[:, : _N_LOCAL * hd], z[:, _N_LOCAL * hd :]

            # ---- frame (local) update, all K frames at once
            if step == 0 and first is not None:
                recurrent = first[0]
            else:
                xi = torch.cat([h, h_left, h_right], dim=-1)  # (B, K, 3H)
                recurrent = F.linear(xi, self.local_h)
            pre = recurrent + (x_term + z_local.unsqueeze(1))  # (B, K, 7H)
            gates = torch.sigmoid(pre[..., : (_N_MIX + 1) * hd])  # f, l, r, q, i, o
            if self.local_gate_softmax:
                b_, k_ = pre.shape[:2]
                src = pre if self.softmax_input == "logit" else gates
                mix = torch.softmax(src[..., : _N_MIX * hd].reshape(b_, k_, _N_MIX, hd), dim=2)
                f_, l_, r_, q_, i_ = mix.unbind(dim=2)
                o_ = gates[..., _N_MIX * hd :]
            else:
                f_, l_, r_, q_, i_, o_ = gates.chunk(_N_MIX + 1, dim=-1)
            u_ = torch.tanh(pre[..., (_N_MIX + 1) * hd :])
            c_new = torch.addcmul(f_ * c, l_, c_left)  # (B, K, H)
            c_new = torch.addcmul(c_new, r_, c_right)
            c_new = torch.addcmul(c_new, q_, cg.unsqueeze(1))
            c_new = torch.addcmul(c_new, i_, u_)
            h_new = o_ * torch.tanh(c_new)

            # ---- global (sequence-level) update from the step n-1 states
            # z_global holds Z g for [f̂_k, f̂_g, o_g], H columns each.
            frame_gate = first[1] if step == 0 and first is not None else self.global_frame(h)
            fk_pre = frame_gate + z_global[:, :hd].unsqueeze(1)  # (B, K, H)
            fg_og = self.global_mean(h.mean(dim=1)) + z_global[:, hd:]  # (B, 2H)
            fg_pre, og_pre = fg_og.chunk(2, dim=-1)
            weights = torch.softmax(
                self._softmax_in(torch.cat([fk_pre, fg_pre.unsqueeze(1)], dim=1)), dim=1
            )  # (B, K+1, H), sums to 1 over frames + global
            cg_new = (weights[:, :k] * c).sum(dim=1) + weights[:, k] * cg
            g = torch.sigmoid(og_pre) * torch.tanh(cg_new)
            cg = cg_new

            c = c_new
            h = self.drop(h_new) if step + 1 < self.recurrent_steps else h_new
        return h, c, g, cg

    def forward(self, observed: torch.Tensor, horizon: int) -> torch.Tensor:
        """Forecast ``horizon`` frames.

        Parameters
        ----------
        observed : Tensor
            ``(B, T_in, D)``, ``T_in >= 2``. Frames ``0 .. T_in-2`` feed the
            encoder; frame ``T_in-1`` is the decoder's first input.
        horizon : int
            Frames to predict.

        Returns
        -------
        Tensor
            ``(B, horizon, D)``.
        """
        horizon = self._check_input(observed, horizon)
        b = observed.shape[0]
        if horizon == 0:
            return observed.new_zeros(b, 0, self.input_size)
        h, c, g, cg = self.encode(observed[:, :-1])
        return self._decode(h, c, g, cg, observed[:, -1], horizon)

    def forward_terms(self, terms: torch.Tensor, last: torch.Tensor, horizon: int) -> torch.Tensor:
        """:meth:`forward` from cached :meth:`frame_terms` of the encoder frames and the last frame ``(B, D)``."""
        h, c, g, cg = self.encode_terms(terms)
        return self._decode(h, c, g, cg, last, horizon)

    def _decode(self, h: torch.Tensor, c: torch.Tensor, g: torch.Tensor, cg: torch.Tensor,
                last: torch.Tensor, horizon: int) -> torch.Tensor:
        """The residual LSTM decoder from the encoder's final states; ``last`` is the newest frame."""
        # Layer 1 starts from the mean frame state, layers 2..L from the global state.
        state = [(h.mean(dim=1), c.mean(dim=1))] + [(g, cg)] * (self.decoder_layers - 1)
        y = last  # (B, D)
        preds = []
        for _ in range(horizon):
            inp = y
            for layer, cell in enumerate(self.decoder):
                state[layer] = cell(inp, state[layer])
                inp = state[layer][0]
            y = self.out(inp) + y  # residual: the network predicts the velocity
            preds.append(y)
        return torch.stack(preds, dim=1)
