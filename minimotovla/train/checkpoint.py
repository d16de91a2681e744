"""Checkpoints: save atomically, load with ``weights_only=True``, check what is inside.

Checkpoints (``outputs_root()/checkpoints/<preset>/stage<N>.pt``) are plain
dicts, loadable with ``torch.load(path, weights_only=True)``::

    {"stage": 0, "model": state_dict, "config": ModelConfig.to_dict(),
     "tokenizer": Tokenizer.to_dict(), "git_revision": str, "metrics": {...},
     "history": {"step": [...], "loss": [...]}, "settings": {...}}

Later stages start from stage 0 with :func:`load_stage0` / :func:`motovla_from_stage0`.

:func:`load_checkpoint` refuses (BadInput, naming the file and the field) a file that loads but holds
the wrong structure (:data:`CHECKPOINT_SCHEMA`, :data:`TOKENIZER_SCHEMA`, :data:`CONFIG_SCHEMA`) or a NaN
or inf in any tensor it holds (the weights, ``best``, the optimizer state). A model is built from a
checkpoint's config only after it was built on the meta device (no memory), fitted the memory budget and
matched the file's weights name for name and shape for shape (:func:`build_model`).
"""
from __future__ import annotations

import hashlib
import math
from pathlib import Path

import torch

from ..datasets import schema as sc
from ..model import VLM, ModelConfig, MotoVLA
from ..model.tokenizer import Tokenizer
from ..presets import current_preset, data_preset
from ..utils import BadInput, atomic_path, check_memory, cut, git_revision, outputs_root, repo_root
from .stage0_data import stage0_config
from .vocabulary import EMBED, extend_vocabulary

CHECKPOINT_KEYS = ("stage", "model", "config", "tokenizer", "git_revision")
CHECKPOINT_SCHEMA = {"stage": sc.integer(0, 2), "config": sc.obj, "tokenizer": sc.obj, "git_revision": sc.text(),
                     "settings": sc.obj, "history": sc.obj, "metrics": sc.obj}
TOKENIZER_SCHEMA = {"vocab": sc.list_of(sc.text(nonempty=True), 1, 1_000_000), "n_loc": sc.integer(0, 100_000)}
SIZE = sc.integer(1, 2**20)       # a width, count of heads, ...: the meta-device build bounds the product
DEPTH = sc.integer(1, 256)        # blocks: Python objects even on the meta device (2**20 of them: minutes, GBs; the paper: 27)
POSITIVE = sc.number(0, 1e12, low_open=True)
# every field of ModelConfig (model/config.py): its type and range
CONFIG_SCHEMA = {
    "vision": {"image_size": SIZE, "patch_size": SIZE, "width": SIZE, "depth": DEPTH, "n_heads": SIZE, "mlp_dim": SIZE,
               "stem": sc.text(("patch", "resnet")), "pos_init": sc.text(("random", "sincos")),
               "aux_cells": SIZE, "aux_classes": sc.integer(0, 2**20)},
    "vlm": {"vocab_size": SIZE, "width": SIZE, "depth": DEPTH, "n_heads": SIZE, "n_kv_heads": SIZE, "head_dim": SIZE,
            "mlp_dim": SIZE, "rope_base": POSITIVE, "norm_eps": sc.number(0, 1, low_open=True)},
    "predictor": {"width": SIZE, "depth": DEPTH, "n_heads": SIZE, "n_kv_heads": SIZE, "head_dim": SIZE, "mlp_dim": SIZE,
                  "chunk": SIZE, "n_points": SIZE, "proprio_dim": SIZE, "action_dim": SIZE, "tau_max_freq": POSITIVE,
                  "action_head": sc.text(("linear", "mlp")), "head_width": SIZE,
                  "norm_eps": sc.number(0, 1, low_open=True)}}


def checkpoint_path(preset: str, stage: int, root=None) -> Path:
    """``<root>/checkpoints/<preset>/stage<stage>.pt`` (stage 0; ``long`` shares the classroom's)."""
    return Path(root or outputs_root()) / "checkpoints" / data_preset(preset) / f"stage{stage}.pt"


def shipped_stage0_path(preset: str) -> Path | None:
    """The stage-0 backbone shipped with the repository for ``preset``: ``data/stage0_<preset>.pt`` where the
    preset has one of its own (``transfer``: the classroom's continued with the grounding question,
    ``data/README.md``), else its data preset's ``data/stage0_<data preset>.pt``; None outside a checkout."""
    root = repo_root()
    if root is None:
        return None
    own = root / "data" / f"stage0_{preset}.pt"
    return own if own.exists() else root / "data" / f"stage0_{data_preset(preset)}.pt"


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
    """``torch.load(weights_only=True)`` with clear errors for a missing, corrupt or ill-formed file: every
    field of :data:`CHECKPOINT_SCHEMA`, the weights a dict of tensors, every tensor finite."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"checkpoint {path} not found (train it with python -m minimotovla train)")
    check_memory(f"checkpoint {path}", path.stat().st_size)
    try:                           # torch.save's zip (PyTorch >= 1.6); any other file would go to the legacy
        with open(path, "rb") as fh:   # unpickler, whose reads take their size from the file (4 GB: one byte)
            magic = fh.read(4)
    except OSError as exc:         # a folder, no permission
        raise BadInput(f"checkpoint {path} cannot be read: {exc.strerror or exc}") from exc
    if magic != b"PK\x03\x04":
        raise BadInput(f"checkpoint {path} is corrupt or not a minimotovla checkpoint: not a zip archive "
                       f"(starts with {magic!r})")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 -- any unpickling failure means a corrupt file
        raise BadInput(f"checkpoint {path} is corrupt or not a minimotovla checkpoint: {str(exc)[:300]}") from exc
    if not isinstance(ckpt, dict):
        raise BadInput(f"checkpoint {path} is not a minimotovla checkpoint (holds a {type(ckpt).__name__})")
    missing = [k for k in CHECKPOINT_KEYS if k not in ckpt]
    if missing:
        raise BadInput(f"checkpoint {path} lacks {missing}")
    sc.check_fields(ckpt, CHECKPOINT_SCHEMA, BadInput, f"checkpoint {path}")
    sc.check_fields(ckpt["tokenizer"], TOKENIZER_SCHEMA, BadInput, f"checkpoint {path}: tokenizer", ("vocab", "n_loc"))
    check_state_dict(ckpt["model"], path, "model")
    check_finite(ckpt, path)
    return ckpt


def check_state_dict(weights, path, name: str) -> dict:
    """``weights`` (the field ``name`` of checkpoint ``path``) as a state dict: names to tensors; else BadInput."""
    if not isinstance(weights, dict) or not all(isinstance(k, str) and isinstance(v, torch.Tensor)
                                                for k, v in weights.items()):
        raise BadInput(f"checkpoint {path}: {name!r} is not a state dict of tensors")
    return weights


def _tensors(value):
    """(where, tensor) of every tensor inside nested dicts, lists and tuples, each container visited once: no
    recursion (any depth) and no endless loop (a pickle can hold a list that holds itself). ``where`` becomes
    a name with :func:`_tensor_name` only when one is needed (100,000 levels of lists: 100,000 steps, not
    names of 10**10 characters in all)."""
    stack, seen = [(None, "", value)], set()
    while stack:
        where = stack.pop()
        v = where[2]
        if isinstance(v, torch.Tensor):
            yield where, v
        elif isinstance(v, (dict, list, tuple)) and id(v) not in seen:
            seen.add(id(v))
            items = ((str(k), x) for k, x in v.items()) if isinstance(v, dict) else enumerate(v)
            stack.extend((where, k, x) for k, x in items)


def _tensor_name(where) -> str:
    """``model.blocks.0.weight``, ``optimizer.state[3]``, ... of a tensor found by :func:`_tensors`, cut to 200
    characters."""
    keys = []
    while where is not None and where[0] is not None:
        keys.append(where[1])
        where = where[0]
    name = ""
    for key in reversed(keys):
        name = f"{name}[{key}]" if isinstance(key, int) else f"{name}.{key}" if name else key
    return cut(name)


def check_finite(ckpt: dict, path) -> None:
    """Refuse a checkpoint with NaN or inf in any tensor: the weights, ``best``, the optimizer state, ..."""
    bad = []
    for where, t in _tensors(ckpt):
        try:
            finite = not (t.is_floating_point() or t.is_complex()) or bool(torch.isfinite(t).all())
        except (RuntimeError, TypeError) as exc:       # a layout isfinite does not take: not one we write
            raise BadInput(f"checkpoint {path}: tensor {_tensor_name(where)} cannot be checked ({exc})") from exc
        if not finite:
            bad.append(where)
    if bad:
        raise BadInput(f"checkpoint {path}: weights {sorted(_tensor_name(w) for w in bad[:3])} hold NaN or inf")


def check_config(d, path) -> ModelConfig:
    """The ModelConfig of a checkpoint's ``config``, every field checked (:data:`CONFIG_SCHEMA`); else BadInput."""
    where = f"checkpoint {path}: config"
    sc.check_fields(d, {"vlm": sc.obj, "predictor": sc.obj}, BadInput, where, ("vlm", "predictor"))
    sc.check_fields(d["vlm"], {"vision": sc.obj}, BadInput, f"{where}.vlm", ("vision",))
    for part, record in (("vlm.vision", d["vlm"]["vision"]), ("vlm", d["vlm"]), ("predictor", d["predictor"])):
        sc.check_fields(record, CONFIG_SCHEMA[part.split(".")[-1]], BadInput, f"{where}.{part}")
    try:
        return ModelConfig.from_dict(d)
    except (TypeError, KeyError, ValueError, AttributeError) as exc:
        raise BadInput(f"checkpoint {path} has a damaged config ({exc})") from exc


def check_tokenizer(d, path) -> Tokenizer:
    """The Tokenizer of a checkpoint's ``tokenizer`` (checked by :func:`load_checkpoint`); else BadInput."""
    try:
        return Tokenizer.from_dict(d)
    except (TypeError, KeyError, ValueError, AttributeError) as exc:
        raise BadInput(f"checkpoint {path} has a damaged vocabulary ({exc})") from exc


def build_model(make, weights: dict, path, what: str = "model") -> torch.nn.Module:
    """``make()`` with ``weights`` loaded. It is built first on the meta device, which allocates nothing:
    its parameters must fit the memory budget and match ``weights``; only then is it built for real."""
    try:
        with torch.device("meta"):
            shell = make()
    except (TypeError, ValueError, KeyError, ZeroDivisionError) as exc:
        raise BadInput(f"checkpoint {path} has a config no {what} can be built from ({exc})") from exc
    size = sum(math.prod(t.shape) * t.element_size() for t in shell.state_dict().values())
    check_memory(f"checkpoint {path}: the {what} its config describes", 2 * size)  # the model and its weights
    _check_fit(shell, weights, path)
    model = make()
    model.load_state_dict(weights)
    return model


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


def _check_fit(module: torch.nn.Module, weights: dict, path) -> None:
    """BadInput naming the parameters of ``weights`` that ``module`` lacks, does not expect or shapes otherwise."""
    own = module.state_dict()
    missing, extra = sorted(set(own) - set(weights)), sorted(set(weights) - set(own))
    shapes = [f"{k} {tuple(weights[k].shape)} vs {tuple(own[k].shape)}" for k in own
              if k in weights and weights[k].shape != own[k].shape]
    if missing or extra or shapes:
        raise BadInput(f"checkpoint {path} does not fit this model: missing {missing[:3]}, unexpected {extra[:3]}, "
                       f"shapes (checkpoint vs model) {shapes[:3]}")


def _load_weights(module: torch.nn.Module, weights: dict, path) -> None:
    """``load_state_dict`` with a message naming the differing parameters instead of a raw RuntimeError."""
    _check_fit(module, weights, path)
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
    cfg, tok = check_config(ckpt["config"], path), check_tokenizer(ckpt["tokenizer"], path)
    weights = ckpt["model"]
    if EMBED in weights and tuple(weights[EMBED].shape[:1]) == (len(tok),):  # else build_model names the misfit
        weights, tok, cfg = extend_vocabulary(weights, tok, cfg)  # words of tasks added since (vocabulary.py)
    if preset is not None:
        # cfg, not the raw dict: fields added since the file was saved take their defaults
        diff = config_differences(cfg.to_dict(), stage0_config(preset, len(tok)).to_dict())
        if diff:
            raise BadInput(f"checkpoint {path} is not a {preset!r} stage-0 model; settings differ: " + "; ".join(diff[:5]))
    vlm = build_model(lambda: VLM(cfg.vlm), weights, path, "VLM")
    return vlm, tok, cfg, ckpt


def motovla_from_stage0(path=None, preset: str | None = None, io=("points",)):
    """A MotoVLA whose VLM comes from stage 0 and whose Predictor is fresh: (model, tokenizer).
    (The VLM keeps stage 0's segmentation head; later stages do not use it.)"""
    vlm, tok, cfg, _ = load_stage0(path, preset)
    model = MotoVLA(cfg, io)
    model.vlm.load_state_dict(vlm.state_dict())
    return model, tok
