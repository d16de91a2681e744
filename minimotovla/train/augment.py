"""Image augmentation of stages 1 and 2: colour jitter and a small random shift.

The paper augments its training images; here each sample gets, from its own generator:

- brightness x b, b ~ U(1 - j, 1 + j); contrast about the image mean x c, c ~ U(1 - j, 1 + j);
  saturation (blend with the grey image) x s, s ~ U(1 - j, 1 + j); then clipped to [0, 1];
- a shift of up to ``shift`` pixels in x and y (edges repeated), a stand-in for random crops
  that keeps the image size.

Points and actions are not changed: a few pixels of shift is a small perturbation of the
camera, which the policy should tolerate anyway.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import torch
import torch.nn.functional as F


@dataclass(frozen=True)
class AugmentConfig:
    jitter: float = 0.2   # j: brightness, contrast and saturation factors drawn from U(1 - j, 1 + j)
    shift: int = 4        # largest shift in pixels (at the stored image size), each axis
    enabled: bool = True  # False: images pass unchanged

    def to_dict(self) -> dict:
        return asdict(self)


def augment(images: torch.Tensor, rngs, cfg: AugmentConfig) -> torch.Tensor:
    """(B, 3, H, W) in [0, 1] -> augmented (B, 3, H, W); ``rngs``: one numpy generator per sample."""
    if not cfg.enabled:
        return images
    return torch.stack([_one(img, rng, cfg) for img, rng in zip(images, rngs)])


def _one(img: torch.Tensor, rng: np.random.Generator, cfg: AugmentConfig) -> torch.Tensor:
    b, c, s = rng.uniform(1 - cfg.jitter, 1 + cfg.jitter, size=3)
    dx, dy = rng.integers(-cfg.shift, cfg.shift + 1, size=2)
    x = img * b                                                      # brightness
    x = (x - x.mean()) * c + x.mean()                                # contrast
    grey = (x * torch.tensor([0.299, 0.587, 0.114])[:, None, None]).sum(0, keepdim=True)  # (1, H, W)
    x = ((x - grey) * s + grey).clamp(0, 1)                          # saturation
    return shift_image(x, int(dx), int(dy))


def shift_image(img: torch.Tensor, dx: int, dy: int) -> torch.Tensor:
    """(3, H, W) shifted by (dx, dy) pixels, the edges repeated."""
    if dx == 0 and dy == 0:
        return img
    p = max(abs(dx), abs(dy))
    H, W = img.shape[-2:]
    padded = F.pad(img[None], (p, p, p, p), mode="replicate")[0]     # (3, H + 2p, W + 2p)
    return padded[:, p - dy:p - dy + H, p - dx:p - dx + W]
