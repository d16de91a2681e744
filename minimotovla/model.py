"""The network of MotoVLA: a tiny PaliGemma-like VLM and the Predictor.

Three pieces, each as in the paper, only smaller (the ``paper`` preset builds
the paper's sizes):

- :class:`VisionEncoder` -- SigLIP-like ViT: patches -> learned absolute
  positions -> pre-LayerNorm blocks (GELU MLP) -> final LayerNorm.
- :class:`VLM` -- PaliGemma-like: a linear projector maps the patch features
  to the Gemma-like decoder (RMSNorm, rotary positions, gated-GELU MLP,
  embeddings scaled by sqrt(width), LM head tied to the embedding). Image and
  prompt attend bidirectionally (prefix-LM), answer tokens causally.
- :class:`Predictor` -- a *Mixture of Transformers* tower: Gemma-like blocks
  with their own weights, same depth / heads / head dimension as the VLM
  decoder, a smaller width. At every layer both towers project their own
  tokens to Q, K, V and attend *jointly* over the concatenated keys/values
  (:func:`mot_layer`). Interchangeable :class:`IOSet` s embed the state
  token and the noise tokens and decode the velocity.

The attention pattern is one rule (PaliGemma's / pi0's "ar" trick): every
token carries ``ar`` in {0, 1}; with ``g = cumsum(ar)``, query i sees key j
iff ``g[j] <= g[i]`` (and j is not padding). The groups and their ``ar``::

    image + prompt  (VLM, ar 0)  -> see each other only (bidirectional)
    answer tokens   (VLM, ar 1)  -> causal (stage 0 only)
    state token     (pred, ar 1) -> sees the VLM prefix and itself, NOT the noise
    noise tokens    (pred, ar 1, 0, 0, ...) -> see everything, each other bidirectionally

Rotary positions: the VLM sequence uses positions 0..L-1 (padding sits at the
end); the predictor tokens *continue* from the number of valid VLM tokens P:
state at P, noise tokens at P+1..P+c. The same positions are used with and
without the KV cache, so both paths compute the same function.

KV cache ``h``: :meth:`MotoVLA.encode_prefix` runs the VLM once and returns
its per-layer keys/values (after rotary); :meth:`MotoVLA.velocity` attends
over ``[h_l ; own k, v]`` at every layer, at each of the 10 Euler steps.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, replace

import torch
import torch.nn as nn
import torch.nn.functional as F

from . import flow

IO_KINDS = ("points", "actions", "tracks2d")  # interchangeable encoder/decoder sets


# ----------------------------------------------------------------------------- configs
@dataclass
class VisionConfig:
    image_size: int = 96     # side of the square image the ViT sees (renders are resized to it)
    patch_size: int = 12     # side of one square patch; (image_size // patch_size)**2 image tokens
    width: int = 64          # ViT width
    depth: int = 2           # number of ViT blocks
    n_heads: int = 4         # ViT attention heads
    mlp_dim: int = 256       # ViT MLP hidden width (GELU)
    stem: str = "patch"      # "patch": one linear patch embedding (SigLIP); "conv": small conv stem, same grid

    @property
    def n_patches(self) -> int:
        return (self.image_size // self.patch_size) ** 2


@dataclass
class VLMConfig:
    vision: VisionConfig = field(default_factory=VisionConfig)  # the SigLIP-like encoder
    vocab_size: int = 256    # tokenizer size (set from the tokenizer when building)
    width: int = 128         # decoder width (Gemma 2B: 2048)
    depth: int = 4           # decoder layers (shared with the Predictor)
    n_heads: int = 4         # query heads (shared with the Predictor)
    n_kv_heads: int = 1      # key/value heads; 1 = multi-query as in Gemma 2B (shared)
    head_dim: int = 32       # per-head dimension (shared with the Predictor)
    mlp_dim: int = 256       # gated-GELU hidden width
    rope_base: float = 10_000.0  # rotary wavelength base
    norm_eps: float = 1e-6   # RMSNorm epsilon


@dataclass
class PredictorConfig:
    width: int = 64          # predictor width (paper: 1024)
    depth: int = 4           # must equal the VLM decoder depth
    n_heads: int = 4         # must equal the VLM's
    n_kv_heads: int = 1      # must equal the VLM's
    head_dim: int = 32       # must equal the VLM's
    mlp_dim: int = 256       # gated-GELU hidden width (paper: 4096)
    chunk: int = 4           # c, chunk length (future point clouds or actions)
    n_points: int = 200      # n, points per cloud ('points' and 'tracks2d' sets)
    proprio_dim: int = 7     # q = (x, y, z, roll, pitch, yaw, gripper)
    action_dim: int = 7      # delta xyz, delta rpy, gripper closedness
    tau_max_freq: float = 100.0   # sinusoidal embedding of tau: frequencies 1..tau_max_freq (flow.py)
    norm_eps: float = 1e-6   # RMSNorm epsilon


@dataclass
class ModelConfig:
    vlm: VLMConfig = field(default_factory=VLMConfig)                    # the backbone
    predictor: PredictorConfig = field(default_factory=PredictorConfig)  # the MoT tower

    def to_dict(self) -> dict:
        """Plain nested dicts (safe for ``torch.load(weights_only=True)``)."""
        return asdict(self)

    @staticmethod
    def from_dict(d: dict) -> "ModelConfig":
        vlm = dict(d["vlm"])
        vlm["vision"] = VisionConfig(**vlm["vision"])
        return ModelConfig(vlm=VLMConfig(**vlm), predictor=PredictorConfig(**d["predictor"]))


def _tiny() -> ModelConfig:
    vis = VisionConfig(image_size=32, patch_size=8, width=32, depth=1, n_heads=2, mlp_dim=64)
    vlm = VLMConfig(vision=vis, width=48, depth=2, n_heads=2, n_kv_heads=1, head_dim=16, mlp_dim=96)
    pred = PredictorConfig(width=32, depth=2, n_heads=2, n_kv_heads=1, head_dim=16, mlp_dim=64,
                           chunk=4, n_points=16)
    return ModelConfig(vlm, pred)


def _classroom() -> ModelConfig:
    # a small conv stem (early convolutions help small from-scratch ViTs); the paper preset keeps linear patches;
    # 16 image tokens (patch 24): with 64 (patch 12), 1200 stage-0 steps left the VLM blind (yes/no at chance)
    return ModelConfig(VLMConfig(vision=VisionConfig(patch_size=24, stem="conv")), PredictorConfig())


def _paper() -> ModelConfig:
    # SigLIP So400m/14 at 224 px; Gemma 2B (multi-query); the pi0-style 300M predictor.
    vis = VisionConfig(image_size=224, patch_size=14, width=1152, depth=27, n_heads=16, mlp_dim=4304)
    vlm = VLMConfig(vision=vis, vocab_size=257_152, width=2048, depth=18, n_heads=8, n_kv_heads=1,
                    head_dim=256, mlp_dim=16_384)
    pred = PredictorConfig(width=1024, depth=18, n_heads=8, n_kv_heads=1, head_dim=256, mlp_dim=4096,
                           chunk=4, n_points=200)
    return ModelConfig(vlm, pred)


MODEL_PRESETS = {"tiny": _tiny, "classroom": _classroom, "paper": _paper}
RUN_TO_MODEL = {"tiny": "tiny", "smoke": "classroom", "classroom": "classroom"}  # smoke: same net, fewer steps


def model_config(preset: str, vocab_size: int | None = None) -> ModelConfig:
    """Config of a model preset (``tiny``, ``classroom``, ``paper``; a run preset
    such as ``smoke`` maps to the architecture it uses)."""
    name = RUN_TO_MODEL.get(preset, preset)
    if name not in MODEL_PRESETS:
        raise ValueError(f"unknown model preset {preset!r}; expected one of "
                         f"{', '.join([*MODEL_PRESETS, *RUN_TO_MODEL])}")
    cfg = MODEL_PRESETS[name]()
    if vocab_size is not None:
        cfg.vlm = replace(cfg.vlm, vocab_size=int(vocab_size))
    return cfg


def check_towers(vlm: VLMConfig, pred: PredictorConfig) -> None:
    """A Mixture of Transformers needs the same depth, heads and head dimension."""
    for name in ("depth", "n_heads", "n_kv_heads", "head_dim"):
        a, b = getattr(vlm, name), getattr(pred, name)
        if a != b:
            raise ValueError(f"VLM and Predictor must share {name} (joint attention at every layer): "
                             f"VLM has {a}, Predictor has {b}")
    if vlm.n_heads % vlm.n_kv_heads:
        raise ValueError(f"n_heads ({vlm.n_heads}) must be a multiple of n_kv_heads ({vlm.n_kv_heads})")


# ----------------------------------------------------------------------------- masks and positions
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


def predictor_ar(c: int, batch: int, device=None) -> torch.Tensor:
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

    def forward(self, pos: torch.Tensor):
        """pos (B, N) -> cos, sin each (B, N, 1, head_dim) (broadcast over heads)."""
        ang = pos.float()[..., None] * self.inv_freq         # (B, N, hd/2)
        ang = torch.cat([ang, ang], dim=-1)[:, :, None]      # (B, N, 1, hd)
        return ang.cos(), ang.sin()


def apply_rotary(x, cos, sin):
    """x (B, N, H, hd) rotated by its position: x cos + rotate_half(x) sin."""
    x1, x2 = x.chunk(2, dim=-1)
    return x * cos + torch.cat([-x2, x1], dim=-1) * sin


# ----------------------------------------------------------------------------- Gemma-like block
class RMSNorm(nn.Module):
    """Gemma's RMSNorm: x / rms(x) * (1 + w), w initialised at 0."""

    def __init__(self, dim: int, eps: float = 1e-6):
        super().__init__()
        self.eps, self.weight = eps, nn.Parameter(torch.zeros(dim))

    def forward(self, x):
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

    def forward(self, x):
        gate, up = self.gate_up(x).chunk(2, dim=-1)
        return self.down(F.gelu(gate, approximate="tanh") * up)


class Block(nn.Module):
    """One Gemma-like decoder block, split in two halves around the attention so
    that two towers can attend *jointly* (:func:`mot_layer`)."""

    def __init__(self, width, n_heads, n_kv_heads, head_dim, mlp_dim, eps):
        super().__init__()
        self.n_heads, self.n_kv, self.hd = n_heads, n_kv_heads, head_dim
        self.attn_norm, self.mlp_norm = RMSNorm(width, eps), RMSNorm(width, eps)
        self.qkv_proj = nn.Linear(width, (n_heads + 2 * n_kv_heads) * head_dim, bias=False)
        self.o = nn.Linear(n_heads * head_dim, width, bias=False)
        self.mlp = GatedGELU(width, mlp_dim)

    def qkv(self, x, cos, sin):
        """x (B, N, D) -> q (B, H, N, hd), k and v (B, Hkv, N, hd), rotary applied to q and k."""
        B, N, _ = x.shape
        H, Hkv = self.n_heads, self.n_kv
        qkv = self.qkv_proj(self.attn_norm(x)).view(B, N, H + 2 * Hkv, self.hd)  # (B, N, H + 2 Hkv, hd)
        qk = apply_rotary(qkv[:, :, :H + Hkv], cos, sin)                       # rotate q and k together
        q, k, v = qk[:, :, :H], qk[:, :, H:], qkv[:, :, H + Hkv:]
        return q.transpose(1, 2), k.transpose(1, 2), v.transpose(1, 2)        # (B, heads, N, hd)

    def finish(self, x, y):
        """Residual after attention (y: (B, H, N, hd)) then the gated-GELU MLP."""
        B, N, _ = x.shape
        x = x + self.o(y.transpose(1, 2).reshape(B, N, self.n_heads * self.hd))
        return x + self.mlp(self.mlp_norm(x))


def mot_layer(blocks, xs, ropes, mask, past=None):
    """One Mixture-of-Transformers layer.

    ``blocks[i]`` is tower i's block, ``xs[i]`` its tokens (B, N_i, D_i) or None
    (tower absent from this call), ``ropes[i]`` their (cos, sin). Each tower
    projects its own Q, K, V; attention runs over the concatenation
    ``[past ; K_0 ; K_1 ...]`` under ``mask`` (B, sum N_i, N_past + sum N_i):

        Attn(Q, K, V) = softmax(Q K^T / sqrt(hd) + log mask) V

    Returns the new ``xs`` and this call's (k, v) (what a KV cache stores).
    """
    live = [i for i, x in enumerate(xs) if x is not None]
    parts = [blocks[i].qkv(xs[i], *ropes[i]) for i in live]
    q, k, v = parts[0] if len(parts) == 1 else [torch.cat(t, dim=2) for t in zip(*parts)]  # (B, heads, Nq, hd)
    new_kv = (k, v)
    if past is not None:
        k, v = torch.cat([past[0], k], dim=2), torch.cat([past[1], v], dim=2)  # (B, Hkv, Nk, hd)
    # grouped / multi-query attention: each key/value head serves n_heads / n_kv_heads query heads
    y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask[:, None], enable_gqa=q.shape[1] != k.shape[1])
    ys = [y] if len(live) == 1 else y.split([xs[i].shape[1] for i in live], dim=2)  # (B, H, N_i, hd)
    out = list(xs)
    for i, yi in zip(live, ys):
        out[i] = blocks[i].finish(xs[i], yi)
    return out, new_kv


# ----------------------------------------------------------------------------- vision
def preprocess_image(image: torch.Tensor, size: int) -> torch.Tensor:
    """(B, 3, H, W) float in [0, 1] -> (B, 3, size, size) in [-1, 1] (SigLIP's range).

    Renders are resized (bilinear with antialiasing; non-square images are
    stretched) to the ViT's input size.
    """
    if image.ndim != 4 or image.shape[1] != 3:
        raise ValueError(f"image must be (B, 3, H, W) in [0, 1], got shape {tuple(image.shape)}")
    if not image.is_floating_point():
        raise ValueError(f"image must be float in [0, 1], got dtype {image.dtype} "
                         "(use images_from_uint8 for uint8 renders)")
    if not torch.isfinite(image).all() or image.min() < -1e-3 or image.max() > 1 + 1e-3:
        raise ValueError("image values must be finite and in [0, 1]")
    if image.shape[-2:] != (size, size):
        image = F.interpolate(image, size=(size, size), mode="bilinear", antialias=True, align_corners=False)
    return image * 2.0 - 1.0


def images_from_uint8(rgb) -> torch.Tensor:
    """(B, H, W, 3) uint8 renders (numpy or torch) -> (B, 3, H, W) float in [0, 1]."""
    rgb = torch.as_tensor(rgb)
    if rgb.ndim != 4 or rgb.shape[-1] != 3 or rgb.dtype != torch.uint8:
        raise ValueError(f"rgb must be (B, H, W, 3) uint8, got {tuple(rgb.shape)} {rgb.dtype}")
    return rgb.permute(0, 3, 1, 2).float() / 255.0


class ViTBlock(nn.Module):
    """Pre-LayerNorm transformer block (SigLIP / ViT): x + MHA(LN(x)), x + MLP(LN(x))."""

    def __init__(self, width: int, n_heads: int, mlp_dim: int):
        super().__init__()
        self.n_heads = n_heads
        self.norm1, self.norm2 = nn.LayerNorm(width, eps=1e-6), nn.LayerNorm(width, eps=1e-6)
        self.qkv, self.proj = nn.Linear(width, 3 * width), nn.Linear(width, width)
        self.fc1, self.fc2 = nn.Linear(width, mlp_dim), nn.Linear(mlp_dim, width)

    def forward(self, x):
        B, N, D = x.shape
        q, k, v = self.qkv(self.norm1(x)).view(B, N, 3, self.n_heads, D // self.n_heads).permute(2, 0, 3, 1, 4)
        y = F.scaled_dot_product_attention(q, k, v)                          # (B, H, N, D/H)
        x = x + self.proj(y.transpose(1, 2).reshape(B, N, D))
        return x + self.fc2(F.gelu(self.fc1(self.norm2(x)), approximate="tanh"))


def _stem(cfg: VisionConfig) -> nn.Module:
    """Image -> (B, width, S/patch, S/patch). "patch": SigLIP's linear patch embedding;
    "conv": two stride-2 3x3 convolutions then a patch/4 patchify (early convolutions help
    small ViTs trained from scratch; Xiao et al. 2021), the same token grid."""
    if cfg.stem == "patch":
        return nn.Conv2d(3, cfg.width, cfg.patch_size, stride=cfg.patch_size)
    if cfg.stem != "conv" or cfg.patch_size % 4:
        raise ValueError(f"stem must be 'patch' or 'conv' (conv needs patch_size % 4 == 0), got {cfg.stem!r}, "
                         f"patch_size {cfg.patch_size}")
    w, k = cfg.width, cfg.patch_size // 4
    return nn.Sequential(nn.Conv2d(3, w // 4, 3, 2, 1), nn.GELU(), nn.Conv2d(w // 4, w // 2, 3, 2, 1), nn.GELU(),
                         nn.Conv2d(w // 2, w, k, stride=k))


class VisionEncoder(nn.Module):
    """SigLIP-like ViT: (B, 3, S, S) in [-1, 1] -> (B, n_patches, width)."""

    def __init__(self, cfg: VisionConfig):
        super().__init__()
        if cfg.image_size % cfg.patch_size:
            raise ValueError(f"image_size {cfg.image_size} must be a multiple of patch_size {cfg.patch_size}")
        if cfg.width % cfg.n_heads:
            raise ValueError(f"vision width {cfg.width} must be a multiple of n_heads {cfg.n_heads}")
        self.cfg = cfg
        self.patch = _stem(cfg)
        self.pos = nn.Parameter(torch.randn(1, cfg.n_patches, cfg.width) * 0.02)
        self.blocks = nn.ModuleList([ViTBlock(cfg.width, cfg.n_heads, cfg.mlp_dim) for _ in range(cfg.depth)])
        self.norm = nn.LayerNorm(cfg.width, eps=1e-6)

    def forward(self, x):
        x = self.patch(x).flatten(2).transpose(1, 2) + self.pos              # (B, P, Dv)
        for blk in self.blocks:
            x = blk(x)
        return self.norm(x)


# ----------------------------------------------------------------------------- VLM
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


class VLM(nn.Module):
    """PaliGemma-like: vision encoder -> linear projector -> Gemma-like decoder."""

    def __init__(self, cfg: VLMConfig):
        super().__init__()
        self.cfg = cfg
        self.vision = VisionEncoder(cfg.vision)
        self.projector = nn.Linear(cfg.vision.width, cfg.width)
        self.embed = nn.Embedding(cfg.vocab_size, cfg.width)
        nn.init.normal_(self.embed.weight, std=cfg.width ** -0.5)
        self.blocks = nn.ModuleList([Block(cfg.width, cfg.n_heads, cfg.n_kv_heads, cfg.head_dim,
                                           cfg.mlp_dim, cfg.norm_eps) for _ in range(cfg.depth)])
        self.final_norm = RMSNorm(cfg.width, cfg.norm_eps)
        self.rotary = Rotary(cfg.head_dim, cfg.rope_base)

    def freeze_vision(self, frozen: bool = True) -> None:
        """Freeze (or unfreeze) the SigLIP-like encoder; the projector keeps training.
        Stage 1 freezes it, stage 2 trains everything."""
        for p in self.vision.parameters():
            p.requires_grad_(not frozen)

    def embed_sequence(self, image, tokens, ar=None, valid=None):
        """Image tokens followed by text tokens.

        image (B, 3, H, W) in [0, 1]; tokens (B, T) ids; ar, valid (B, T) (default:
        all-prefix, all valid). Returns x (B, P + T, D), ar and valid (B, P + T).
        """
        B, T = tokens.shape
        if image.shape[0] != B:
            raise ValueError(f"image batch {image.shape[0]} != tokens batch {B}")
        if int(tokens.max()) >= self.cfg.vocab_size or int(tokens.min()) < 0:
            raise ValueError(f"token ids must be in [0, {self.cfg.vocab_size}), got {int(tokens.min())}..{int(tokens.max())}")
        ar = torch.zeros_like(tokens) if ar is None else ar
        valid = torch.ones_like(tokens, dtype=torch.bool) if valid is None else valid.bool()
        img = self.projector(self.vision(preprocess_image(image, self.cfg.vision.image_size)))  # (B, P, D)
        txt = self.embed(tokens) * math.sqrt(self.cfg.width)   # Gemma scales embeddings
        P = img.shape[1]
        ones = torch.ones(B, P, dtype=torch.bool, device=tokens.device)
        return (torch.cat([img, txt], 1), torch.cat([torch.zeros_like(ones, dtype=ar.dtype), ar], 1),
                torch.cat([ones, valid], 1))

    def forward(self, image, tokens, ar=None, valid=None, segment=None, text_pos=None):
        """Stage-0 language model: logits (B, T, vocab) at the text positions.

        Packed batches (several questions about one image in one row) pass
        ``segment`` (B, T) >= 1 (one id per question) and ``text_pos`` (B, T)
        (each question's own positions 0, 1, ...): each question then sees the
        image and itself only, at the positions it would have alone. The one
        approximation: packed image tokens see no prompt (they would see
        several), where an unpacked prefix lets them see theirs.
        """
        x, ar_all, valid_all = self.embed_sequence(image, tokens, ar, valid)
        B, N = ar_all.shape
        P = N - tokens.shape[1]
        pos = torch.arange(N, device=x.device).expand(B, -1)
        seg = None
        if segment is not None:
            seg = torch.cat([torch.zeros(B, P, dtype=torch.long, device=x.device), segment.long()], 1)
            pos = torch.cat([pos[:, :P], P + text_pos.long()], 1)
        rope = self.rotary(pos)
        mask = attention_mask(ar_all, valid_all, seg)
        for blk in self.blocks:
            (x,), _ = mot_layer([blk], [x], [rope], mask)
        x = self.final_norm(x[:, -tokens.shape[1]:])
        return x @ self.embed.weight.T                        # tied LM head (B, T, V)


# ----------------------------------------------------------------------------- Predictor
def io_shapes(kind: str, cfg: PredictorConfig):
    """(state shape, chunk-element shape) of an encoder/decoder set, batch excluded."""
    if kind == "points":
        return (cfg.n_points, 3), (cfg.n_points, 3)           # p_{t-1}; changes of p_{t..t+c-1}
    if kind == "tracks2d":
        return (cfg.n_points, 2), (cfg.n_points, 2)           # 2D pixel tracks (ablation)
    if kind == "actions":
        return (cfg.proprio_dim,), (cfg.action_dim,)          # q_{t-1}; actions a_t..a_{t+c-1}
    raise ValueError(f"unknown io kind {kind!r}; expected one of {', '.join(IO_KINDS)}")


class IOSet(nn.Module):
    """The interchangeable ends of the Predictor for one kind of data.

    state token   = Linear(state flattened)
    noise token k = Linear(Swish(Linear([Linear(x_tau[k]) ; sinusoid(tau)])))
    velocity[k]   = Linear(output of noise token k)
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

    def check(self, state, x_tau):
        B, c = state.shape[0], self.cfg.chunk
        if tuple(state.shape[1:]) != self.state_shape:
            raise ValueError(f"state for io set {self.kind!r} must be (B, {', '.join(map(str, self.state_shape))}), "
                             f"got {tuple(state.shape)}")
        if x_tau.shape[0] != B or x_tau.shape[1] != c or tuple(x_tau.shape[2:]) != self.elem_shape:
            raise ValueError(f"x_tau for io set {self.kind!r} must be (B={B}, c={c}, "
                             f"{', '.join(map(str, self.elem_shape))}) (chunk length from the config), "
                             f"got {tuple(x_tau.shape)}")

    def encode(self, state, x_tau, tau):
        """state (B, *state_shape), x_tau (B, c, *elem_shape), tau (B,) -> tokens (B, 1 + c, D)."""
        self.check(state, x_tau)
        B, c, D = x_tau.shape[0], x_tau.shape[1], self.cfg.width
        s = self.state_in(state.reshape(B, 1, -1))                       # (B, 1, D)
        e = self.chunk_in(x_tau.reshape(B, c, -1))                       # (B, c, D)
        t = flow.sinusoidal_embedding(tau.to(e.dtype), D, self.cfg.tau_max_freq)  # (B, D)
        n = self.time_mlp(torch.cat([e, t[:, None].expand(B, c, D)], -1))  # (B, c, D)
        return torch.cat([s, n], 1)

    def decode(self, hidden):
        """hidden of the noise tokens (B, c, D) -> velocity (B, c, *elem_shape)."""
        B, c, _ = hidden.shape
        return self.out(hidden).view(B, c, *self.elem_shape)


class Predictor(nn.Module):
    """The Mixture-of-Transformers tower: own blocks, shared depth/heads/head_dim."""

    def __init__(self, cfg: PredictorConfig, io=("points",)):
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

    def transformer_parameters(self):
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


# ----------------------------------------------------------------------------- the whole VLA
class MotoVLA(nn.Module):
    """VLM + Predictor. ``velocity_joint`` is the one-pass (uncached) forward used
    for training; ``encode_prefix`` + ``velocity`` is the cached inference path."""

    def __init__(self, cfg: ModelConfig, io=("points",)):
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

    def hidden_joint(self, image, tokens, valid, state, x_tau, tau, io=None):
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

    def velocity_joint(self, image, tokens, valid, state, x_tau, tau, io=None):
        """v_theta(x_tau, o) without a cache: (B, c, *elem_shape)."""
        _, hp, io_set = self.hidden_joint(image, tokens, valid, state, x_tau, tau, io)
        return io_set.decode(hp[:, 1:])

    def encode_prefix(self, image, tokens, valid=None) -> KVCache:
        """Run the VLM once over image + prompt; return its per-layer KV cache h."""
        x, ar, valid = self.vlm.embed_sequence(image, tokens, None, valid)
        pos = torch.arange(x.shape[1], device=x.device).expand(x.shape[0], -1)
        rope, mask, kv = self.vlm.rotary(pos), attention_mask(ar, valid), []
        for blk in self.vlm.blocks:
            (x,), layer_kv = mot_layer([blk], [x], [rope], mask)
            kv.append(layer_kv)
        return KVCache(kv, ar, valid)

    def _cached_context(self, h: KVCache, n_pred: int):
        """Mask rows and rotary of the predictor tokens; the same at every Euler step, so memoised in h."""
        if h.context is None or h.context[0] != n_pred:
            B, L = h.valid.shape
            ar = torch.cat([h.ar, predictor_ar(n_pred - 1, B, h.ar.device)], 1)
            valid = torch.cat([h.valid, torch.ones(B, n_pred, dtype=torch.bool, device=h.ar.device)], 1)
            mask = attention_mask(ar, valid)[:, L:]           # the predictor's rows (B, 1 + c, L + 1 + c)
            pos = h.n_valid[:, None] + torch.arange(n_pred, device=h.ar.device)   # (B, 1 + c)
            h.context = (n_pred, mask, self.vlm.rotary(pos))
        return h.context[1], h.context[2]

    def hidden_cached(self, h: KVCache, state, x_tau, tau, io=None):
        """Predictor tokens attend over [h_l ; own k, v] at every layer: (B, 1 + c, Dp)."""
        io_set, xp = self._pred_inputs(state, x_tau, tau, io)
        mask, rope = self._cached_context(h, xp.shape[1])
        for blk, past in zip(self.predictor.blocks, h.kv):
            (xp,), _ = mot_layer([blk], [xp], [rope], mask, past=past)
        return self.predictor.final_norm(xp), io_set

    def velocity(self, h: KVCache, state, x_tau, tau, io=None):
        """v_theta(x_tau, o) from the cache h: (B, c, *elem_shape)."""
        hp, io_set = self.hidden_cached(h, state, x_tau, tau, io)
        return io_set.decode(hp[:, 1:])

    @torch.no_grad()
    def sample(self, image, tokens, valid, state, io=None, steps: int = 10, noise=None, use_cache=True):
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


def parameter_table(cfg: ModelConfig, io=("points",)) -> dict:
    """Parameter counts per part, built on the meta device (no memory allocated)."""
    with torch.device("meta"):
        m = MotoVLA(cfg, io)
    return {"vision_encoder": count_parameters(m.vlm.vision),
            "vlm_decoder": count_parameters(m.vlm) - count_parameters(m.vlm.vision),
            "vlm_total": count_parameters(m.vlm),
            "predictor_transformer": sum(p.numel() for p in m.predictor.transformer_parameters().values()),
            "predictor_io": sum(count_parameters(s) for s in m.predictor.io.values()),
            "total": count_parameters(m)}
