"""The tiny PaliGemma-like VLM: a SigLIP-like vision encoder + a Gemma-like decoder.

- :class:`VisionEncoder` -- SigLIP-like ViT: patches (a linear map, or a residual
  conv stem, :class:`ResNetStem`) -> learned absolute positions ->
  pre-LayerNorm blocks (GELU MLP) -> final LayerNorm; optionally a per-patch
  segmentation head (:meth:`VisionEncoder.aux_logits`, stage 0's auxiliary loss).
- :class:`VLM` -- PaliGemma-like: a linear projector maps the patch features
  to the Gemma-like decoder (RMSNorm, rotary positions, gated-GELU MLP,
  embeddings scaled by sqrt(width), LM head tied to the embedding). Image and
  prompt attend bidirectionally (prefix-LM), answer tokens causally
  (the rule in ``attention.py``).
"""
from __future__ import annotations

import math
from typing import TYPE_CHECKING

import torch
import torch.nn as nn
import torch.nn.functional as F

from .attention import Block, RMSNorm, Rotary, attention_mask, mot_layer
from .config import VisionConfig, VLMConfig

if TYPE_CHECKING:
    import numpy as np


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


def images_from_uint8(rgb: torch.Tensor | np.ndarray) -> torch.Tensor:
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

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        B, N, D = x.shape
        q, k, v = self.qkv(self.norm1(x)).view(B, N, 3, self.n_heads, D // self.n_heads).permute(2, 0, 3, 1, 4)
        y = F.scaled_dot_product_attention(q, k, v)                          # (B, H, N, D/H)
        x = x + self.proj(y.transpose(1, 2).reshape(B, N, D))
        return x + self.fc2(F.gelu(self.fc1(self.norm2(x)), approximate="tanh"))


def _stem(cfg: VisionConfig) -> nn.Module:
    """Image -> (B, width, S/patch, S/patch). "patch": SigLIP's linear patch embedding; "resnet": two
    stride-2 3x3 convolutions, each followed by a pre-activation residual block, then a patch/4 patchify,
    the same token grid (early convolutions help small ViTs trained from scratch; Xiao et al. 2021;
    :class:`ResNetStem`)."""
    if cfg.stem == "patch":
        return nn.Conv2d(3, cfg.width, cfg.patch_size, stride=cfg.patch_size)
    if cfg.stem != "resnet" or cfg.patch_size % 4:
        raise ValueError(f"stem must be 'patch' or 'resnet' (resnet needs patch_size % 4 == 0), "
                         f"got {cfg.stem!r}, patch_size {cfg.patch_size}")
    return ResNetStem(cfg.width, cfg.patch_size)


def _norm(channels: int) -> nn.GroupNorm:
    return nn.GroupNorm(min(8, channels // 4), channels)     # batch-independent: train and eval agree


class ResBlock(nn.Module):
    """Pre-activation residual block: x + conv(gelu(norm(conv(gelu(norm(x))))))."""

    def __init__(self, ch: int):
        super().__init__()
        self.body = nn.Sequential(_norm(ch), nn.GELU(), nn.Conv2d(ch, ch, 3, 1, 1),
                                  _norm(ch), nn.GELU(), nn.Conv2d(ch, ch, 3, 1, 1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.body(x)


class ResNetStem(nn.Module):
    """(B, 3, S, S) -> (B, width, S/patch, S/patch): conv stride 2 + residual block (width/4 channels),
    conv stride 2 + residual block (width/2), then a (patch/4)-stride patchify to ``width``.

    Initialisation: PyTorch's default (uniform, variance 1/(3 fan_in)) shrinks the signal at every
    layer, so the stem's tokens arrive washed out next to the position embedding; Kaiming-normal
    convolutions keep unit scale, and a final GroupNorm sets the token scale explicitly.
    """

    def __init__(self, width: int, patch: int):
        super().__init__()
        c1, c2, k = width // 4, width // 2, patch // 4
        self.net = nn.Sequential(nn.Conv2d(3, c1, 3, 2, 1), ResBlock(c1), _norm(c1), nn.GELU(),
                                 nn.Conv2d(c1, c2, 3, 2, 1), ResBlock(c2), _norm(c2), nn.GELU(),
                                 nn.Conv2d(c2, width, k, stride=k), _norm(width))
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, nonlinearity="relu")
                nn.init.zeros_(m.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


def sincos_positions(grid: int, width: int) -> torch.Tensor:
    """2D sine-cosine positions of a row-major ``grid`` x ``grid`` token grid: (grid**2, width).

    Half the channels encode the row, half the column; each half holds sin and cos of
    u = (i + 0.5) / grid at width/4 frequencies from 0.25 to grid/2 cycles across the image,
    so a linear read-out recovers a token's place (and neighbouring tokens start similar).
    """
    if width % 4:
        raise ValueError(f"sincos positions need a width divisible by 4, got {width}")
    u = (torch.arange(grid, dtype=torch.float32) + 0.5) / grid                  # (G,)
    f = torch.logspace(-2, math.log2(grid / 2), width // 4, base=2.0)           # (W/4,) cycles
    ang = 2 * torch.pi * u[:, None] * f[None]                                   # (G, W/4)
    axis = torch.cat([torch.sin(ang), torch.cos(ang)], 1)                       # (G, W/2)
    rows = axis[:, None, :].expand(grid, grid, -1)                              # (Gy, Gx, W/2)
    cols = axis[None, :, :].expand(grid, grid, -1)
    return torch.cat([rows, cols], -1).reshape(grid * grid, width)              # (G*G, W)


def initial_positions(cfg: VisionConfig) -> torch.Tensor:
    """The starting value of the learned position embedding, (1, n_patches, width)."""
    if cfg.pos_init == "random":
        return torch.randn(1, cfg.n_patches, cfg.width) * 0.02
    if cfg.pos_init == "sincos":
        return sincos_positions(cfg.image_size // cfg.patch_size, cfg.width)[None]
    raise ValueError(f"pos_init must be 'random' or 'sincos', got {cfg.pos_init!r}")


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
        self.pos = nn.Parameter(initial_positions(cfg))                     # (1, P, Dv), learned
        self.blocks = nn.ModuleList([ViTBlock(cfg.width, cfg.n_heads, cfg.mlp_dim) for _ in range(cfg.depth)])
        self.norm = nn.LayerNorm(cfg.width, eps=1e-6)
        k, c = cfg.aux_classes, cfg.aux_cells
        self.aux_head = nn.Linear(cfg.width, c * c * k) if k else None     # per-patch segmentation (stage 0)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.patch(x).flatten(2).transpose(1, 2) + self.pos              # (B, P, Dv), row-major grid
        for blk in self.blocks:
            x = blk(x)
        return self.norm(x)

    def aux_logits(self, tokens: torch.Tensor) -> torch.Tensor:
        """Per-cell class logits of the segmentation head: tokens (B, P, Dv) -> (B, G, G, K),
        G = grid * aux_cells (row = image y), K = aux_classes."""
        if self.aux_head is None:
            raise ValueError("this VisionEncoder has no aux head (VisionConfig.aux_classes = 0)")
        B, g, c, k = tokens.shape[0], self.cfg.image_size // self.cfg.patch_size, self.cfg.aux_cells, self.cfg.aux_classes
        out = self.aux_head(tokens).view(B, g, g, c, c, k)                 # (B, gy, gx, cy, cx, K)
        return out.permute(0, 1, 3, 2, 4, 5).reshape(B, g * c, g * c, k)  # (B, gy cy, gx cx, K)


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

    def encode_image(self, image: torch.Tensor) -> torch.Tensor:
        """The SigLIP-like encoder's tokens (before the projector): (B, 3, H, W) in [0, 1] -> (B, P, Dv)."""
        return self.vision(preprocess_image(image, self.cfg.vision.image_size))

    def embed_sequence(self, image: torch.Tensor, tokens: torch.Tensor, ar: torch.Tensor | None = None,
                       valid: torch.Tensor | None = None, image_index: torch.Tensor | None = None,
                       vision: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Image tokens followed by text tokens.

        image (B_img, 3, H, W) in [0, 1]; tokens (B, T) ids; ar, valid (B, T) (default:
        all-prefix, all valid). Row b shows image ``image_index[b]`` (default: image b), so
        several questions about one image share one pass of the encoder; ``vision`` (B_img, P, Dv)
        passes that pass's output in when the caller has it already.
        Returns x (B, P + T, D), ar and valid (B, P + T).
        """
        B, T = tokens.shape
        n_img = image.shape[0] if vision is None else vision.shape[0]
        if image_index is None and n_img != B:
            raise ValueError(f"image batch {n_img} != tokens batch {B}")
        if image_index is not None:
            if image_index.shape != (B,):
                raise ValueError(f"image_index must be ({B},), got {tuple(image_index.shape)}")
            if int(image_index.min()) < 0 or int(image_index.max()) >= n_img:
                raise ValueError(f"image_index must be in [0, {n_img}), "
                                 f"got {int(image_index.min())}..{int(image_index.max())}")
        if int(tokens.max()) >= self.cfg.vocab_size or int(tokens.min()) < 0:
            raise ValueError(f"token ids must be in [0, {self.cfg.vocab_size}), got {int(tokens.min())}..{int(tokens.max())}")
        ar = torch.zeros_like(tokens) if ar is None else ar
        valid = torch.ones_like(tokens, dtype=torch.bool) if valid is None else valid.bool()
        feats = self.encode_image(image) if vision is None else vision          # (B_img, P, Dv)
        img = self.projector(feats if image_index is None else feats[image_index])  # (B, P, D)
        txt = self.embed(tokens) * math.sqrt(self.cfg.width)   # Gemma scales embeddings
        P = img.shape[1]
        ones = torch.ones(B, P, dtype=torch.bool, device=tokens.device)
        return (torch.cat([img, txt], 1), torch.cat([torch.zeros_like(ones, dtype=ar.dtype), ar], 1),
                torch.cat([ones, valid], 1))

    def hidden(self, image: torch.Tensor, tokens: torch.Tensor, ar: torch.Tensor | None = None,
               valid: torch.Tensor | None = None, segment: torch.Tensor | None = None,
               text_pos: torch.Tensor | None = None, image_index: torch.Tensor | None = None,
               vision: torch.Tensor | None = None) -> torch.Tensor:
        """Final (normed) hidden states of every token, image tokens first: (B, P + T, D).

        Unpacked rows (one question each, ``segment`` None) use PaliGemma's prefix-LM: image
        and prompt attend to each other, the answer causally -- the pattern of inference.
        Packed batches (several questions about one image in one row) pass ``segment`` (B, T)
        >= 1 (one id per question) and ``text_pos`` (B, T) (each question's own positions
        0, 1, ...): each question then sees the image and itself only, at the positions it
        would have alone. The approximation: packed image tokens see no prompt (they would
        see several), where inference lets them see theirs.
        """
        x, ar_all, valid_all = self.embed_sequence(image, tokens, ar, valid, image_index, vision)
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
        return self.final_norm(x)

    def forward(self, image: torch.Tensor, tokens: torch.Tensor, ar: torch.Tensor | None = None,
                valid: torch.Tensor | None = None, segment: torch.Tensor | None = None,
                text_pos: torch.Tensor | None = None, image_index: torch.Tensor | None = None,
                vision: torch.Tensor | None = None) -> torch.Tensor:
        """Stage-0 language model: logits (B, T, vocab) at the text positions (see :meth:`hidden`)."""
        x = self.hidden(image, tokens, ar, valid, segment, text_pos, image_index, vision)
        return x[:, -tokens.shape[1]:] @ self.embed.weight.T          # tied LM head (B, T, V)
