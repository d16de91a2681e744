"""What stage 1 and stage 2 share: the episode-level train/validation split, per-axis
normalisation statistics, and the small cache of video frames behind their batch functions.

**The split is by episode**, never by frame: two frames of one episode show the same scene,
so a frame-level split would let a model pass validation by remembering scenes. Each
episode gets a key ``u = default_rng([split_seed, seed]).random()`` from its own seed only
(so the same episode falls on the same side in every lifted variant and in both stages);
within each task the ``round(val_fraction * n_task)`` episodes with the smallest keys are
validation, and if that leaves no validation episode at all (tiny datasets), the episode
with the smallest key overall is.
"""
from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..utils import BadInput, check_float

SPLITS = ("train", "val")


def split_key(seed: int, split_seed: int = 0) -> float:
    """The episode's key in [0, 1): a seeded uniform number from its seed alone."""
    return float(np.random.default_rng([int(split_seed), int(seed) % 2**32]).random())


def episode_split(seeds, tasks, val_fraction: float = 0.1, split_seed: int = 0) -> np.ndarray:
    """(E,) bool, True for validation episodes (the rule of the module docstring)."""
    check_float("val_fraction", val_fraction, -1e-12, 0.9)
    seeds, tasks = list(seeds), list(tasks)
    keys = np.array([split_key(s, split_seed) for s in seeds])
    val = np.zeros(len(seeds), bool)
    for task in sorted(set(tasks)):
        idx = np.flatnonzero(np.array(tasks) == task)
        n_val = int(round(val_fraction * len(idx)))
        val[idx[np.argsort(keys[idx])[:n_val]]] = True
    if val_fraction > 0 and not val.any() and len(seeds) >= 2:
        val[np.argmin(keys)] = True
    return val


def check_split(split: str) -> str:
    if split not in SPLITS:
        raise BadInput(f"split must be one of {SPLITS}, got {split!r}")
    return split


@dataclass
class AxisStats:
    """Per-axis mean and standard deviation of one quantity; ``normalize`` is (x - mean) / std."""

    mean: np.ndarray  # (D,) per-axis mean over the training split
    std: np.ndarray   # (D,) per-axis standard deviation (population, ddof=0), floored at 1e-6

    def normalize(self, x):
        return (x - _like(self.mean, x)) / _like(self.std, x)

    def denormalize(self, x):
        return x * _like(self.std, x) + _like(self.mean, x)

    def to_dict(self) -> dict:
        """Plain lists, for a checkpoint (``torch.load(weights_only=True)`` reads them)."""
        return {"mean": [float(v) for v in self.mean], "std": [float(v) for v in self.std]}

    @classmethod
    def from_dict(cls, d: dict) -> AxisStats:
        return cls(np.asarray(d["mean"], np.float64), np.asarray(d["std"], np.float64))


def _like(v: np.ndarray, x):
    """``v`` as an array of x's kind (numpy or torch) that broadcasts over x's last axis."""
    if isinstance(x, np.ndarray):
        return v.astype(x.dtype)
    import torch
    return torch.as_tensor(v, dtype=x.dtype, device=x.device)


class Moments:
    """Running per-axis sums, so the statistics of a large split need no big array."""

    def __init__(self, D: int):
        self.n, self.s, self.s2 = 0, np.zeros(D), np.zeros(D)

    def add(self, x: np.ndarray) -> None:
        x = np.asarray(x, np.float64).reshape(-1, len(self.s))  # (N, D)
        self.n += len(x)
        self.s += x.sum(0)
        self.s2 += (x ** 2).sum(0)

    def stats(self, what: str) -> AxisStats:
        if self.n == 0:
            raise BadInput(f"no training values to compute the {what} statistics from (empty training split)")
        mean = self.s / self.n
        return AxisStats(mean, np.sqrt(np.maximum(self.s2 / self.n - mean ** 2, 0.0)).clip(1e-6))


class FrameCache:
    """The RGB frames (T, H, W, 3) of recently used episodes, least recently used dropped first.
    With ``image_size`` S the frames are kept resized to (T, S, S, 3) (the VLM's input size, by
    the VLM's own resize), so a whole classroom dataset fits in memory for training."""

    def __init__(self, size: int, image_size: int | None = None):
        self.size, self.frames, self.image_size = int(size), OrderedDict(), image_size

    def get(self, path: Path, seed: int) -> np.ndarray:
        from .episode import load_frames

        key = str(path)
        if key not in self.frames:
            rgb = load_frames(path, seed)
            self.frames[key] = rgb if self.image_size is None else resize_frames(rgb, self.image_size)
            while len(self.frames) > self.size:
                self.frames.popitem(last=False)
        self.frames.move_to_end(key)
        return self.frames[key]


def preload(cache: FrameCache, paths, seeds, progress: bool = False, desc: str = "frames") -> None:
    """Load every episode's frames into ``cache`` now (training then never waits on a file)."""
    from tqdm import tqdm

    for path, seed in tqdm(list(zip(paths, seeds)), desc=desc, disable=not progress, leave=False):
        cache.get(path, seed)


def resize_frames(rgb: np.ndarray, size: int) -> np.ndarray:
    """(T, H, W, 3) uint8 -> (T, size, size, 3) uint8, bilinear with antialiasing (as ``model/vlm.py``)."""
    import torch
    import torch.nn.functional as F

    if rgb.shape[1:3] == (size, size):
        return rgb
    x = torch.from_numpy(rgb).permute(0, 3, 1, 2).float()                       # (T, 3, H, W)
    x = F.interpolate(x, size=(size, size), mode="bilinear", antialias=True, align_corners=False)
    return x.round().clamp(0, 255).to(torch.uint8).permute(0, 2, 3, 1).numpy()  # (T, S, S, 3)
