"""Stage 2: action alignment. The Predictor learns robot actions from the labeled demos.

The VLM and the Predictor *transformer* come from stage 1 (for pi0 (B): the stage-0 VLM and a
fresh Predictor); the ``actions`` encoders/decoders are *fresh* (docs/method.md, section 8)::

    x = normalise(a_t .. a_{t+c-1})                               (B, c, 7)
    L_action = mean_b mean_{k,d} || v_theta(x_tau, tau | I_t, l, q_{t-1}) - u ||^2   (x_tau, u: flow.py)

Everything trains (the paper's choice; ``freeze_vision`` measures the frozen encoder, ``freeze_vlm``
the whole VLM frozen: then its prefix runs without gradients and the Predictor reads its KV cache h,
the same function as the joint pass, about twice as fast here). The
``cotrain`` variant adds stage 1's loss on the video data, L = L_points + L_action; the
``separate`` variant trains a fresh Predictor tower for the actions (``train/variants.py``).
Action and state normalisation (training split) is stored in the checkpoint.

``python -m minimotovla train --stage 2 --variant motovla-rh`` (``train/cli.py``).
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
import torch

from .. import flow
from ..datasets.split import FrameCache, preload
from ..datasets.stage1 import Stage1Stats
from ..datasets.stage2 import Stage2Config, Stage2Stats, load_stage2, make_batch, stage2_stats
from ..model import MotoVLA
from ..presets import check_preset, current_preset, pick
from ..utils import BadInput, get_device, set_seed
from . import grounding
from .augment import AugmentConfig, augment
from .checkpoint import backbone_id, load_stage0, stage0_path
from .loop import LoopSettings, fit, init_dist, sample_noise, step_rng
from .prefix_cache import PrefixCache, check_copies, stage2_frames
from .runs import load_run, manifest_hash, resume_state, run_dir, run_name, save_run, tokens_for
from .stage1 import stage1_path
from .variants import Variant, get_variant, stage1_variant


@dataclass(frozen=True)
class Stage2Settings:
    loop: LoopSettings                                          # steps, batch, lr, warm-up, validation
    augment: AugmentConfig = field(default_factory=AugmentConfig)  # image augmentation
    freeze_vision: bool = False                                 # keep the vision encoder fixed (paper: trains)
    freeze_vlm: bool = False                                    # keep the whole VLM fixed, train the Predictor only
    boxes: bool = False                                         # stage-0 box centres join the state (grounding.py)
    box_labels: str = "simulator"                               # boxes: training frames' centres, "simulator" or "detector"
    head: str = "linear"                                        # action decoder: "linear" (pi0) or "mlp" (predictor.py)
    keep: str = "best"                                          # weights policies use: lowest validation loss or "final"
    cache_copies: int = 0                                       # freeze_vlm: h computed once, K augmented copies; 0: each step
    val_fraction: float = 0.1                                   # labeled episodes held out per task


STAGE2 = {
    "tiny": Stage2Settings(LoopSettings(steps=4, batch=4, lr=1e-3, warmup=2, val_every=2, val_samples=4)),
    "smoke": Stage2Settings(LoopSettings(steps=6, batch=4, lr=1e-3, warmup=2, val_every=3, val_samples=8)),
    "classroom": Stage2Settings(LoopSettings(steps=600, batch=32, lr=1e-3, warmup=100, val_every=100,
                                             val_samples=128)),
    # the classroom data and stage 1, five times the steps (docs/experiments.md, "The long preset")
    "long": Stage2Settings(LoopSettings(steps=3000, batch=32, lr=1e-3, warmup=100, val_every=100, val_samples=128)),
    # the VLM frozen and its KV cache computed once (prefix_cache.py): the Predictor alone, 16x long's samples;
    # the last weights, not the lowest validation loss (chosen on validation rollouts, docs/experiments.md)
    "frozen": Stage2Settings(LoopSettings(steps=24000, batch=64, lr=1e-3, warmup=100, val_every=100, val_samples=128),
                             freeze_vlm=True, cache_copies=4, keep="final"),
}


def stage2_settings(preset: str, freeze_vision: bool | None = None, freeze_vlm: bool | None = None,
                    shift: int | None = None, boxes: bool | None = None, head: str | None = None,
                    box_labels: str | None = None, cache_copies: int | None = None, **loop) -> Stage2Settings:
    """The preset's settings with the loop fields, the freezing and the augmentation shift overridden where given."""
    st = pick(STAGE2, preset)
    st = replace(st, loop=replace(st.loop, **{k: v for k, v in loop.items() if v is not None}))
    if shift is not None:
        st = replace(st, augment=replace(st.augment, shift=int(shift)))
    if freeze_vlm is not None:
        st = replace(st, freeze_vlm=bool(freeze_vlm))
    if boxes is not None:
        st = replace(st, boxes=bool(boxes))
    if head is not None:
        st = replace(st, head=str(head))
    if box_labels is not None:
        if box_labels not in grounding.LABELS:
            raise BadInput(f"box_labels must be one of {', '.join(grounding.LABELS)}, got {box_labels!r}")
        st = replace(st, box_labels=str(box_labels))
    if cache_copies is not None:
        st = replace(st, cache_copies=int(cache_copies))
    check_copies(st.cache_copies, st.freeze_vlm)
    return st if freeze_vision is None else replace(st, freeze_vision=bool(freeze_vision))


def build_stage2_model(var: Variant, stage1_ckpt: dict | None, stage0=None, preset=None, root=None,
                       extra_state: int = 0, head: str = "linear"):
    """(MotoVLA for actions, tokenizer): the VLM and Predictor transformer of stage 1 (pi0: stage 0
    and fresh), *fresh* action encoders/decoders; ``cotrain`` also keeps stage 1's point io set.
    ``extra_state``: numbers added to the proprioception (the boxes, ``grounding.py``); ``head``:
    the action decoder (``PredictorConfig.action_head``)."""
    from .runs import model_from_run

    io = ("actions", var.io) if var.cotrain else ("actions",)
    if stage1_ckpt is None:                                               # pi0 (B)
        vlm, tok, cfg, _ = load_stage0(stage0_path(preset, stage0, root), preset)
        model = MotoVLA(_with_state(cfg, extra_state, head), io)
        model.vlm.load_state_dict(vlm.state_dict())
        return model, tok
    s1, tok = model_from_run(stage1_ckpt, "stage 1", weights="best")
    model = MotoVLA(_with_state(s1.cfg, extra_state, head), io)
    model.vlm.load_state_dict(s1.vlm.state_dict())
    if not var.separate:                                                  # separate: a fresh tower
        own = {k: v for k, v in s1.predictor.state_dict().items() if not k.startswith("io.")}
        model.predictor.load_state_dict({**model.predictor.state_dict(), **own})
    if var.cotrain:
        model.predictor.io[var.io].load_state_dict(s1.predictor.io[var.io].state_dict())
    return model, tok


def _with_state(cfg, extra: int, head: str = "linear"):
    """A copy of ``cfg`` whose action state has ``extra`` more numbers than q, with the action head ``head``."""
    return replace(cfg, predictor=replace(cfg.predictor, proprio_dim=cfg.predictor.proprio_dim + int(extra),
                                          action_head=head))


def load_labeled(preset: str, image_size: int, val_fraction: float, root=None, progress: bool = False):
    from ..sim.generate import ensure_datasets, labeled_dir

    ensure_datasets(preset=preset, root=root, datasets=("labeled",))
    ds = load_stage2(labeled_dir(preset, root), Stage2Config(val_fraction=val_fraction))
    ds.frames = FrameCache(10**6, image_size)
    preload(ds.frames, ds.paths, ds.seeds, progress, "labeled frames")
    if not len(ds.split_index("train")) or not len(ds.split_index("val")):
        raise BadInput(f"stage 2: the labeled set gives {len(ds.split_index('train'))} training and "
                       f"{len(ds.split_index('val'))} validation samples from {len(ds.paths)} episodes; need both")
    return ds


def action_batch(ds, tok, stats: Stage2Stats, rows, ids, seed, step, aug: AugmentConfig, device,
                 images: bool = True) -> dict:
    """The normalised stage-2 batch of global sample ids ``ids`` (rows: the step's global draw);
    ``images=False``: without image and prompt (the Predictor reads a cached h, ``prefix_cache.py``)."""
    b = make_batch(ds, [rows[i] for i in ids], images)
    if images:
        b["image"] = augment(b["image"], [np.random.default_rng([seed, step, i, 1]) for i in ids], aug)
        b["tokens"], b["valid"] = tokens_for(tok, b["instruction"])
    b["state"] = stats.q.normalize(b["q_prev"])                              # (B, 7)
    if getattr(ds, "boxes", None) is not None:                                # (B, 7 + 4): grounding.py
        g = np.stack([ds.boxes[e][f] for e, f in np.asarray([rows[i] for i in ids]).reshape(-1, 2)])
        b["state"] = torch.cat([b["state"], grounding.normalise(g)], 1)
    b["x"] = stats.actions.normalize(b["actions"])                           # (B, c, 7)
    b["eps"], b["tau"] = sample_noise(ids, b["x"].shape[1:], seed, step)
    return {k: v.to(device) if isinstance(v, torch.Tensor) else v for k, v in b.items()}


def action_loss(model: MotoVLA, b: dict, frozen_vlm: bool = False) -> torch.Tensor:
    """L_action of the module docstring (each sample weighs the same). ``frozen_vlm``: the VLM's
    prefix under no_grad, the Predictor from its cache (``MotoVLA.velocity``)."""
    x_tau = flow.noisy_sample(b["x"], b["eps"], b["tau"])                     # (B, c, 7)
    if "h" in b:                                                             # the frozen VLM's h, cached
        v = model.velocity(b["h"], b["state"], x_tau, b["tau"], "actions")
    elif frozen_vlm:
        with torch.no_grad():
            h = model.encode_prefix(b["image"], b["tokens"], b["valid"])
        v = model.velocity(h, b["state"], x_tau, b["tau"], "actions")
    else:
        v = model.velocity_joint(b["image"], b["tokens"], b["valid"], b["state"], x_tau, b["tau"], "actions")
    return ((v - flow.target_velocity(b["x"], b["eps"])) ** 2).flatten(1).mean(1).mean()


def train_stage2(preset: str | None = None, variant: str = "motovla-rh", seed: int = 0, steps=None, batch=None,
                 lr=None, device=None, resume: bool = False, progress: bool = True, root=None,
                 freeze_vision: bool | None = None, stage0=None, labeled_fraction: float = 1.0,
                 weights=None, decay=None, freeze_vlm: bool | None = None, shift: int | None = None,
                 boxes: bool | None = None, head: str | None = None, box_labels: str | None = None,
                 cache_copies: int | None = None, human_pace: float | None = None) -> dict:
    """Train stage 2 of ``variant`` (from its stage-1 run; pi0: from stage 0); save ``<run>/stage2.pt``.
    ``labeled_fraction`` < 1 keeps that share of each task's training episodes (data-efficiency runs);
    ``weights``, ``human_pace``: the stage-1 run of that video mixture or pace (``train --stage 1 --weights``,
    ``--human-pace``); ``freeze_vlm``,
    ``shift``, ``boxes``, ``box_labels``, ``head``, ``cache_copies``: see :class:`Stage2Settings` and ``train/augment.py``."""
    preset = check_preset(preset or current_preset())
    var = get_variant(variant)
    st = stage2_settings(preset, freeze_vision, freeze_vlm, shift, boxes, head, box_labels, cache_copies,
                         steps=steps, batch=batch, lr=lr, decay=decay)
    set_seed(seed)
    device = get_device(device)
    dist = init_dist(device)
    if weights is not None:
        var = replace(var, weights=tuple(float(w) for w in weights))
    if human_pace is not None:
        var = replace(var, human_pace=float(human_pace))
    s1_var = stage1_variant(var)                                       # co-training starts from (R + H)'s run
    s1_path = stage1_path(preset, run_name(s1_var), seed, root)
    if var.has_stage1 and not s1_path.exists():
        raise BadInput(f"stage 2 of {var.name!r} starts from stage 1: {s1_path} not found "
                       f"(python -m minimotovla train --stage 1 --variant {s1_var.name} --seed {seed})")
    s1 = load_run(s1_path, stage=1, variant=s1_var.name) if var.has_stage1 else None
    model, tok = build_stage2_model(var, s1, stage0, preset, root, grounding.N_BOX if st.boxes else 0, st.head)
    model.vlm.vision.requires_grad_(not st.freeze_vision)
    if st.freeze_vlm:
        model.vlm.requires_grad_(False)
    S = model.cfg.vlm.vision.image_size
    ds = load_labeled(preset, S, st.val_fraction, root, progress)
    keep_fraction(ds, labeled_fraction)
    detector = load_stage0(stage0_path(preset, stage0, root), preset) if st.boxes else None   # (vlm, tok, cfg, ckpt)
    ds.boxes = _box_labels(st, detector, ds, progress)
    stats = stage2_stats(ds)
    video = _cotrain_data(var, s1, preset, model, root, progress) if var.cotrain else None
    model.to(device)
    path = run_dir(preset, run_name(var), seed, root) / stage2_file(labeled_fraction, st.boxes, st.head)
    val_rows = ds.split_index("val")[np.random.default_rng([54321]).permutation(len(ds.split_index("val")))]
    val = action_batch(ds, tok, stats, val_rows, range(min(st.loop.val_samples, len(val_rows))), 54321, 0,
                       replace(st.augment, enabled=False), device)
    meta = {"stage": 2, "variant": var.name, "display": var.display, "io": list(model.predictor.io), "seed": seed,
            "stats": stats.to_dict(), "points_stats": s1["stats"] if var.cotrain else None,
            "settings": {"preset": preset, "loop": st.loop.to_dict(), "augment": st.augment.to_dict(),
                         "freeze_vision": st.freeze_vision, "freeze_vlm": st.freeze_vlm, "boxes": st.boxes,
                         "head": st.head, "box_labels": st.box_labels if st.boxes else None,
                         "cache_copies": st.cache_copies, "keep": st.keep,
                         "labeled_fraction": labeled_fraction,
                         "val_fraction": st.val_fraction},
            "data": {"labeled": _labeled_meta(ds), **(s1["data"] if s1 else {})},
            "backbone": s1.get("backbone") if s1 else backbone_id(stage0_path(preset, stage0, root))}
    if detector is not None:                                   # the policy detects with this very VLM
        meta.update(detector=detector[0].state_dict(), detector_config=detector[2].to_dict())
    state, opt_state = resume_state(path, resume, model, 2, var.name, meta["settings"], meta["backbone"])
    train_rows = ds.split_index("train")
    cache = PrefixCache(model, tok, len(train_rows), stage2_frames(ds, train_rows), ds.instructions, st.cache_copies,
                        st.augment, seed, progress=progress) if st.cache_copies else None
    video_cache = _video_cache(model, tok, video, st, seed, progress) if cache is not None else None

    def make(step, ids):
        rng = step_rng(seed, step)
        pick = rng.integers(len(train_rows), size=st.loop.batch)           # the step's samples
        b = action_batch(ds, tok, stats, train_rows[pick], ids, seed, step, st.augment, device, images=cache is None)
        if cache is not None:                                             # h from the cache, a random copy each
            copy, ids = rng.integers(cache.copies, size=st.loop.batch), np.asarray(list(ids))
            b["h"] = cache.get(pick[ids], copy[ids], device)
        if video is not None:
            from .stage1 import points_batch

            b["points"] = points_batch(video[0], tok, video[1], step, ids, seed + 1, st.augment, device,
                                       cache=video_cache)
        return b

    def loss(m, b):
        out = action_loss(m, b, st.freeze_vlm)
        if "points" in b:
            from .stage1 import masked_points_loss

            out = out + masked_points_loss(m, b["points"], var.io)
        return out

    def save(m, opt, s):
        save_run(path, m, tok, meta, opt, s, f"stage 2, {var.display}, seed {seed}")

    state = fit(model, make, loss, lambda m: float(action_loss(m, val, st.freeze_vlm)), st.loop, seed, save, state, opt_state,
                dist, progress, f"stage 2 {var.name}", st.keep)
    return {"path": path, "state": state, "model": model, "tokenizer": tok, "stats": stats, "data": ds,
            "settings": st, "dist": dist}


def stage2_file(labeled_fraction: float = 1.0, boxes: bool = False, head: str = "linear") -> str:
    """A run's stage-2 checkpoint name, ``stage2[_labeled<f>][_boxes][_<head>].pt``: a run with an extension
    (boxes in the state, another action head) never replaces the paper's."""
    return ("stage2" + ("" if labeled_fraction >= 1 else f"_labeled{labeled_fraction:g}") + ("_boxes" if boxes else "")
            + ("" if head == "linear" else f"_{head}") + ".pt")


def _box_labels(st: Stage2Settings, detector, ds, progress: bool):
    """g of every training episode (``grounding.py``), or None without boxes."""
    if not st.boxes:
        return None
    if st.box_labels == "simulator":
        return grounding.simulator_centres(ds, progress)
    return grounding.dataset_centres(detector[0], detector[1], ds, progress)


def keep_fraction(ds, fraction: float) -> None:
    """Keep ``fraction`` of each task's *training* episodes (the first by seed); validation stays whole."""
    if not 0 < fraction <= 1:
        raise BadInput(f"labeled_fraction must be in (0, 1], got {fraction}")
    if fraction >= 1:
        return
    drop = np.zeros(len(ds.paths), bool)
    for instr in sorted(set(ds.instructions)):
        train = [e for e in np.argsort(ds.seeds) if ds.instructions[e] == instr and not ds.val_episode[e]]
        drop[train[kept_episodes(len(train), fraction):]] = True
    ds.index = ds.index[~drop[ds.index[:, 0]]]


def kept_episodes(n: int, fraction: float) -> int:
    """How many of a task's ``n`` training episodes ``keep_fraction`` keeps: round(fraction x n), at least one."""
    return n if fraction >= 1 else max(1, int(round(fraction * n)))


def _cotrain_data(var, s1, preset, model, root, progress):
    from .stage1 import load_video_data

    data = load_video_data(preset, var, model.cfg.vlm.vision.image_size, model.cfg.predictor.n_points, root,
                           progress=progress)
    from ..datasets.stage1 import Stage1Sampler

    return Stage1Sampler(data, var.weights, "train"), Stage1Stats.from_dict(s1["stats"])


def _video_cache(model, tok, video, st: Stage2Settings, seed: int, progress: bool):
    """Co-training with a frozen VLM: h of every training *video* sample too, computed once (as stage 1's
    ``cache_copies``), so that the point loss costs a Predictor pass per step, not a VLM pass; None without it."""
    if video is None:
        return None
    from .stage1 import video_frames

    return PrefixCache(model, tok, *video_frames(video[0]), st.cache_copies, st.augment, seed + 1, progress=progress)


def _labeled_meta(ds) -> dict:
    tasks = [str(i) for i in ds.instructions]
    return {"episodes": len(ds.paths), "train_samples": len(ds.split_index("train")),
            "val_samples": len(ds.split_index("val")), "seeds": [int(s) for s in ds.seeds],
            "val_seeds": [int(s) for s, v in zip(ds.seeds, ds.val_episode) if v],
            "manifest_hash": manifest_hash(zip(ds.seeds, tasks))}

