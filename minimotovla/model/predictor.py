"""The Predictor: a Mixture-of-Transformers tower and its interchangeable ends.

Gemma-like blocks with their own weights, the same depth / heads / head
dimension as the VLM decoder, a smaller width (paper: 1024, MLP 4096). An
:class:`IOSet` embeds the state token and the noise tokens of one kind of data
(``points``: point clouds, stage 1; ``actions``: proprioception and actions,
stage 2; ``tracks2d``: the 2D ablation) and decodes the velocity. Stage 2 keeps
the transformer and puts fresh IO sets in.
"""
from __future__ import annotations

import math

import torch
import torch.nn as nn

from .. import flow
from .attention import Block, RMSNorm
from .config import IO_KINDS, PredictorConfig

X_PRED_MIN_DIVISOR = 0.1  # clouds and tracks: the divisor 1 - (1 - sigma_min) tau of the implied velocity, floored
ACTION_HEADS = ("linear", "mlp")  # PredictorConfig.action_head


def io_shapes(kind: str, cfg: PredictorConfig) -> tuple[tuple[int, ...], tuple[int, ...]]:
    """(state shape, chunk-element shape) of an encoder/decoder set, batch excluded."""
    if kind == "points":                                      # [p_{t-1}, p_{t-1} - p_{t-2} (, g)]; changes of p_{t..t+c-1}
        return (cfg.n_points, 6 + cfg.point_extra), (cfg.n_points, 3)
    if kind == "tracks2d":                                    # the same for 2D pixel tracks (ablation)
        return (cfg.n_points, 4 + cfg.point_extra), (cfg.n_points, 2)
    if kind == "actions":
        return (cfg.proprio_dim,), (cfg.action_dim,)          # q_{t-1}; actions a_t..a_{t+c-1}
    raise ValueError(f"unknown io kind {kind!r}; expected one of {', '.join(IO_KINDS)}")


class IOSet(nn.Module):
    """The interchangeable ends of the Predictor for one kind of data.

    state token   = Linear(state flattened); clouds and tracks: each point's position and its
                    last change [p_{t-1}, p_{t-1} - p_{t-2}] (docs/deviations.md, "The state")
    noise token k = Linear(Swish(Linear([Linear(x_tau[k]) ; sinusoid(tau)])))
    velocity[k]   = Linear(output of noise token k)                         (actions, head "linear": pi0)
    head "mlp" adds an MLP over the whole chunk that also reads the state and x_tau directly:
    velocity      = Linear(h_k)_k + MLP([h_1 .. h_c ; state ; x_tau ; sinusoid(tau)])   (docs/deviations.md)
    points, tracks2d (docs/deviations.md), a clean-chunk estimate and the velocity it implies:
    x_hat[k,i]    = Linear(h_k)[i] + Linear(Swish(A h_k + B x_tau[k,i] + C state[i]))
    velocity      = (x_hat - (1 - sigma_min) x_tau) / max(1 - (1 - sigma_min) tau, 0.1)

    **Why** (points and 2D tracks): one token of width D cannot carry the n x 3 = 600 numbers
    of a noisy cloud at our D = 64 (the paper's D is 1024), yet the velocity u = x - (1 -
    sigma_min) eps contains every point's own noise. The clean chunk x is low-dimensional
    (a hand moves almost rigidly), so the network predicts it (x-prediction) and the noise
    part of u is computed exactly from x_tau; a small MLP shared by the points adds each
    point's own detail. Below tau = 0.9 the velocity is the exact one of x_hat; above it the
    divisor is held at 0.1 (Euler's 10 steps never go there; it bounds the training weight).
    """

    def __init__(self, kind: str, cfg: PredictorConfig):
        super().__init__()
        self.kind, self.cfg = kind, cfg
        self.state_shape, self.elem_shape = io_shapes(kind, cfg)
        s_dim, e_dim, D = math.prod(self.state_shape), math.prod(self.elem_shape), cfg.width
        self.state_in = nn.Linear(s_dim, D)
        self.chunk_in = nn.Linear(e_dim, D)
        self.time_mlp = nn.Sequential(nn.Linear(2 * D, D), nn.SiLU(), nn.Linear(D, D))
        self.out = nn.Linear(D, e_dim)
        self.pointwise = len(self.elem_shape) == 2                       # (n, 2 or 3) elements: per-point decoder
        if self.pointwise:
            d, ds = self.elem_shape[1], self.state_shape[1]
            self.point_h, self.point_x, self.point_s = nn.Linear(D, D), nn.Linear(d, D), nn.Linear(ds, D)
            self.point_out = nn.Linear(D, d)
        self.head = self._mlp_head(s_dim, e_dim) if kind == "actions" and cfg.action_head != "linear" else None

    def _mlp_head(self, s_dim: int, e_dim: int) -> nn.Sequential:
        """The "mlp" action head: [h_1..h_c ; state ; x_tau ; sinusoid(tau)] -> the chunk's velocity."""
        cfg = self.cfg
        if cfg.action_head not in ACTION_HEADS:
            raise ValueError(f"action_head must be one of {', '.join(ACTION_HEADS)}, got {cfg.action_head!r}")
        c, D, W = cfg.chunk, cfg.width, cfg.head_width
        return nn.Sequential(nn.Linear(c * D + s_dim + c * e_dim + D, W), nn.SiLU(), nn.Linear(W, W), nn.SiLU(),
                             nn.Linear(W, W), nn.SiLU(), nn.Linear(W, c * e_dim))

    def check(self, state: torch.Tensor, x_tau: torch.Tensor) -> None:
        B, c = state.shape[0], self.cfg.chunk
        if tuple(state.shape[1:]) != self.state_shape:
            raise ValueError(f"state for io set {self.kind!r} must be (B, {', '.join(map(str, self.state_shape))}), "
                             f"got {tuple(state.shape)}")
        if x_tau.shape[0] != B or x_tau.shape[1] != c or tuple(x_tau.shape[2:]) != self.elem_shape:
            raise ValueError(f"x_tau for io set {self.kind!r} must be (B={B}, c={c}, "
                             f"{', '.join(map(str, self.elem_shape))}) (chunk length from the config), "
                             f"got {tuple(x_tau.shape)}")

    def encode(self, state: torch.Tensor, x_tau: torch.Tensor, tau: torch.Tensor) -> torch.Tensor:
        """state (B, *state_shape), x_tau (B, c, *elem_shape), tau (B,) -> tokens (B, 1 + c, D)."""
        self.check(state, x_tau)
        B, c, D = x_tau.shape[0], x_tau.shape[1], self.cfg.width
        s = self.state_in(state.reshape(B, 1, -1))                       # (B, 1, D)
        e = self.chunk_in(x_tau.reshape(B, c, -1))                       # (B, c, D)
        t = flow.sinusoidal_embedding(tau.to(e.dtype), D, self.cfg.tau_max_freq)  # (B, D)
        n = self.time_mlp(torch.cat([e, t[:, None].expand(B, c, D)], -1))  # (B, c, D)
        return torch.cat([s, n], 1)

    def decode(self, hidden: torch.Tensor, x_tau: torch.Tensor | None = None, state: torch.Tensor | None = None,
               tau: torch.Tensor | None = None) -> torch.Tensor:
        """hidden of the noise tokens (B, c, D) -> velocity (B, c, *elem_shape) (the class docstring;
        clouds and tracks also need x_tau (B, c, n, d), the state (B, n, 2d) and tau (B,))."""
        B, c, _ = hidden.shape
        v = self.out(hidden).view(B, c, *self.elem_shape)
        if self.head is not None:                                        # "mlp" action head
            t = flow.sinusoidal_embedding(tau.to(hidden.dtype), self.cfg.width, self.cfg.tau_max_freq)  # (B, D)
            z = torch.cat([hidden.reshape(B, -1), state.reshape(B, -1), x_tau.reshape(B, -1), t], 1)   # (B, c D + s + c e + D)
            return v + self.head(z).view(B, c, *self.elem_shape)
        if not self.pointwise:
            return v
        a = self.point_h(hidden)[:, :, None] + self.point_x(x_tau) + self.point_s(state)[:, None]  # (B, c, n, D)
        x_hat = v + self.point_out(torch.nn.functional.silu(a))                                   # (B, c, n, d)
        keep = 1 - flow.SIGMA_MIN                                                                # (1 - sigma_min)
        d = (1 - keep * tau.to(x_hat.dtype)).clamp(min=X_PRED_MIN_DIVISOR).view(B, 1, 1, 1)          # (B, 1, 1, 1)
        return (x_hat - keep * x_tau) / d


class Predictor(nn.Module):
    """The Mixture-of-Transformers tower: own blocks, shared depth/heads/head_dim."""

    def __init__(self, cfg: PredictorConfig, io: tuple[str, ...] | list[str] = ("points",)):
        super().__init__()
        self.cfg = cfg
        self.blocks = nn.ModuleList([Block(cfg.width, cfg.n_heads, cfg.n_kv_heads, cfg.head_dim,
                                           cfg.mlp_dim, cfg.norm_eps) for _ in range(cfg.depth)])
        self.final_norm = RMSNorm(cfg.width, cfg.norm_eps)
        self.io = nn.ModuleDict()
        for kind in io:
            self.add_io(kind)

    def add_io(self, kind: str) -> IOSet:
        """Put a *fresh* encoder/decoder set in (replacing one of the same kind)."""
        self.io[kind] = IOSet(kind, self.cfg).to(self.final_norm.weight.device)
        return self.io[kind]

    def remove_io(self, kind: str) -> None:
        del self.io[self._io_name(kind)]

    def transformer_parameters(self) -> dict[str, nn.Parameter]:
        """The weights stage 2 keeps from stage 1 (everything except the io sets)."""
        return {n: p for n, p in self.named_parameters() if not n.startswith("io.")}

    def _io_name(self, kind):
        if kind is None:
            if len(self.io) != 1:
                raise ValueError(f"several io sets ({', '.join(self.io)}): pass io=")
            return next(iter(self.io))
        if kind not in self.io:
            raise ValueError(f"io set {kind!r} not in this Predictor (has: {', '.join(self.io) or 'none'})")
        return kind

