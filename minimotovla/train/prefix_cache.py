"""A frozen VLM's KV cache h of every training frame, computed once (``--freeze-vlm --cache-copies K``).

When the VLM is frozen, stage 1 or 2 trains the Predictor alone, and the Predictor reads the VLM only
through its per-layer keys and values h = [(k_l, v_l)]_l of the prefix (image + instruction,
``MotoVLA.encode_prefix``). h of a frame depends on nothing that trains, so it can be computed
once, before training, instead of at every step. The only thing that changes h between steps is
the image augmentation (``train/augment.py``); the cache therefore keeps ``copies`` augmented
versions of every frame, drawn once, and each training sample picks one of them at random::

    h[k, j] = encode_prefix(augment(I_j, rng[seed, k, j]), l_j)      k < copies, j a training sample
    step s, sample i:  j ~ U(training samples),  k ~ U(0 .. copies - 1)       (one rng per step)

With augmentation off (or ``copies`` covering every draw) this is the same function as the joint
pass of ``stage2.action_loss(frozen_vlm=True)`` or ``stage1.masked_points_loss``, only faster; with augmentation on it sees
``copies`` draws per frame instead of a fresh one at every step (docs/deviations.md,
"Stage 2 with the VLM frozen"). Memory: copies x samples x depth x 2 x L x head_dim floats
in float32 (classroom: about 0.5 GB per copy for stage 2's labeled frames, about twice that for stage 1's
videos; the frozen preset's 150 labeled demos per task, 16187 training frames: about 1.2 GB per copy, a run's
peak 6.4-7.8 GB with 4 copies); half that in bfloat16.

**Precision.** A bfloat16 cache (``dtype``, the training pass in bf16: ``loop.storage_dtype``) is also
*computed* in bfloat16 (autocast): its keys and values then differ from the float32 pass's by about 0.5 %
of their norm (0.16 % from storing them in bfloat16 alone), the encoding runs about twice as fast and the
cache takes half the memory. Under ``train --procs N`` the N processes build it together, each a share of
the frames under every copy (so each reads only its share of the images), into one tensor in shared memory
(``parallel.py``).

A cache is built from a function ``frames(a, b)`` that returns the un-augmented images (B, 3, H, W)
and instructions of samples a..b-1: :func:`stage2_frames` (labeled frames) and
``stage1.video_frames`` (the stage-1 mixture).
"""
from __future__ import annotations

import numpy as np
import torch

from ..datasets.stage2 import make_batch
from ..model.attention import KVCache
from ..utils import BadInput
from .augment import AugmentConfig, augment
from .runs import tokens_for

AUG_STREAM = 3  # the augmentation generators of the cache: rng([seed, copy, sample, AUG_STREAM])


class PrefixCache:
    """h of ``n`` training samples (``frames(a, b)``: their images and instructions) under ``copies``
    augmentation draws; ``instructions``: every prompt the samples use (one padding width for all)."""

    def __init__(self, model, tok, n: int, frames, instructions, copies: int, aug: AugmentConfig, seed: int,
                 batch: int = 256, progress: bool = False, dtype: torch.dtype = torch.float32, dist=None):
        import time

        from tqdm import tqdm

        from .loop import Dist
        from .parallel import barrier

        if copies < 1:
            raise ValueError(f"a prefix cache needs at least one copy, got {copies}")
        self.copies, self.n, self._frames, self.dtype = int(copies), int(n), frames, dtype
        dist, t0 = dist or Dist(), time.perf_counter()
        tokens, valid = tokens_for(tok, list(dict.fromkeys(instructions)))      # one padding for all
        self._width = tokens.shape[1]
        model.eval()
        with torch.no_grad():
            self._allocate(*self._encode(model, tok, 0, 1, 0, aug, seed), dist)   # shapes from one frame
            starts = list(range(0, self.n, batch))[dist.rank::dist.world]      # this process's share of the
            mine = [(k, s) for k in range(self.copies) for s in starts]          # frames, under every copy
            for k, s in tqdm(mine, desc="VLM cache", disable=not (progress and dist.main), leave=False):
                self._store(k, s, *self._encode(model, tok, s, min(s + batch, self.n), k, aug, seed))
        barrier(dist)                                                              # every share is written
        self._frames = None                                                        # the data is not kept
        if progress and dist.main:
            print(f"VLM cache: {self.copies} copies x {self.n} frames in {time.perf_counter() - t0:.0f} s "
                  f"({self.nbytes() / 1e9:.1f} GB, {dist.world} process{'es' if dist.world > 1 else ''})", flush=True)

    @classmethod
    def from_tensors(cls, kv: list, valid: torch.Tensor) -> PrefixCache:
        """A cache of given tensors: per layer (K, N, 2, Hkv, L, hd) keys and values, valid (N, L) (speed tests)."""
        self = cls.__new__(cls)
        self.kv, self.valid = list(kv), valid
        self.copies, self.n, self._frames, self._width = kv[0].shape[0], kv[0].shape[1], None, None
        self.dtype = kv[0].dtype
        return self

    def _allocate(self, layers: list, valid: torch.Tensor, dist) -> None:
        """self.kv[l]: (K, N, 2, Hkv, L, hd) keys and values of layer l; self.valid (N, L); the shapes of
        one encoded batch. Under ``train --procs N`` in shared memory, written by all (``parallel.py``)."""
        from .parallel import shared_empty

        self.kv = [shared_empty((self.copies, self.n, *t.shape[1:]), self.dtype, dist) for t in layers]
        self.valid = shared_empty((self.n, valid.shape[1]), valid.dtype, dist)

    def _store(self, k: int, a: int, layers: list, valid: torch.Tensor) -> None:
        """Write one batch's h (samples a.., copy k) in place: memory for the cache alone, no stacked copy."""
        for cache, t in zip(self.kv, layers):
            cache[k, a:a + len(t)] = t
        self.valid[a:a + len(valid)] = valid                                       # the same in every copy

    def _encode(self, model, tok, a: int, b: int, k: int, aug: AugmentConfig, seed: int):
        """Layers' stacked (k, v) (B, 2, Hkv, L, hd) and valid (B, L) of samples a..b under copy k."""
        image, instructions = self._frames(a, b)
        image = augment(image, [np.random.default_rng([seed, k, j, AUG_STREAM]) for j in range(a, b)], aug)
        tokens, valid = tokens_for(tok, instructions)
        tokens, valid = _pad(tokens, self._width, 0), _pad(valid, self._width, False)  # (B, T) at the common width
        device = _device(model)
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=self.dtype == torch.bfloat16):
            h = model.encode_prefix(image.to(device), tokens.to(device), valid.to(device))
        return [torch.stack([kk, vv], 1).cpu() for kk, vv in h.kv], h.valid.cpu()

    def nbytes(self) -> int:
        return sum(t.numel() * t.element_size() for t in self.kv) + self.valid.numel()

    def get(self, j: np.ndarray, k: np.ndarray, device=None) -> KVCache:
        """h of samples ``j`` (B,) under copies ``k`` (B,), as the KVCache ``MotoVLA.velocity`` reads (in the
        cache's dtype: a bfloat16 cache is read under autocast, ``loop.autocast``)."""
        j, k = torch.as_tensor(np.asarray(j), dtype=torch.long), torch.as_tensor(np.asarray(k), dtype=torch.long)
        kv = [t[k, j].to(device).unbind(1) for t in self.kv]                      # per layer (B, Hkv, L, hd) x 2
        valid = self.valid[j].to(device)                                           # (B, L)
        return KVCache(kv, torch.zeros(valid.shape, dtype=torch.long, device=device), valid)


def with_prefix(model, batch: dict) -> dict:
    """``batch`` with the frozen VLM's h of its images and prompts, computed once (float32, no gradient): the
    validation batch, whose loss a frozen VLM then costs a Predictor pass (the same function as the joint pass)."""
    model.eval()
    with torch.no_grad():
        h = model.encode_prefix(batch["image"], batch["tokens"], batch["valid"])
    return {**batch, "h": h}


def check_copies(copies: int, freeze_vlm: bool) -> None:
    """A stage's ``cache_copies`` setting: >= 0, and > 0 only with a frozen VLM (BadInput otherwise)."""
    if copies < 0 or (copies and not freeze_vlm):
        raise BadInput(f"cache_copies ({copies}) must be >= 0 and needs freeze_vlm (a VLM that trains changes h)")


def stage2_frames(ds, rows):
    """``frames`` of the stage-2 samples ``rows`` ((N, 2) episode, frame) of a labeled dataset."""
    rows = np.asarray(rows, int).reshape(-1, 2)                                    # (N, 2)

    def frames(a: int, b: int):
        batch = make_batch(ds, rows[a:b])
        return batch["image"], batch["instruction"]
    return frames


def _pad(t: torch.Tensor, width: int, value) -> torch.Tensor:
    """(B, T) padded at the end to (B, width)."""
    return torch.nn.functional.pad(t, (0, width - t.shape[1]), value=value)


def _device(model) -> torch.device:
    return next(model.parameters()).device
