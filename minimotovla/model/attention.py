"""The attention rule, rotary positions, the Gemma-like block, the MoT layer and the KV cache.

One rule decides who sees whom (PaliGemma's / pi0's "ar" trick): every token
carries ``ar`` in {0, 1}; with ``g = cumsum(ar)``, query i sees key j iff
``g[j] <= g[i]`` (and j is not padding). The groups and their ``ar``::

    image + prompt  (VLM, ar 0)  -> see each other only (bidirectional)
    answer tokens   (VLM, ar 1)  -> causal (stage 0 only)
    state token     (pred, ar 1) -> sees the VLM prefix and itself, NOT the noise
    noise tokens    (pred, ar 1, 0, 0, ...) -> see everything, each other bidirectionally

A *Mixture of Transformers* layer (:func:`mot_layer`): each tower projects its
own tokens to Q, K, V with its own weights, and all of them attend jointly over
the concatenated keys and values:

    Attn(Q, K, V) = softmax(Q K^T / sqrt(hd) + log mask) V

KV cache ``h`` (:class:`KVCache`): the VLM's per-layer keys/values (after
rotary), computed once per observation and reused at every Euler step.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F


def attention_mask(ar: torch.Tensor, valid: torch.Tensor, segment: torch.Tensor | None = None) -> torch.Tensor:
    """Boolean (B, N, N) mask, True = may attend. ``ar`` (B, N) in {0, 1}, ``valid`` (B, N).

    With g = cumsum(ar): query i sees key j iff g[j] <= g[i] and j is valid.
    ar = 0 tokens join the block before them (bidirectional), ar = 1 starts a
    new block that later blocks see but earlier ones do not.

    ``segment`` (B, N) (optional, stage-0 packing of several questions about one
    image): a query also needs seg[j] == seg[i] or seg[j] == 0 (the shared image).
    """
    g = torch.cumsum(ar.long(), dim=1)                       # (B, N)
    mask = g[:, None, :] <= g[:, :, None]                    # (B, Nq, Nk)
    mask = mask & valid.bool()[:, None, :]
    if segment is not None:
        mask = mask & ((segment[:, None, :] == segment[:, :, None]) | (segment[:, None, :] == 0))
    eye = torch.eye(ar.shape[1], dtype=torch.bool, device=ar.device)
    return mask | eye                                        # padding queries see themselves: no empty rows


def predictor_ar(c: int, batch: int, device: torch.device | str | None = None) -> torch.Tensor:
    """``ar`` of the predictor tokens [state, noise_1..noise_c]: (B, 1 + c)."""
    ar = torch.zeros(batch, 1 + c, dtype=torch.long, device=device)
    ar[:, :2] = 1                                            # state opens a block, noise opens the next
    return ar


class Rotary(nn.Module):
    """Rotary position embedding (RoFormer), rotate-half form, as in Gemma."""

    def __init__(self, head_dim: int, base: float):
        super().__init__()
        inv = 1.0 / base ** (torch.arange(0, head_dim, 2, dtype=torch.float32) / head_dim)
        self.register_buffer("inv_freq", inv, persistent=False)

    def forward(self, pos: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """pos (B, N) -> cos, sin each (B, N, 1, head_dim) (broadcast over heads)."""
        ang = pos.float()[..., None] * self.inv_freq         # (B, N, hd/2)
        ang = torch.cat([ang, ang], dim=-1)[:, :, None]      # (B, N, 1, hd)
        return ang.cos(), ang.sin()


def apply_rotary(x: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    """x (B, N, H, hd) rotated by its position: x cos + rotate_half(x) sin."""
    x1, x2 = x.chunk(2, dim=-1)
    return x * cos + torch.cat([-x2, x1], dim=-1) * sin


# ----------------------------------------------------------------------------- Gemma-like block
class RMSNorm(nn.Module):
    """Gemma's RMSNorm: x / rms(x) * (1 + w), w initialised at 0."""

    def __init__(self, dim: int, eps: float = 1e-6):
        super().__init__()
        self.eps, self.weight = eps, nn.Parameter(torch.zeros(dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.dtype != torch.float32:                          # compute the statistics in float32
            return self(x.float()).type_as(x)
        return x * torch.rsqrt(x.pow(2).mean(-1, keepdim=True) + self.eps) * (1.0 + self.weight)


class GatedGELU(nn.Module):
    """Gemma's MLP: down(gelu_tanh(gate(x)) * up(x)); gate and up in one matrix
    (as big_vision's ``gating_einsum``)."""

    def __init__(self, width: int, hidden: int):
        super().__init__()
        self.gate_up = nn.Linear(width, 2 * hidden, bias=False)
        self.down = nn.Linear(hidden, width, bias=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        gate, up = self.gate_up(x).chunk(2, dim=-1)
        return self.down(F.gelu(gate, approximate="tanh") * up)


class Block(nn.Module):
    """One Gemma-like decoder block, split in two halves around the attention so
    that two towers can attend *jointly* (:func:`mot_layer`)."""

    def __init__(self, width: int, n_heads: int, n_kv_heads: int, head_dim: int, mlp_dim: int, eps: float):
        super().__init__()
        self.n_heads, self.n_kv, self.hd = n_heads, n_kv_heads, head_dim
        self.attn_norm, self.mlp_norm = RMSNorm(width, eps), RMSNorm(width, eps)
        self.qkv_proj = nn.Linear(width, (n_heads + 2 * n_kv_heads) * head_dim, bias=False)
        self.o = nn.Linear(n_heads * head_dim, width, bias=False)
        self.mlp = GatedGELU(width, mlp_dim)

    def qkv(self, x: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """x (B, N, D) -> q (B, H, N, hd), k and v (B, Hkv, N, hd), rotary applied to q and k."""
        B, N, _ = x.shape
        H, Hkv = self.n_heads, self.n_kv
        qkv = self.qkv_proj(self.attn_norm(x)).view(B, N, H + 2 * Hkv, self.hd)  # (B, N, H + 2 Hkv, hd)
        qk = apply_rotary(qkv[:, :, :H + Hkv], cos, sin)                       # rotate q and k together
        q, k, v = qk[:, :, :H], qk[:, :, H:], qkv[:, :, H + Hkv:]
        return q.transpose(1, 2), k.transpose(1, 2), v.transpose(1, 2)        # (B, heads, N, hd)

    def finish(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """Residual after attention (y: (B, H, N, hd)) then the gated-GELU MLP."""
        B, N, _ = x.shape
        x = x + self.o(y.transpose(1, 2).reshape(B, N, self.n_heads * self.hd))
        return x + self.mlp(self.mlp_norm(x))


def mot_layer(blocks: list[Block], xs: list[torch.Tensor], ropes: list[tuple[torch.Tensor, torch.Tensor]],
              mask: torch.Tensor, past: tuple[torch.Tensor, torch.Tensor] | None = None
              ) -> tuple[list[torch.Tensor], tuple[torch.Tensor, torch.Tensor]]:
    """One Mixture-of-Transformers layer.

    ``blocks[i]`` is tower i's block, ``xs[i]`` its tokens (B, N_i, D_i) or None
    (tower absent from this call), ``ropes[i]`` their (cos, sin). Each tower
    projects its own Q, K, V; attention runs over the concatenation
    ``[past ; K_0 ; K_1 ...]`` under ``mask`` (B, sum N_i, N_past + sum N_i):

        Attn(Q, K, V) = softmax(Q K^T / sqrt(hd) + log mask) V

    ``mask`` may also be an additive float mask (0 where allowed, -inf elsewhere) when ``past`` is given.
    Returns the new ``xs`` and this call's (k, v) (what a KV cache stores).
    """
    live = [i for i, x in enumerate(xs) if x is not None]
    parts = [blocks[i].qkv(xs[i], *ropes[i]) for i in live]
    q, k, v = parts[0] if len(parts) == 1 else [torch.cat(t, dim=2) for t in zip(*parts)]  # (B, heads, Nq, hd)
    new_kv = (k, v)
    if past is not None:                                     # over [past ; own]: cached_attention
        y = cached_attention(q, k, v, past, mask)
    else:  # grouped / multi-query attention: each key/value head serves n_heads / n_kv_heads query heads
        y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask[:, None], enable_gqa=q.shape[1] != k.shape[1])
    ys = [y] if len(live) == 1 else y.split([xs[i].shape[1] for i in live], dim=2)  # (B, H, N_i, hd)
    out = list(xs)
    for i, yi in zip(live, ys):
        out[i] = blocks[i].finish(xs[i], yi)
    return out, new_kv



def additive_mask(mask: torch.Tensor) -> torch.Tensor:
    """A boolean mask (True = may attend) as the float one softmax adds: 0 where allowed, -inf elsewhere."""
    return torch.zeros(mask.shape, dtype=torch.float32, device=mask.device).masked_fill(~mask, float("-inf"))


def cached_attention(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, past: tuple[torch.Tensor, torch.Tensor],
                     mask: torch.Tensor) -> torch.Tensor:
    """Attention of new tokens over [past ; own] keys, the same function as one softmax over the
    concatenation, computed in two parts so that the past keys and values (the VLM's h) are never
    copied and, when they need no gradient (a frozen VLM), no gradient work is spent on them::

        s = [q K_past^T ; q K_own^T] / sqrt(hd) + log mask          (B, H, Nq, L + Nq)
        y = softmax(s)[:, :, :, :L] V_past + softmax(s)[:, :, :, L:] V_own

    q (B, H, Nq, hd); k, v (B, Hkv, Nq, hd); past: (B, Hkv, L, hd) each; mask (B, Nq, L + Nq), boolean
    or additive (:func:`additive_mask`). Each key/value head serves H / Hkv query heads (as SDPA's
    ``enable_gqa``): their queries are stacked into one matrix per key/value head."""
    B, H, Nq, hd = q.shape
    kp, vp = past
    Hkv, L = kp.shape[1], kp.shape[2]
    bias = additive_mask(mask) if mask.dtype == torch.bool else mask
    qg = q.reshape(B, Hkv, H // Hkv * Nq, hd) * hd ** -0.5                   # (B, Hkv, G Nq, hd)
    s = torch.cat([qg @ kp.transpose(-1, -2), qg @ k.transpose(-1, -2)], -1)  # (B, Hkv, G Nq, L + Nq)
    p = (s.view(B, H, Nq, L + Nq) + bias[:, None]).softmax(-1).view(B, Hkv, -1, L + Nq)
    y = p[..., :L] @ vp + p[..., L:] @ v                                     # (B, Hkv, G Nq, hd)
    return y.view(B, H, Nq, hd)


@dataclass
class KVCache:
    """h: the VLM's per-layer keys/values plus what the Predictor needs to attend to them."""
    kv: list      # per layer (k, v), each (B, Hkv, L, hd), rotary applied
    ar: torch.Tensor      # (B, L) ar of the VLM tokens (all 0 for an image+prompt prefix)
    valid: torch.Tensor   # (B, L) bool, False on padding
    context: tuple | None = None  # memo: (1 + c, predictor mask rows, predictor rotary)

    @property
    def n_valid(self) -> torch.Tensor:
        return self.valid.sum(1)                             # (B,) = first predictor position

