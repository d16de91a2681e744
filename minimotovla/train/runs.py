"""Runs of stages 1 and 2: where they live, what their checkpoints hold, how they resume.

A run is one (preset, variant, training seed)::

    outputs/checkpoints/<preset>/<variant>/seed<k>/stage1.pt   (+ stage1_loss.png, stage1.json)
                                                   stage2.pt   (+ stage2_loss.png, stage2.json)

A stage-1/2 checkpoint is a stage-0 style dict (``train/checkpoint.py``) plus::

    variant, display, io (the Predictor's io sets), seed, stats (normalisation, training split),
    settings, data (episodes, samples, validation seeds, manifest hash per dataset),
    optimizer (AdamW state), step, history, best (weights of the lowest validation loss),
    best_step, best_val, seconds

written atomically (temp name, then rename) and read with ``torch.load(weights_only=True)``.
:func:`load_run` checks every one of these fields (:data:`RUN_SCHEMA` and the schemas below it) before
anything reads them: a file of the wrong structure is one BadInput naming the file and the field.
"""
from __future__ import annotations

import hashlib
import json
from pathlib import Path

import torch

from ..datasets import schema as sc
from ..model import MotoVLA
from ..model.config import IO_KINDS
from ..model.tokenizer import Tokenizer
from ..utils import BadInput, atomic_write_text, outputs_root
from .checkpoint import (
    _load_weights,
    build_model,
    check_config,
    check_state_dict,
    check_tokenizer,
    config_differences,
    load_checkpoint,
    save_checkpoint,
)
from .loop import State, save_loss_curve, state_from_dict, state_to_dict

RUN_KEYS = ("variant", "io", "seed", "stats", "settings", "data", "step", "history", "best")
COUNT, SEEDS = sc.integer(0, 10**9), sc.list_of(sc.integer(-1, 2**63 - 1), 0, 10**7)
LOSSES = sc.list_of(sc.number(allow_nan=True, allow_inf=True), 0, 10**8)
RUN_SCHEMA = {"variant": sc.text(nonempty=True), "display": sc.text(), "io": sc.list_of(sc.text(IO_KINDS), 1, 3),
              "seed": sc.integer(0, 2**63 - 1), "stats": sc.obj, "settings": sc.obj, "data": sc.obj, "step": COUNT,
              "history": sc.obj, "best": sc.optional(sc.obj), "best_step": sc.integer(-1, 10**9),
              "best_val": sc.number(allow_nan=True, allow_inf=True),
              "seconds": sc.number(0), "optimizer": sc.optional(sc.obj), "backbone": sc.optional(sc.obj),
              "points_stats": sc.optional(sc.obj), "detector": sc.obj, "detector_config": sc.obj}
SETTINGS_SCHEMA = {"preset": sc.text(nonempty=True), "loop": sc.obj, "boxes": sc.flag, "freeze_vlm": sc.flag,
                   "val_fraction": sc.number(0, 1)}
LOOP_SCHEMA = {"steps": sc.integer(1, 10**9), "batch": sc.integer(1, 10**6)}
DATA_SCHEMA = {"episodes": COUNT, "train_samples": COUNT, "val_samples": COUNT, "seeds": SEEDS, "val_seeds": SEEDS,
               "manifest_hash": sc.text()}
HISTORY = ("step", "loss", "lr", "val_step", "val_loss")
BACKBONE_SCHEMA = {"file": sc.text(), "sha256": sc.text()}


def _axis(lo: int, hi: int) -> dict:
    """The schema of ``AxisStats.to_dict()`` (datasets/split.py): lo..hi means and positive deviations."""
    return {"mean": sc.list_of(sc.number(), lo, hi), "std": sc.list_of(sc.number(0, low_open=True), lo, hi)}


STATS_PARTS = {1: {"changes": (2, 3), "p_prev": (2, 3), "dp_prev": (2, 3)},   # Stage1Stats: points or pixels
               2: {"q": (7, 7), "actions": (7, 7)}}                          # Stage2Stats


def check_stats(stats: dict, stage: int, where: str) -> None:
    """A run's normalisation statistics (``stats``, or ``points_stats``: stage 1's) fit their schema."""
    parts = STATS_PARTS[stage]
    sc.check_fields(stats, {k: sc.obj for k in parts} | {"io": sc.text(IO_KINDS)}, BadInput, where, tuple(parts))
    for name, (lo, hi) in parts.items():
        sc.check_fields(stats[name], _axis(lo, hi), BadInput, f"{where}.{name}", ("mean", "std"))


def check_run(ckpt: dict, path) -> dict:
    """Every field a stage-1/2 run holds, checked against its schema; BadInput naming the first that does not fit."""
    where = f"checkpoint {path}"
    sc.check_fields(ckpt, RUN_SCHEMA, BadInput, where)
    sc.check_fields(ckpt["settings"], SETTINGS_SCHEMA, BadInput, f"{where}: settings", ("preset", "loop"))
    sc.check_fields(ckpt["settings"]["loop"], LOOP_SCHEMA, BadInput, f"{where}: settings.loop", ("steps",))
    for name, d in ckpt["data"].items():
        sc.check_fields(d, DATA_SCHEMA, BadInput, f"{where}: data.{name}")
    sc.check_fields(ckpt["history"], dict.fromkeys(HISTORY, LOSSES), BadInput, f"{where}: history", HISTORY)
    if ckpt.get("backbone") is not None:
        sc.check_fields(ckpt["backbone"], BACKBONE_SCHEMA, BadInput, f"{where}: backbone")
    check_stats(ckpt["stats"], 2 if ckpt["stage"] == 2 else 1, f"{where}: stats")
    if ckpt.get("points_stats") is not None:
        check_stats(ckpt["points_stats"], 1, f"{where}: points_stats")
    if ckpt["best"]:
        check_state_dict(ckpt["best"], path, "best")
    return ckpt


def run_dir(preset: str, variant: str, seed: int, root=None) -> Path:
    return Path(root or outputs_root()) / "checkpoints" / preset / variant / f"seed{int(seed)}"


def run_name(variant) -> str:
    """The run folder of a variant: its name, plus ``_w<weights>`` when the mixture weights are not its own
    (``train --stage 1 --weights 1,3`` never overwrites the 1:1 run) and ``_pace<x>`` when the human videos
    are read at another pace (``train --human-pace 1.5``), ``_onset<s>`` when stage 1 drew a share of its
    samples at motion onset (``train --onset-share 0.5``), ``_s1boxes`` when stage 1 read the box centres
    (``train --stage1-boxes``)."""
    from .variants import get_variant

    own = get_variant(variant.name)
    name = variant.name
    if tuple(variant.weights) != tuple(own.weights):
        name += "_w" + "-".join(f"{w:g}" for w in variant.weights)
    if variant.human_pace != own.human_pace:
        name += f"_pace{variant.human_pace:g}"
    if variant.onset_share != own.onset_share:
        name += f"_onset{variant.onset_share:g}"
    if variant.stage1_boxes:
        name += "_s1boxes"
    return name


def recorded_variant(ckpt: dict):
    """The variant a stage-1 checkpoint was trained as: its name with the human pace, onset share and box
    centres its settings record (``stage1._pace_setting``)."""
    from dataclasses import replace

    from .variants import get_variant

    s = ckpt["settings"]
    return replace(get_variant(ckpt["variant"]), human_pace=float(s.get("human_pace", 1.0)),
                   onset_share=float(s.get("onset_share", 0.0)), stage1_boxes=bool(s.get("boxes", False)))


def lifted_config(preset: str, variant, n_points: int):
    """The LiftConfig of a variant's videos (the preset's query frames; n points, sampling)."""
    from ..lifting.config import preset_config

    return preset_config(preset, n_points=n_points, sampling=variant.sampling)


def tokens_for(tok: Tokenizer, instructions: list) -> tuple[torch.Tensor, torch.Tensor]:
    """``<bos> instruction <sep>`` for a batch: tokens (B, T), valid (B, T); unknown words refused."""
    from ..model.tokenizer import split_words

    unknown = sorted({w for s in instructions for w in split_words(s) if w not in tok.ids})
    if unknown:
        raise BadInput(f"instruction words {unknown} are not in the VLM's vocabulary")
    return tok.encode_prefix(list(instructions))


def manifest_hash(items) -> str:
    """A short hash of a dataset's (seed, task) list: which episodes a run saw."""
    return hashlib.sha256(json.dumps(sorted([int(s), str(t)] for s, t in items)).encode()).hexdigest()[:16]


def save_run(path, model: MotoVLA, tok: Tokenizer, meta: dict, opt, state: State, title: str) -> Path:
    """The resumable checkpoint, its loss curve (PNG) and a JSON summary, each written atomically."""
    path = Path(path)
    save_checkpoint(path, meta["stage"], model, model.cfg, tok, **{k: v for k, v in meta.items() if k != "stage"},
                    optimizer=opt.state_dict(), **state_to_dict(state))
    save_loss_curve(state.history, path.with_name(path.stem + "_loss.png"), title)
    summary = {k: meta[k] for k in ("variant", "display", "seed", "settings", "data", "backbone") if k in meta}
    summary.update(step=state.step, best_step=state.best_step, best_val=state.best_val, seconds=state.seconds,
                   final_loss=state.history["loss"][-1] if state.history["loss"] else None)
    atomic_write_text(path.with_suffix(".json"), json.dumps(summary, indent=1))
    return path


def load_run(path, stage: int | None = None, variant: str | None = None) -> dict:
    """A stage-1/2 checkpoint, checked: loads, is that stage / variant, has every run field."""
    ckpt = load_checkpoint(path)
    if stage is not None and ckpt["stage"] != stage:
        raise BadInput(f"checkpoint {path} is from stage {ckpt['stage']}, expected stage {stage}")
    missing = [k for k in RUN_KEYS if k not in ckpt]
    if missing:
        raise BadInput(f"checkpoint {path} is not a stage-1/2 run (lacks {missing})")
    check_run(ckpt, path)
    if variant is not None and ckpt["variant"] != variant:
        raise BadInput(f"checkpoint {path} is variant {ckpt['variant']!r}, expected {variant!r}")
    return ckpt


def model_from_run(ckpt: dict, path, weights: str = "best") -> tuple[MotoVLA, Tokenizer]:
    """(MotoVLA with the run's weights -- ``best`` (lowest validation loss) or ``final`` --, tokenizer);
    the model is built only if its config fits the memory budget and the weights (``checkpoint.build_model``)."""
    cfg, tok = check_config(ckpt["config"], path), check_tokenizer(ckpt["tokenizer"], path)
    model = build_model(lambda: MotoVLA(cfg, tuple(ckpt["io"])), run_weights(ckpt, weights), path, "MotoVLA")
    return model, tok


def run_weights(ckpt: dict, weights: str = "best") -> dict:
    """The state dict policies use: ``best`` (the weights ``keep`` chose: lowest validation loss, or the last
    ones) where the run saved them, else the last ones; ``final``: always the last ones."""
    return ckpt["best"] if weights == "best" and ckpt.get("best") else ckpt["model"]


def other_backbone(ckpt: dict, backbone: dict | None) -> str | None:
    """Why the run ``ckpt`` did not start from ``backbone`` (:func:`checkpoint.backbone_id`), or None
    (same backbone, or one of the two unknown: runs written before runs recorded it)."""
    had = ckpt.get("backbone")
    if not had or not backbone or had.get("sha256") == backbone.get("sha256"):
        return None
    return (f"it was trained from the stage-0 backbone {had.get('file')} {had.get('sha256')}, "
            f"not {backbone['file']} {backbone['sha256']}")


# settings added after runs were saved: such a run had this value
LATER_SETTINGS = {"freeze_vlm": False, "boxes": False, "head": "linear", "box_labels": None,
                  "cache_copies": 0, "keep": "best"}
LATER_LOOP_SETTINGS = {"precision": "fp32"}


def resume_state(path, resume: bool, model: MotoVLA, stage: int, variant: str, settings: dict,
                 backbone: dict | None = None):
    """(State, optimizer state) to continue from ``path`` with ``--resume``; fresh ones otherwise.
    A checkpoint of another stage, variant, model config, setting (other than the step count) or
    stage-0 backbone is refused."""
    path = Path(path)
    if not resume:
        return State(), None
    if not path.exists():
        raise BadInput(f"--resume: no checkpoint {path} to resume from")
    ckpt = load_run(path, stage, variant)
    # through ModelConfig: fields added since take their defaults
    diff = config_differences(check_config(ckpt["config"], path).to_dict(), model.cfg.to_dict())
    # a setting added since takes the value such a run had; one this stage does not have (boxes in stage 1) stays out
    saved = {**{k: v for k, v in LATER_SETTINGS.items() if k in settings}, **ckpt["settings"]}
    if isinstance(saved.get("loop"), dict):
        saved["loop"] = {**LATER_LOOP_SETTINGS, **saved["loop"]}
    diff += [d for d in config_differences(saved, settings) if not d.startswith("loop.steps:")]
    if diff:
        raise BadInput(f"--resume: checkpoint {path} was trained with other settings: " + "; ".join(diff[:5]))
    if other_backbone(ckpt, backbone):
        raise BadInput(f"--resume: checkpoint {path}: {other_backbone(ckpt, backbone)}")
    if ckpt["step"] > settings["loop"]["steps"]:
        raise BadInput(f"--resume: checkpoint {path} is at step {ckpt['step']}, beyond --steps {settings['loop']['steps']}")
    _load_weights(model, ckpt["model"], path)
    return state_from_dict(ckpt), ckpt["optimizer"]
