"""Stage 1: the 3D Dynamics Predictor learns motion from unlabeled robot and human video.

The stage-0 VLM and a fresh Predictor (``points`` encoders/decoders) are trained with masked
flow matching on chunks of future point-cloud changes (docs/method.md, section 7)::

    x   = normalise(p_{t+k} - p_{t-1}),  k = 0..c-1          (B, c, n, 3)
    x_tau = (1 - (1 - sigma_min) tau) eps + tau x,  u = x - (1 - sigma_min) eps,  tau ~ Beta   (flow.py)
    L_points = mean_b [ sum_{k,i} m_{b,k,i} || v_theta(x_tau, tau | I_t, l, p_{t-1}, dp_{t-1})_{k,i} - u_{k,i} ||^2
                        / (3 sum_{k,i} m_{b,k,i}) ]

m is the validity mask (a point counts at step k only where it is tracked at t-1 and there);
each sample weighs the same (a sample whose mask is empty adds 0). The data is a mixture of
datasets, drawn per sample by weight (R: unlabeled robot video; R + H: plus human video, 1:1),
with image augmentation (``train/augment.py``).

What trains: the paper freezes the vision encoder only, so the VLM decoder, the projector and the
Predictor learn from the videos (``freeze_vlm=False``, ``train --no-freeze-vlm``). This project's
default freezes the whole VLM and trains the Predictor alone (``Stage1Settings.freeze_vlm = True``;
``separate`` keeps the paper's choice, its VLM is what carries stage 1 into stage 2): both are
measured at the classroom preset in ``results/stage1/`` (``offline_motovla-rh_decoder_trained.json``,
``offline_motovla-rh_frozen_vlm.json``; docs/deviations.md).

:func:`train_stage1` is the method top to bottom: data, model, loss, loop, checkpoint; the frozen
VLM's KV cache computed once (``cache_copies``, ``prefix_cache.py``) is the one extension.

``python -m minimotovla train --stage 1 --variant motovla-rh`` (``train/cli.py``).
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

from .. import flow
from ..datasets.split import FrameCache, preload
from ..datasets.stage1 import Stage1Config, Stage1Sampler, Stage1Stats, load_stage1, make_batch, point_state, stage1_stats
from ..model import MotoVLA
from ..presets import check_preset, current_preset, pick
from ..utils import BadInput, get_device, set_seed
from .augment import AugmentConfig, augment
from .checkpoint import backbone_id, load_stage0, stage0_path
from .loop import LoopSettings, fit, init_dist, sample_noise, step_rng, storage_dtype, with_overrides
from .never_worse import keep_better, set_aside
from .parallel import main_first
from .prefix_cache import PrefixCache, check_copies, with_prefix
from .runs import lifted_config, resume_state, run_dir, run_name, save_run, tokens_for
from .variants import Variant, get_variant, stage1_variant, with_videos


@dataclass(frozen=True)
class Stage1Settings:
    """Every setting of a stage-1 run but the preset, variant, seed and device (:func:`stage1_settings`)."""

    # the method (docs/method.md, section 7)
    loop: LoopSettings                                  # steps, batch, lr, warm-up, validation, lr decay
    augment: AugmentConfig = field(default_factory=AugmentConfig)  # image augmentation (train/augment.py)
    val_fraction: float = 0.1                           # episodes held out per task for validation
    freeze_vlm: bool = True                             # True: the whole VLM stays at stage 0, the Predictor
                                                        # learns alone (this project); False: the decoder and
                                                        # projector train too (the paper); module docstring
    weights: tuple | None = None                        # mixture weights of the variant's video datasets (None:
                                                        # the variant's, 1:1); other weights: a run of their own
    stage0: str | None = None                           # the stage-0 checkpoint to start from (None: the
                                                        # preset's backbone, train/checkpoint.py: find_stage0)
    videos_per_task: int | None = None                  # read this many videos per task of each dataset (None:
                                                        # all); a variant that leaves tasks out reads as many
                                                        # in all, from the tasks it keeps (load_video_data)

    # research knob: speed
    cache_copies: int = 0                               # freeze_vlm: h of every training sample computed once,
                                                        # under K augmentation draws (prefix_cache.py); 0: each step

    # extension, not the paper
    human_pace: float | None = None                     # the human videos read at this many frames per step
                                                        # (datasets/stage1.py, "Pace"; None: as recorded)
    onset_share: float | None = None                    # this share of each batch drawn at motion onset
                                                        # (datasets/stage1.py, "Motion onset"; None: uniform)
    stage1_boxes: bool | None = None                    # the instruction's box centres beside every point
                                                        # (datasets/stage1.py, "Boxes"; None: no)

    def __post_init__(self):
        check_copies(self.cache_copies, self.freeze_vlm)

    def record(self, preset: str, var: Variant) -> dict:
        """The settings a checkpoint records (and ``--resume`` compares); ``var``: the run's variant."""
        return {"preset": preset, "loop": self.loop.to_dict(), "augment": self.augment.to_dict(),
                "weights": list(var.weights), "freeze_vlm": self.freeze_vlm, "cache_copies": self.cache_copies,
                **_pace_setting(var), **({"videos_per_task": self.videos_per_task} if self.videos_per_task else {})}


STAGE1 = {
    "tiny": Stage1Settings(LoopSettings(steps=4, batch=4, lr=1e-3, warmup=2, val_every=2, val_samples=4)),
    "smoke": Stage1Settings(LoopSettings(steps=6, batch=4, lr=1e-3, warmup=2, val_every=3, val_samples=8)),
    # the frozen VLM's h of every training frame computed once under 2 augmentation draws, the Predictor in
    # bf16 mixed precision (docs/experiments.md, "Speed")
    "classroom": Stage1Settings(LoopSettings(steps=1000, batch=32, lr=1e-3, warmup=100, val_every=100,
                                             val_samples=128, precision="bf16"), cache_copies=2),
    # the transfer experiment (docs/experiments.md): the classroom's recipe on 200 videos per task
    # (sim/generate.py: VIDEOS), four times the labeled demos; the steps scale with the data. Half of each
    # batch at motion onset and the way to the instruction's boxes: the stage 1 that reads the instruction
    # (results/instruction/)
    "transfer": Stage1Settings(LoopSettings(steps=4000, batch=32, lr=1e-3, warmup=100, val_every=250,
                                            val_samples=256, precision="bf16"), cache_copies=2, videos_per_task=200,
                               onset_share=0.5, stage1_boxes=True),
}


def stage1_preset(preset: str) -> str:
    """The preset whose stage-1 runs ``preset`` uses: its own, or (``long``, no row here) its base's."""
    from ..presets import BASE

    return preset if preset in STAGE1 else BASE.get(preset, preset)


def stage1_path(preset: str, variant: str, seed: int, root=None) -> Path:
    """``<run>/stage1.pt`` of :func:`stage1_preset` (``long`` trains stage 2 only, from the classroom's stage 1)."""
    return run_dir(stage1_preset(preset), variant, seed, root) / "stage1.pt"


def stage1_file(preset: str, variant: str, seed: int, settings: Stage1Settings | None = None, root=None) -> Path:
    """The checkpoint :func:`train_stage1` writes for ``variant`` under ``settings`` (default: the preset's):
    the run folder of the variant with the settings' video knobs (``runs.run_name``: ``_onset0.5_s1boxes``)."""
    st = settings or stage1_settings(stage1_preset(preset), variant)
    return stage1_path(preset, run_name(stage1_run_variant(variant, st)), seed, root)


def stage1_settings(preset: str, variant: str | None = None, **overrides) -> Stage1Settings:
    """The preset's row of :data:`STAGE1` (``presets.pick``) with ``overrides``: fields of
    :class:`Stage1Settings`, of its ``loop`` (steps, batch, lr, decay, ...) or ``shift`` (None keeps one).
    For the ``separate`` variant ``freeze_vlm`` is False unless given: its VLM carries stage 1 into stage 2
    (then without a cache, in float32: the VLM trains at every step)."""
    st = pick(STAGE1, preset)
    if variant is not None and get_variant(variant).separate:
        st = replace(st, freeze_vlm=False, cache_copies=0, loop=replace(st.loop, precision="fp32"))
    return with_overrides(st, **overrides)


def stage1_run_variant(variant: str, st: Stage1Settings, progress: bool = False) -> Variant:
    """The variant whose stage-1 run trains: ``variant`` with ``st``'s video mixture and pace, or the one
    it shares stage 1 with (co-training changes stage 2 only: MotoVLA (R + H)'s run)."""
    var = get_variant(variant)
    if not var.has_stage1:
        raise BadInput(f"variant {variant!r} has no stage 1 (pi0 (B) trains stage 2 only from the stage-0 VLM)")
    var = with_videos(var, st.weights, st.human_pace, st.onset_share, st.stage1_boxes)
    if var.shares_stage1 and progress:
        print(f"stage 1 of {var.name} is {var.shares_stage1}'s (the same videos and loss): training that run")
    return stage1_variant(var)


def prepare_videos(preset: str, variant: Variant, n_points: int, root=None, progress: bool = False) -> None:
    """Generate and lift what the variant's stage-1 datasets still need (``train --procs``: rank 0 alone,
    before every process loads them, ``parallel.main_first``)."""
    from ..lifting.cli import ensure_lifted

    for name in variant.stage1:
        ensure_lifted(preset, name, lifted_config(preset, variant, n_points), root=root, progress=progress)


def load_video_data(preset: str, variant: Variant, image_size: int, n_points: int, root=None,
                    val_fraction: float = 0.1, progress: bool = False, videos_per_task: int | None = -1,
                    preload_frames: bool = True) -> list:
    """The stage-1 datasets of a variant (lifted as the variant needs; lifted first where missing; with
    ``stage1_boxes`` the objects' image centres too, ``datasets/stage1.py: add_centres``). ``videos_per_task``
    (default: the preset's, :data:`STAGE1`; None: all): the first that many of each task; a variant that leaves
    tasks out reads ``videos_per_task x tasks / tasks kept`` of each task it keeps, as many videos in all.
    ``preload_frames`` False: each video's frames are read when first used (a prefix cache's process, its share)."""
    from ..datasets.boxes import add_centres
    from ..datasets.episode import read_manifest
    from ..lifting.cli import ensure_lifted
    from ..sim.generate import video_dir

    per_task = pick(STAGE1, stage1_preset(preset)).videos_per_task if videos_per_task == -1 else videos_per_task
    cfg = Stage1Config(io=variant.io, val_fraction=val_fraction, leave_out=tuple(variant.leave_out))
    out = []
    for name in variant.stage1:
        lifted = ensure_lifted(preset, name, lifted_config(preset, variant, n_points), root=root, progress=progress)
        tasks = {r.get("task") for r in read_manifest(lifted)}
        kept = len(tasks - set(variant.leave_out))
        n, total = per_task, None
        if per_task is not None and kept < len(tasks):                  # tasks left out: as many videos in all
            n, total = None, per_task * len(tasks)
        paced = replace(cfg, pace=variant.human_pace if name == "human" else 1.0, per_task=n, total=total)  # robot as recorded
        ds = load_stage1(lifted, video_dir(preset, name, root), paced, name=name)
        ds.frames = FrameCache(10**6, image_size)                   # whole videos, at the VLM's size
        if preload_frames:
            preload(ds.frames, ds.episode_paths, [pc.seed for pc in ds.clouds], progress, f"{name} frames")
        if variant.stage1_boxes:
            add_centres(ds, progress=progress)
        kept = len(ds.split_index("train"))
        if kept == 0:
            raise BadInput(f"stage 1: dataset {name!r} ({lifted}) has no training samples: {len(ds.clouds)} lifted "
                           f"episodes, {len(ds.index)} samples with enough valid points (lifting dropped the rest; "
                           f"see its report.json)")
        out.append(ds)
    return out


def build_stage1_model(variant: Variant, stage0=None, preset: str | None = None, root=None):
    """(MotoVLA with the stage-0 VLM and a fresh ``variant.io`` Predictor, tokenizer). The VLM is the
    shipped backbone ``data/stage0_<preset>.pt`` if there is one, else the stage 0 trained under ``root``."""
    from ..sim.boxes import N_BOX

    vlm, tok, cfg, _ = load_stage0(stage0_path(preset, stage0, root), preset)
    cfg = replace(cfg, predictor=replace(cfg.predictor, n_points=variant.n_points or cfg.predictor.n_points,
                                         point_extra=N_BOX if variant.stage1_boxes else 0))
    model = MotoVLA(cfg, (variant.io,))
    model.vlm.load_state_dict(vlm.state_dict())
    return model, tok


def freeze_for_stage1(model: MotoVLA, freeze_vlm: bool = True) -> None:
    """The vision encoder is frozen in stage 1 (the paper); so is the unused segmentation head.
    ``freeze_vlm`` (the default, ``Stage1Settings.freeze_vlm``): the decoder, projector and embeddings
    too, so the VLM stage 2 starts from is stage 0's, exactly as pi0 (B)'s; False: the paper's choice."""
    model.vlm.freeze_vision(True)
    if freeze_vlm:
        model.vlm.requires_grad_(False)


def points_batch(sampler: Stage1Sampler, tok, stats: Stage1Stats, step: int, ids, seed: int, aug: AugmentConfig,
                 device, train: bool = True, cache: PrefixCache | None = None, batch: int | None = None) -> dict:
    """The normalised stage-1 batch of global sample ids ``ids`` of ``step`` (drawn from the step's rng).
    With a ``cache`` (of :func:`video_frames`) the batch carries h from it (a random copy per sample)
    instead of the image and prompt. ``batch``: the global batch the step draws (default: up to the largest
    id); every process of ``train --procs`` draws all of it and keeps its ``ids``."""
    B = batch or (max(ids) + 1 if len(ids) else 0)
    rng = step_rng(seed, step)
    where = sampler.draw_index(B, rng)                                       # the same global draw on every rank
    rows = [(d, sampler.rows[d][i]) for d, i in where]
    b = _assemble([sampler.datasets[d] for d, _ in rows], [r for _, r in rows], ids, tok, stats, seed, step,
                  aug if train else replace(aug, enabled=False), device, images=cache is None)
    if cache is not None:
        start, copy, ids = sampler.offsets(), rng.integers(cache.copies, size=B), np.asarray(list(ids))
        j = np.array([start[d] + i for d, i in where])                       # (B,) place in the cache
        b["h"] = cache.get(j[ids], copy[ids], device)
    return b


def video_frames(sampler: Stage1Sampler):
    """``frames`` (``prefix_cache.py``) of every training sample of ``sampler``, dataset after dataset
    (the order of :meth:`Stage1Sampler.offsets`): (n samples, frames, instructions)."""
    items = [(ds, row) for ds, rows in zip(sampler.datasets, sampler.rows) for row in rows]

    def frames(a: int, b: int):
        parts = [make_batch(ds, [row]) for ds, row in items[a:b]]
        return torch.cat([p["image"] for p in parts]), [p["instruction"][0] for p in parts]
    instructions = [pc.instruction for ds in sampler.datasets for pc in ds.clouds]
    return len(items), frames, instructions


def _assemble(datasets, rows, ids, tok, stats: Stage1Stats, seed, step, aug, device, images: bool = True) -> dict:
    parts = [make_batch(datasets[i], [rows[i]], images) for i in ids]
    b = {k: torch.cat([p[k] for p in parts]) for k in ("image", "p_prev", "target", "mask", "valid_prev", "dp_prev",
                                                       "valid_dp", "g", "uv") if (k != "image" or images) and k in parts[0]}
    b["instruction"] = [p["instruction"][0] for p in parts]
    if images:
        rngs = [np.random.default_rng([seed, step, i, 1]) for i in ids]
        b["image"] = augment(b["image"], rngs, aug)
        b["tokens"], b["valid"] = tokens_for(tok, b["instruction"])
    b["state"] = point_state(stats, b)                                              # (B, n, 2 D); lost points at 0
    b["x"] = fill_untracked(stats.changes.normalize(b["target"]), b["mask"])          # (B, c, n, D)
    b["eps"], b["tau"] = sample_noise(ids, b["x"].shape[1:], seed, step)
    return {k: v.to(device) if isinstance(v, torch.Tensor) else v for k, v in b.items()}


def fill_untracked(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """x (B, c, n, D) with every untracked point-step (mask False) set to the mean of the tracked points of
    the same sample and step (0 where none is tracked). The loss never counts them; they only keep the
    noisy chunk x_tau the network sees in training like the one it sees when sampling, where every point
    carries motion (docs/deviations.md, "Untracked points are filled")."""
    m = mask[..., None].to(x.dtype)                                                # (B, c, n, 1)
    mean = (x * m).sum(2, keepdim=True) / m.sum(2, keepdim=True).clamp(min=1)      # (B, c, 1, D)
    return x * m + mean * (1 - m)


def masked_points_loss(model: MotoVLA, b: dict, io: str = "points", frozen_vlm: bool = False) -> torch.Tensor:
    """L_points of the module docstring: per-sample masked mean of the squared velocity error, then the batch mean.
    ``frozen_vlm``: the VLM's prefix under no_grad, the Predictor from its h (the same function as the joint
    pass for a VLM that does not train, without the backward pass through the VLM's attention rows)."""
    x_tau = flow.noisy_sample(b["x"], b["eps"], b["tau"])                      # (B, c, n, D)
    if "h" in b:                                                               # the frozen VLM's h, cached
        v = model.velocity(b["h"], b["state"], x_tau, b["tau"], io)
    elif frozen_vlm:
        with torch.no_grad():
            h = model.encode_prefix(b["image"], b["tokens"], b["valid"])
        v = model.velocity(h, b["state"], x_tau, b["tau"], io)
    else:
        v = model.velocity_joint(b["image"], b["tokens"], b["valid"], b["state"], x_tau, b["tau"], io)
    err = ((v - flow.target_velocity(b["x"], b["eps"])) ** 2).mean(-1)         # (B, c, n)
    m = b["mask"].float()
    return ((err * m).flatten(1).sum(1) / m.flatten(1).sum(1).clamp(min=1)).mean()


def _pace_setting(var: Variant) -> dict:
    """``{"human_pace": x}`` for a run whose human videos are paced, ``{"onset_share": s}`` for one that draws
    at motion onset, ``{"boxes": True}`` for one that reads box centres (the runs from before them keep their
    settings)."""
    return ({"human_pace": var.human_pace} if var.human_pace != 1.0 else {}) | (
        {"onset_share": var.onset_share} if var.onset_share else {}) | ({"boxes": True} if var.stage1_boxes else {})


def val_sampler(data, weights) -> Stage1Sampler:
    """The validation mixture (a dataset without validation episodes, as in tiny sets, is left out)."""
    w = [wi if len(ds.split_index("val")) else 0.0 for ds, wi in zip(data, weights)]
    if sum(w) <= 0:
        raise BadInput(f"stage 1: no validation episodes in {[ds.name for ds in data]} (too few episodes per task)")
    return Stage1Sampler(data, w, "val")


def fixed_val_batch(sampler_val: Stage1Sampler, n: int, tok, stats, aug, device) -> dict:
    """The same ``n`` validation samples (and noise) at every validation."""
    rows = sampler_val.draw(n, np.random.default_rng([12345]))
    return _assemble([sampler_val.datasets[d] for d, _ in rows], [r for _, r in rows], range(n), tok, stats,
                     12345, 0, replace(aug, enabled=False), device)


def train_stage1(preset: str | None = None, variant: str = "motovla-rh", seed: int = 0, steps=None, batch=None,
                 lr=None, device=None, resume: bool = False, progress: bool = True, root=None,
                 settings: Stage1Settings | None = None, force: bool = False, **overrides) -> dict:
    """Train stage 1 of ``variant``; save ``<run>/stage1.pt`` (+ loss curve). A variant that shares another's
    stage 1 (co-training, ``variants.stage1_variant``) trains that run. ``settings``: the rest (default: the
    preset's for ``variant``, :func:`stage1_settings`); ``overrides``: fields of it replaced, e.g.
    ``human_pace=1.5``. Returns the run (path, state, model, tokenizer, stats, data, settings, dist). A run that diverged or
    ended worse than the checkpoint it would replace keeps that one (``force``: unless merely worse;
    ``never_worse.py``)."""
    preset = stage1_preset(check_preset(preset or current_preset()))
    st = with_overrides(settings or stage1_settings(preset, variant), steps=steps, batch=batch, lr=lr, **overrides)
    var = stage1_run_variant(variant, st, progress)
    set_seed(seed)
    device = get_device(device)
    dist = init_dist(device)
    model, tok = build_stage1_model(var, st.stage0, preset, root)
    freeze_for_stage1(model, st.freeze_vlm)
    with main_first(dist):                                                  # generated and lifted once, by rank 0
        if dist.main and dist.world > 1:
            prepare_videos(preset, var, model.cfg.predictor.n_points, root, progress)
    data = load_video_data(preset, var, model.cfg.vlm.vision.image_size, model.cfg.predictor.n_points, root,
                           st.val_fraction, progress, st.videos_per_task, preload_frames=not st.cache_copies)
    stats = stage1_stats(data)
    train_s, val_s = Stage1Sampler(data, var.weights, "train", var.onset_share), val_sampler(data, var.weights)
    model.to(device)
    path = stage1_file(preset, variant, seed, st, root)
    val = fixed_val_batch(val_s, st.loop.val_samples, tok, stats, st.augment, device)
    val = with_prefix(model, val) if st.freeze_vlm else val               # a frozen VLM's h of it, once
    meta = {"stage": 1, "variant": var.name, "display": var.display, "io": [var.io], "seed": seed,
            "stats": stats.to_dict(), "settings": st.record(preset, var), "data": _data_meta(data),
            "backbone": backbone_id(stage0_path(preset, st.stage0, root))}
    state, opt_state = resume_state(path, resume, model, 1, var.name, meta["settings"], meta["backbone"])
    previous = set_aside(path, dist.main, state.step > 0)    # the earlier run's files: back if this one is worse
    cache = PrefixCache(model, tok, *video_frames(train_s), st.cache_copies, st.augment, seed, progress=progress,
                        dtype=storage_dtype(st.loop.precision), dist=dist) if st.cache_copies else None  # once

    def save(m, opt, s):
        save_run(path, m, tok, meta, opt, s, f"stage 1, {var.display}, seed {seed}")

    state = fit(model, lambda step, ids: points_batch(train_s, tok, stats, step, ids, seed, st.augment, device,
                                                      cache=cache, batch=st.loop.batch),
                lambda m, b: masked_points_loss(m, b, var.io, st.freeze_vlm),
                lambda m: float(masked_points_loss(m, val, var.io)),
                st.loop, seed, save, state, opt_state, dist, progress, f"stage 1 {var.name}")
    keep_better(path, state, previous, force, dist.main)    # never worse: train/never_worse.py
    return {"path": path, "state": state, "model": model, "tokenizer": tok, "stats": stats, "data": data,
            "settings": st, "dist": dist}


def _data_meta(data) -> dict:
    """Per dataset: episodes, train/val samples and a hash of the episode seeds (the data manifest)."""
    from .runs import manifest_hash

    return {ds.name: {"episodes": len(ds.clouds), "train_samples": len(ds.split_index("train")),
                      "val_samples": len(ds.split_index("val")),
                      "val_seeds": [int(pc.seed) for pc, v in zip(ds.clouds, ds.val_episode) if v],
                      "seeds": [int(pc.seed) for pc in ds.clouds],
                      "manifest_hash": manifest_hash([(pc.seed, pc.task) for pc in ds.clouds])} for ds in data}

