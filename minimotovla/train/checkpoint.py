"""Checkpoints: save atomically, load with ``weights_only=True``, check what is inside.

Checkpoints (``outputs_root()/checkpoints/<preset>/stage<N>.pt``) are plain
dicts, loadable with ``torch.load(path, weights_only=True)``::

    {"stage": 0, "model": state_dict, "config": ModelConfig.to_dict(),
     "tokenizer": Tokenizer.to_dict(), "git_revision": str, "metrics": {...},
     "history": {"step": [...], "loss": [...]}, "settings": {...}}

Later stages start from stage 0 with :func:`load_stage0` / :func:`motovla_from_stage0`.
"""
from __future__ import annotations

import hashlib
from pathlib import Path

import torch

from ..model import VLM, ModelConfig, MotoVLA
from ..model.tokenizer import Tokenizer
from ..presets import current_preset, data_preset
from ..utils import BadInput, atomic_path, git_revision, outputs_root, repo_root
from .stage0_data import stage0_config

CHECKPOINT_KEYS = ("stage", "model", "config", "tokenizer", "git_revision")


def checkpoint_path(preset: str, stage: int, root=None) -> Path:
    """``<root>/checkpoints/<preset>/stage<stage>.pt`` (stage 0; ``long`` shares the classroom's)."""
    return Path(root or outputs_root()) / "checkpoints" / data_preset(preset) / f"stage{stage}.pt"


def shipped_stage0_path(preset: str) -> Path | None:
    """``data/stage0_<preset>.pt`` of the checkout (a stage-0 backbone shipped with the repository), if any."""
    root = repo_root()
    return None if root is None else root / "data" / f"stage0_{data_preset(preset)}.pt"


def find_stage0(preset: str, root=None) -> Path | None:
    """The stage-0 backbone to use for ``preset``: the shipped one if present, else the one trained
    here (``checkpoint_path(preset, 0)``), else None (train it)."""
    for path in (shipped_stage0_path(preset), checkpoint_path(preset, 0, root)):
        if path is not None and path.exists():
            return path
    return None


def stage0_path(preset: str | None, path=None, root=None) -> Path:
    """``path`` if given, else the stage-0 backbone :func:`find_stage0` picks (or where it would be trained)."""
    name = preset or current_preset()
    return Path(path) if path else (find_stage0(name, root) or checkpoint_path(name, 0, root))


def backbone_id(path) -> dict:
    """What identifies a stage-0 backbone file: its name and the first 16 hex digits of its SHA-256.
    Stage-1/2 runs record it (``backbone``), so a run trained on another backbone is recognised."""
    path = Path(path)
    return {"file": path.name, "sha256": hashlib.sha256(path.read_bytes()).hexdigest()[:16]}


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
        raise BadInput(f"checkpoint {path} is corrupt or not a minimotovla checkpoint: {exc}") from exc
    if not isinstance(ckpt, dict):
        raise BadInput(f"checkpoint {path} is not a minimotovla checkpoint (holds a {type(ckpt).__name__})")
    missing = [k for k in CHECKPOINT_KEYS if k not in ckpt]
    if missing:
        raise BadInput(f"checkpoint {path} lacks {missing}")
    weights = ckpt["model"]
    if not isinstance(weights, dict) or not all(isinstance(v, torch.Tensor) for v in weights.values()):
        raise BadInput(f"checkpoint {path}: 'model' is not a state dict of tensors")
    bad = [k for k, v in weights.items() if v.is_floating_point() and not torch.isfinite(v).all()]
    if bad:
        raise BadInput(f"checkpoint {path}: weights {bad[:3]} hold NaN or inf")
    if not isinstance(ckpt["config"], dict) or not isinstance(ckpt["tokenizer"], dict):
        raise BadInput(f"checkpoint {path}: 'config' and 'tokenizer' must be dicts")
    return ckpt


def _flat(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        out.update(_flat(v, f"{prefix}{k}.") if isinstance(v, dict) else {f"{prefix}{k}": v})
    return out


INIT_ONLY = ("vlm.vision.pos_init",)   # settings that only choose a starting value, not the network


def config_differences(saved: dict, expected: dict) -> list[str]:
    """``"name: saved X, expected Y"`` for every setting that differs between two config dicts
    (settings of :data:`INIT_ONLY` aside: trained weights replace what they chose)."""
    a, b = _flat(saved), _flat(expected)
    return [f"{k}: checkpoint {a.get(k, '-')!r}, expected {b.get(k, '-')!r}"
            for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k) and k not in INIT_ONLY]


def _load_weights(module: torch.nn.Module, weights: dict, path) -> None:
    """``load_state_dict`` with a message naming the differing parameters instead of a raw RuntimeError."""
    own = module.state_dict()
    missing, extra = sorted(set(own) - set(weights)), sorted(set(weights) - set(own))
    shapes = [f"{k} {tuple(weights[k].shape)} vs {tuple(own[k].shape)}" for k in own
              if k in weights and weights[k].shape != own[k].shape]
    if missing or extra or shapes:
        raise BadInput(f"checkpoint {path} does not fit this model: missing {missing[:3]}, unexpected {extra[:3]}, "
                       f"shapes (checkpoint vs model) {shapes[:3]}")
    module.load_state_dict(weights)


def load_stage0(path=None, preset: str | None = None):
    """(VLM with the stage-0 weights, Tokenizer, ModelConfig, checkpoint dict). Without ``path``:
    the shipped backbone ``data/stage0_<preset>.pt`` if present, else the one trained here. With
    ``preset``, a checkpoint of another preset or config is refused with the settings that differ."""
    name = preset or current_preset()
    path = path or find_stage0(name) or checkpoint_path(name, 0)
    ckpt = load_checkpoint(path)
    if ckpt["stage"] != 0:
        raise BadInput(f"checkpoint {path} is from stage {ckpt['stage']}, not stage 0")
    try:
        cfg, tok = ModelConfig.from_dict(ckpt["config"]), Tokenizer.from_dict(ckpt["tokenizer"])
    except (TypeError, KeyError, ValueError, AttributeError) as exc:
        raise BadInput(f"checkpoint {path} has a damaged config or vocabulary ({exc})") from exc
    if preset is not None:
        # cfg, not the raw dict: fields added since the file was saved take their defaults
        diff = config_differences(cfg.to_dict(), stage0_config(preset, len(tok)).to_dict())
        if diff:
            raise BadInput(f"checkpoint {path} is not a {preset!r} stage-0 model; settings differ: " + "; ".join(diff[:5]))
    vlm = VLM(cfg.vlm)
    _load_weights(vlm, ckpt["model"], path)
    return vlm, tok, cfg, ckpt


def motovla_from_stage0(path=None, preset: str | None = None, io=("points",)):
    """A MotoVLA whose VLM comes from stage 0 and whose Predictor is fresh: (model, tokenizer).
    (The VLM keeps stage 0's segmentation head; later stages do not use it.)"""
    vlm, tok, cfg, _ = load_stage0(path, preset)
    model = MotoVLA(cfg, io)
    model.vlm.load_state_dict(vlm.state_dict())
    return model, tok
