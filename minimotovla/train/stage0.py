"""Stage 0: pretrain the tiny VLM on toy vision-language questions (the stand-in for PaliGemma's
web pretraining, which the paper downloads).

The data (scenes, questions, vocabulary) is ``stage0_data.py``, the held-out
metrics ``stage0_eval.py``. The loss is the cross-entropy of the answer tokens
only (prefix-LM: the prompt is given, not predicted)::

    L = - sum_{answer tokens k} log p(y_k | image, prompt, y_<k)
"""
from __future__ import annotations

import json
import math
import time

import numpy as np
import torch
import torch.nn.functional as F

from ..model import VLM, model_config
from ..presets import check_preset, current_preset
from ..utils import atomic_write_text, get_device, set_seed
from .checkpoint import checkpoint_path, save_checkpoint
from .stage0_data import (
    HELDOUT_SEED_START,
    TRAIN_SEED_START,
    build_tokenizer,
    load_scenes,
    sample_packed,
    stage0_settings,
)
from .stage0_eval import evaluate as evaluate_vlm


def lr_at(step: int, total: int, lr: float, warmup: int) -> float:
    """Linear warm-up, then cosine decay to 10 % of ``lr``."""
    if step < warmup:
        return lr * (step + 1) / warmup
    frac = (step - warmup) / max(1, total - warmup)
    return lr * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * frac)))


def stage0_loss(vlm, images, tokens, ar, valid, targets, segment=None, text_pos=None):
    """Cross-entropy of the answer tokens (prefix-LM: the prompt is not predicted)."""
    logits = vlm(images, tokens, ar, valid, segment, text_pos)  # (B, T, V)
    return F.cross_entropy(logits.reshape(-1, logits.shape[-1]), targets.reshape(-1), ignore_index=-100)


def train_stage0(preset: str | None = None, steps: int | None = None, batch: int | None = None,
                 lr: float | None = None, seed: int = 0, device=None, progress: bool = True,
                 evaluate: bool = True, save: bool = True, root=None) -> dict:
    """Pretrain the VLM on stage-0 questions; evaluate on held-out scenes; save stage0.pt.

    Returns dict(vlm, tokenizer, config, metrics, history, path).
    """
    from tqdm import tqdm

    preset = check_preset(preset or current_preset())
    st = stage0_settings(preset)
    steps, batch, lr = steps or st["steps"], batch or st["batch"], lr or st["lr"]
    set_seed(seed)
    device = get_device(device)
    tok = build_tokenizer()
    cfg = model_config(preset, vocab_size=len(tok))
    vlm = VLM(cfg.vlm).to(device)
    train = load_scenes("train", preset, cfg.vlm.vision.image_size, root=root, progress=progress)
    opt = torch.optim.AdamW(vlm.parameters(), lr=lr, betas=(0.9, 0.95), weight_decay=0.01)
    rng, history, t0 = np.random.default_rng(seed), {"step": [], "loss": []}, time.perf_counter()
    bar = tqdm(range(steps), desc="stage 0", disable=not progress)
    for step in bar:
        for g in opt.param_groups:
            g["lr"] = lr_at(step, steps, lr, warmup=min(100, max(1, steps // 10)))
        b = [t.to(device) for t in sample_packed(train, tok, batch, st["per_image"], rng)]
        loss = stage0_loss(vlm, *b)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(vlm.parameters(), 1.0)
        opt.step()
        history["step"].append(step), history["loss"].append(loss.item())
        bar.set_postfix(loss=f"{history['loss'][-1]:.3f}")
    train_s = time.perf_counter() - t0
    metrics = {}
    if evaluate:
        held = load_scenes("heldout", preset, cfg.vlm.vision.image_size, root=root, progress=progress)
        metrics = evaluate_vlm(vlm.cpu(), tok, held)
        vlm.to(device)
    settings = {"preset": preset, "steps": steps, "batch": batch, "per_image": st["per_image"], "lr": lr, "seed": seed,
                "train_seconds": train_s,
                "train_seeds": [TRAIN_SEED_START, TRAIN_SEED_START + st["n_train"]],
                "heldout_seeds": [HELDOUT_SEED_START, HELDOUT_SEED_START + st["n_heldout"]]}
    path = None
    if save:
        path = save_checkpoint(checkpoint_path(preset, 0, root), 0, vlm, cfg, tok, metrics=metrics,
                               history=history, settings=settings)
        atomic_write_text(path.with_suffix(".json"), json.dumps({"metrics": metrics, "settings": settings,
                                                                 "history": history}, indent=1))
    return {"vlm": vlm, "tokenizer": tok, "config": cfg, "metrics": metrics, "history": history,
            "settings": settings, "path": path}
