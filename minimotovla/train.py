"""``python -m minimotovla train --stage N``: the training stages and their checkpoints.

Stage 0 (this version): pretrain the tiny VLM on toy vision-language tasks
over rendered scenes (``minimotovla.stage0``), the stand-in for PaliGemma's
web pretraining. Stages 1 (dynamics) and 2 (actions) are added by later issues
as further entries of ``STAGES``.

Checkpoints (``outputs_root()/checkpoints/<preset>/stage<N>.pt``) are plain
dicts, loadable with ``torch.load(path, weights_only=True)``::

    {"stage": 0, "model": state_dict, "config": ModelConfig.to_dict(),
     "tokenizer": Tokenizer.to_dict(), "git_revision": str, "metrics": {...},
     "history": {"step": [...], "loss": [...]}, "settings": {...}}

Later stages start from stage 0 with :func:`load_stage0` / :func:`motovla_from_stage0`.
"""
from __future__ import annotations

import json
import math
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from . import stage0 as s0
from .model import VLM, ModelConfig, MotoVLA, model_config
from .presets import check_preset, current_preset
from .tokenizer import Tokenizer, build_tokenizer
from .utils import atomic_path, atomic_write_text, get_device, git_revision, outputs_root, set_seed

CHECKPOINT_KEYS = ("stage", "model", "config", "tokenizer", "git_revision")


# ----------------------------------------------------------------------------- checkpoints
def checkpoint_path(preset: str, stage: int, root=None) -> Path:
    return Path(root or outputs_root()) / "checkpoints" / preset / f"stage{stage}.pt"


def save_checkpoint(path, stage: int, model: torch.nn.Module, cfg: ModelConfig, tok: Tokenizer, **extra) -> Path:
    """Write a checkpoint atomically (config, vocabulary and git revision beside the weights)."""
    ckpt = {"stage": int(stage), "model": {k: v.detach().cpu() for k, v in model.state_dict().items()},
            "config": cfg.to_dict(), "tokenizer": tok.to_dict(), "git_revision": git_revision(), **extra}
    with atomic_path(path) as tmp:
        torch.save(ckpt, tmp)
    return Path(path)


def load_checkpoint(path) -> dict:
    """``torch.load(weights_only=True)`` with clear errors for a missing or corrupt file."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"checkpoint {path} not found (train it with python -m minimotovla train)")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 -- any unpickling failure means a corrupt file
        raise ValueError(f"checkpoint {path} is corrupt or not a minimotovla checkpoint: {exc}") from exc
    missing = [k for k in CHECKPOINT_KEYS if k not in ckpt]
    if missing:
        raise ValueError(f"checkpoint {path} lacks {missing}")
    return ckpt


def load_stage0(path=None, preset: str | None = None):
    """(VLM with the stage-0 weights, Tokenizer, ModelConfig, checkpoint dict)."""
    ckpt = load_checkpoint(path or checkpoint_path(preset or current_preset(), 0))
    cfg, tok = ModelConfig.from_dict(ckpt["config"]), Tokenizer.from_dict(ckpt["tokenizer"])
    vlm = VLM(cfg.vlm)
    vlm.load_state_dict(ckpt["model"])
    return vlm, tok, cfg, ckpt


def motovla_from_stage0(path=None, preset: str | None = None, io=("points",)):
    """A MotoVLA whose VLM comes from stage 0 and whose Predictor is fresh: (model, tokenizer)."""
    vlm, tok, cfg, _ = load_stage0(path, preset)
    model = MotoVLA(cfg, io)
    model.vlm.load_state_dict(vlm.state_dict())
    return model, tok


# ----------------------------------------------------------------------------- stage 0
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
    st = s0.stage0_settings(preset)
    steps, batch, lr = steps or st["steps"], batch or st["batch"], lr or st["lr"]
    set_seed(seed)
    device = get_device(device)
    tok = build_tokenizer()
    cfg = model_config(preset, vocab_size=len(tok))
    vlm = VLM(cfg.vlm).to(device)
    train = s0.load_scenes("train", preset, cfg.vlm.vision.image_size, root=root, progress=progress)
    opt = torch.optim.AdamW(vlm.parameters(), lr=lr, betas=(0.9, 0.95), weight_decay=0.01)
    rng, history, t0 = np.random.default_rng(seed), {"step": [], "loss": []}, time.perf_counter()
    bar = tqdm(range(steps), desc="stage 0", disable=not progress)
    for step in bar:
        for g in opt.param_groups:
            g["lr"] = lr_at(step, steps, lr, warmup=min(100, max(1, steps // 10)))
        b = [t.to(device) for t in s0.sample_packed(train, tok, batch, st["per_image"], rng)]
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
        held = s0.load_scenes("heldout", preset, cfg.vlm.vision.image_size, root=root, progress=progress)
        metrics = s0.evaluate(vlm.cpu(), tok, held)
        vlm.to(device)
    settings = {"preset": preset, "steps": steps, "batch": batch, "per_image": st["per_image"], "lr": lr, "seed": seed, "train_seconds": train_s,
                "train_seeds": [s0.TRAIN_SEED_START, s0.TRAIN_SEED_START + st["n_train"]],
                "heldout_seeds": [s0.HELDOUT_SEED_START, s0.HELDOUT_SEED_START + st["n_heldout"]]}
    path = None
    if save:
        path = save_checkpoint(checkpoint_path(preset, 0, root), 0, vlm, cfg, tok, metrics=metrics,
                               history=history, settings=settings)
        atomic_write_text(path.with_suffix(".json"), json.dumps({"metrics": metrics, "settings": settings,
                                                                 "history": history}, indent=1))
    return {"vlm": vlm, "tokenizer": tok, "config": cfg, "metrics": metrics, "history": history,
            "settings": settings, "path": path}


# ----------------------------------------------------------------------------- CLI
def _main_stage0(args) -> int:
    out = train_stage0(args.preset, args.steps, args.batch, args.lr, args.seed, args.device,
                       progress=not args.no_progress)
    m, s = out["metrics"], out["settings"]
    print(f"stage 0 ({s['preset']}): {s['steps']} steps x {s['batch']} images x {s['per_image']} questions "
          f"in {s['train_seconds']:.0f} s, "
          f"final loss {np.mean(out['history']['loss'][-20:]):.3f}")
    if m:
        print(f"held-out scenes (seeds {s['heldout_seeds'][0]}..{s['heldout_seeds'][1] - 1}, n={m['n_scenes']}): "
              f"detection centre error {m['detect_centre_err_px']:.2f} px of the "
              f"{out['config'].vlm.vision.image_size}-px input (median {m['detect_centre_err_median_px']:.2f}), "
              f"IoU {m['detect_iou']:.2f} (IoU>0.5: {m['detect_iou50']:.0%}); yes/no accuracy {m['exists_acc']:.1%}; "
              f"object list exact {m['list_exact']:.1%}, F1 {m['list_f1']:.2f}")
    print(f"checkpoint: {out['path']}")
    return 0


STAGES = {0: _main_stage0}  # later issues add 1 (dynamics) and 2 (actions)


def add_arguments(parser) -> None:
    parser.add_argument("--stage", type=int, required=True, choices=[0, 1, 2], help="which stage to train")
    parser.add_argument("--preset", default=None, help="tiny / smoke / classroom (default: the current preset)")
    parser.add_argument("--steps", type=int, default=None, help="optimiser steps (default: the preset's)")
    parser.add_argument("--batch", type=int, default=None, help="images per batch (default: the preset's)")
    parser.add_argument("--lr", type=float, default=None, help="peak learning rate (default: the preset's)")
    parser.add_argument("--seed", type=int, default=0, help="training seed")
    parser.add_argument("--device", default=None, help="cpu (default), cuda, auto")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")


def main(args) -> int:
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.stage not in STAGES:
        print(f"error: stage {args.stage} is not implemented in this version (only: {sorted(STAGES)})")
        return 2
    return STAGES[args.stage](args)
