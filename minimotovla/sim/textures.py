"""Procedural textures generated in code (no image files).

A point tracker cannot lock onto a flat colour, and real grippers, hands and
objects are not flat, so every moving thing gets a speckle pattern: a
grey-level noise image (blurred at two scales) multiplied by the material's
colour. Textures are MuJoCo "cube" textures, which map onto boxes face by face
and onto capsules/cylinders/spheres by direction, and move with the geom.
"""
from __future__ import annotations

import mujoco
import numpy as np

TEXTURE_SIZE = 64  # pixels per face side


def speckle(size: int, contrast: float, seed: int) -> np.ndarray:
    """(size, size) grey levels in [1 - contrast, 1]: fine and coarse blobs."""
    rng = np.random.default_rng(seed)
    fine = rng.random((size, size))
    coarse = np.kron(rng.random((size // 8, size // 8)), np.ones((8, 8)))
    img = 0.6 * fine + 0.4 * coarse  # (size, size)
    img = (img - img.min()) / (np.ptp(img) + 1e-9)
    return 1.0 - contrast + contrast * img


def stripes(size: int, period: int, contrast: float, seed: int) -> np.ndarray:
    """(size, size) grey levels: woven stripes plus a little speckle (a towel)."""
    u = np.arange(size)
    bands = ((u[:, None] // period + u[None, :] // period) % 2).astype(float)  # (size, size)
    return (1.0 - contrast) + contrast * (0.75 * bands + 0.25 * speckle(size, 1.0, seed))


def add_texture_material(spec: mujoco.MjSpec, name: str, grey: np.ndarray, rgba,
                         kind=mujoco.mjtTexture.mjTEXTURE_CUBE, texrepeat=(1, 1)) -> str:
    """Register ``grey`` (H, W) in [0, 1] as texture + material ``name``; return the name."""
    img = np.repeat((np.clip(grey, 0, 1) * 255).astype(np.uint8)[..., None], 3, axis=2)  # (H, W, 3)
    tex = spec.add_texture(name=f"{name}_tex", type=kind, width=img.shape[1], height=img.shape[0], nchannel=3)
    tex.data = img.tobytes()
    mat = spec.add_material(name=name, rgba=list(rgba), texrepeat=list(texrepeat), specular=0.2, shininess=0.2)
    mat.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = f"{name}_tex"
    return name


def add_speckle_material(spec: mujoco.MjSpec, name: str, rgba, contrast: float = 0.5, seed: int = 0) -> str:
    """A speckled material of colour ``rgba`` (the texture multiplies the colour)."""
    return add_texture_material(spec, name, speckle(TEXTURE_SIZE, contrast, seed), rgba)
