"""Checkpoints: save atomically, load with ``weights_only=True``, check what is inside.

Checkpoints (``outputs_root()/checkpoints/<preset>/stage<N>.pt``) are plain
dicts, loadable with ``torch.load(path, weights_only=True)``::

    {"stage": 0, "model": state_dict, "config": ModelConfig.to_dict(),
     "tokenizer": Tokenizer.to_dict(), "git_revision": str, "metrics": {...},
     "history": {"step": [...], "loss": [...]}, "settings": {...}}

Later stages start from stage 0 with :func:`load_stage0` / :func:`motovla_from_stage0`.
"""
from __future__ import annotations

from pathlib import Path

import torch

from ..model import VLM, ModelConfig, MotoVLA
from ..model.tokenizer import Tokenizer
from ..presets import current_preset
from ..utils import atomic_path, git_revision, outputs_root

CHECKPOINT_KEYS = ("stage", "model", "config", "tokenizer", "git_revision")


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
