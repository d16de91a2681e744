"""MotoVLA: the VLM and the Predictor together, with and without the KV cache.

Rotary positions: the VLM sequence uses positions 0..L-1 (padding sits at the
end); the predictor tokens *continue* from the number of valid VLM tokens P:
state at P, noise tokens at P+1..P+c. The same positions are used with and
without the KV cache, so both paths compute the same function.

:meth:`MotoVLA.velocity_joint` runs both towers in one pass (training);
:meth:`MotoVLA.encode_prefix` runs the VLM once and returns its per-layer KV
cache h, and :meth:`MotoVLA.velocity` attends over ``[h_l ; own k, v]`` at
every layer, at each of the 10 Euler steps of :meth:`MotoVLA.sample`.
"""
from __future__ import annotations

import torch
import torch.nn as nn

from .. import flow
from .attention import KVCache, additive_mask, attention_mask, mot_layer, predictor_ar
from .config import ModelConfig, check_towers
from .predictor import IOSet, Predictor
from .vlm import VLM

Tensor = torch.Tensor


class MotoVLA(nn.Module):
    """VLM + Predictor. ``velocity_joint`` is the one-pass (uncached) forward used
    for training; ``encode_prefix`` + ``velocity`` is the cached inference path."""

    def __init__(self, cfg: ModelConfig, io: tuple[str, ...] | list[str] = ("points",)):
        super().__init__()
        check_towers(cfg.vlm, cfg.predictor)
        self.cfg = cfg
        self.vlm = VLM(cfg.vlm)
        self.predictor = Predictor(cfg.predictor, io)

    def _pred_inputs(self, state, x_tau, tau, io):
        io_set = self.predictor.io[self.predictor._io_name(io)]
        tau = torch.as_tensor(tau, dtype=torch.float32, device=state.device)
        tau = tau.expand(state.shape[0]) if tau.ndim == 0 else tau
        if tau.shape != (state.shape[0],):
            raise ValueError(f"tau must be a scalar or (B,) = ({state.shape[0]},), got {tuple(tau.shape)}")
        return io_set, io_set.encode(state, x_tau, tau)                   # tokens (B, 1 + c, Dp)

    def hidden_joint(self, image: Tensor, tokens: Tensor, valid: Tensor, state: Tensor, x_tau: Tensor, tau: Tensor,
                     io: str | None = None) -> tuple[Tensor, Tensor, IOSet]:
        """Uncached: both towers in one forward. Returns final hidden states
        (VLM (B, L, Dv), predictor (B, 1 + c, Dp)) and the io set used."""
        xv, ar_v, valid_v = self.vlm.embed_sequence(image, tokens, None, valid)
        io_set, xp = self._pred_inputs(state, x_tau, tau, io)
        B, L = ar_v.shape
        pos_p = valid_v.sum(1)[:, None] + torch.arange(xp.shape[1], device=xv.device)  # continue after prefix
        pos_v = torch.arange(L, device=xv.device).expand(B, -1)
        ar = torch.cat([ar_v, predictor_ar(xp.shape[1] - 1, B, xv.device)], 1)
        mask = attention_mask(ar, torch.cat([valid_v, torch.ones(B, xp.shape[1], dtype=torch.bool, device=xv.device)], 1))
        ropes = [self.vlm.rotary(pos_v), self.vlm.rotary(pos_p)]
        xs = [xv, xp]
        for bv, bp in zip(self.vlm.blocks, self.predictor.blocks):
            xs, _ = mot_layer([bv, bp], xs, ropes, mask)
        return xs[0], self.predictor.final_norm(xs[1]), io_set

    def velocity_joint(self, image: Tensor, tokens: Tensor, valid: Tensor, state: Tensor, x_tau: Tensor, tau: Tensor,
                       io: str | None = None) -> Tensor:
        """v_theta(x_tau, o) without a cache: (B, c, *elem_shape)."""
        _, hp, io_set = self.hidden_joint(image, tokens, valid, state, x_tau, tau, io)
        return io_set.decode(hp[:, 1:], x_tau, state, self._tau(tau, state))

    def encode_prefix(self, image: Tensor, tokens: Tensor, valid: Tensor | None = None) -> KVCache:
        """Run the VLM once over image + prompt; return its per-layer KV cache h.

        The top layer computes its keys and values only: its output (attention and MLP) is never read."""
        x, ar, valid = self.vlm.embed_sequence(image, tokens, None, valid)
        pos = torch.arange(x.shape[1], device=x.device).expand(x.shape[0], -1)
        rope, mask, kv = self.vlm.rotary(pos), attention_mask(ar, valid), []
        *lower, top = self.vlm.blocks
        for blk in lower:
            (x,), layer_kv = mot_layer([blk], [x], [rope], mask)
            kv.append(layer_kv)
        kv.append(top.qkv(x, *rope)[1:])                     # (k, v), as mot_layer returns them
        return KVCache(kv, ar, valid)

    def _cached_context(self, h: KVCache, n_pred: int):
        """Mask rows and rotary of the predictor tokens; the same at every Euler step, so memoised in h."""
        if h.context is None or h.context[0] != n_pred:
            B, L = h.valid.shape
            ar = torch.cat([h.ar, predictor_ar(n_pred - 1, B, h.ar.device)], 1)
            valid = torch.cat([h.valid, torch.ones(B, n_pred, dtype=torch.bool, device=h.ar.device)], 1)
            mask = additive_mask(attention_mask(ar, valid)[:, L:])  # the predictor's rows (B, 1 + c, L + 1 + c)
            pos = h.n_valid[:, None] + torch.arange(n_pred, device=h.ar.device)   # (B, 1 + c)
            h.context = (n_pred, mask, self.vlm.rotary(pos))
        return h.context[1], h.context[2]

    def hidden_cached(self, h: KVCache, state: Tensor, x_tau: Tensor, tau: Tensor,
                      io: str | None = None) -> tuple[Tensor, IOSet]:
        """Predictor tokens attend over [h_l ; own k, v] at every layer: (B, 1 + c, Dp)."""
        io_set, xp = self._pred_inputs(state, x_tau, tau, io)
        mask, rope = self._cached_context(h, xp.shape[1])
        for blk, past in zip(self.predictor.blocks, h.kv):
            (xp,), _ = mot_layer([blk], [xp], [rope], mask, past=past)
        return self.predictor.final_norm(xp), io_set

    def velocity(self, h: KVCache, state: Tensor, x_tau: Tensor, tau: Tensor, io: str | None = None) -> Tensor:
        """v_theta(x_tau, o) from the cache h: (B, c, *elem_shape)."""
        hp, io_set = self.hidden_cached(h, state, x_tau, tau, io)
        return io_set.decode(hp[:, 1:], x_tau, state, self._tau(tau, state))

    @staticmethod
    def _tau(tau, state) -> Tensor:
        """tau as a (B,) tensor (it may come as a scalar)."""
        tau = torch.as_tensor(tau, dtype=torch.float32, device=state.device)
        return tau.expand(state.shape[0]) if tau.ndim == 0 else tau

    @torch.no_grad()
    def expected(self, image: Tensor, tokens: Tensor, valid: Tensor, state: Tensor, noise: Tensor,
                 io: str | None = None) -> Tensor:
        """The model's expected chunk E[x | o]: the clean estimate at tau = 0 from the noise ``noise``
        (B, c, *elem_shape), one Predictor pass (``flow.clean_estimate``). Average a few noises for a
        steadier estimate."""
        h = self.encode_prefix(image, tokens, valid)
        tau = torch.zeros(state.shape[0], device=state.device)
        return flow.clean_estimate(self.velocity(h, state, noise, tau, io), noise, tau)

    @torch.no_grad()
    def sample(self, image: Tensor, tokens: Tensor, valid: Tensor, state: Tensor, io: str | None = None, steps: int = 10,
               noise: Tensor | None = None, use_cache: bool = True) -> Tensor:
        """A chunk by Euler integration of dx/dtau = v from tau = 0 (noise) to 1 (data).

        With ``use_cache`` the VLM runs once and its cache h is reused at every
        step; without it, every step runs both towers jointly.
        """
        io_set = self.predictor.io[self.predictor._io_name(io)]
        B = state.shape[0]
        if noise is None:
            noise = torch.randn(B, self.cfg.predictor.chunk, *io_set.elem_shape, device=state.device)
        if use_cache:
            h = self.encode_prefix(image, tokens, valid)
            fn = lambda x, tau: self.velocity(h, state, x, tau, io)  # noqa: E731
        else:
            fn = lambda x, tau: self.velocity_joint(image, tokens, valid, state, x, tau, io)  # noqa: E731
        return flow.euler_sample(fn, noise, num_steps=steps)


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def parameter_table(cfg: ModelConfig, io: tuple[str, ...] | list[str] = ("points",)) -> dict[str, int]:
    """Parameter counts per part, built on the meta device (no memory allocated)."""
    with torch.device("meta"):
        m = MotoVLA(cfg, io)
    return {"vision_encoder": count_parameters(m.vlm.vision),
            "vlm_decoder": count_parameters(m.vlm) - count_parameters(m.vlm.vision),
            "vlm_total": count_parameters(m.vlm),
            "predictor_transformer": sum(p.numel() for p in m.predictor.transformer_parameters().values()),
            "predictor_io": sum(count_parameters(s) for s in m.predictor.io.values()),
            "total": count_parameters(m)}
