"""Stage 2: action alignment. The Predictor learns robot actions from the labeled demos.

The VLM and the Predictor *transformer* come from stage 1 (for pi0 (B): the stage-0 VLM and a
fresh Predictor); the ``actions`` encoders/decoders are *fresh* (docs/method.md, section 8)::

    x = normalise(a_t .. a_{t+c-1})                               (B, c, 7)
    L_action = mean_b mean_{k,d} || v_theta(x_tau, tau | I_t, l, q_{t-1}) - u ||^2   (x_tau, u: flow.py)

Everything trains in the paper; ``freeze_vision`` measures the frozen encoder, ``freeze_vlm`` (the classroom's,
frozen's and transfer's recipe) the whole VLM frozen: its prefix runs without gradients and the Predictor reads its
KV cache h, the same function as the joint pass, faster. The ``cotrain`` variant adds stage 1's loss on the videos,
L = L_points + L_action; ``separate`` trains a fresh Predictor tower for the actions (``train/variants.py``).
Action and state normalisation (training split) is stored in the checkpoint.

:func:`train_stage2` is the method top to bottom: data, model, loss, loop, checkpoint. The extensions are the
helpers below it, each switched by a field of :class:`Stage2Settings` or by the variant: stage 0's boxes in the
state (:func:`add_boxes`, ``grounding.py``), the frozen VLM's KV cache computed once (:func:`step_batches`,
``prefix_cache.py``), co-training on the videos (:func:`cotrain_data`), the separate tower (:func:`build_stage2_model`).

``python -m minimotovla train --stage 2 --variant motovla-rh`` (``train/cli.py``).
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
import torch

from .. import flow
from ..datasets.split import FrameCache, preload
from ..datasets.stage1 import Stage1Sampler, Stage1Stats
from ..datasets.stage2 import Stage2Config, Stage2Stats, keep_fraction, load_stage2, make_batch, stage2_stats
from ..model import MotoVLA
from ..model.predictor import ACTION_HEADS
from ..presets import check_preset, current_preset, pick
from ..utils import BadInput, get_device, set_seed
from . import grounding, stage1
from .augment import AugmentConfig, augment
from .checkpoint import backbone_id, load_stage0, stage0_path
from .loop import KEEPS, LoopSettings, fit, init_dist, sample_noise, step_rng, storage_dtype, with_overrides
from .never_worse import keep_better, set_aside
from .parallel import main_first
from .prefix_cache import PrefixCache, check_copies, stage2_frames, with_prefix
from .runs import load_run, manifest_hash, resume_state, run_dir, run_name, save_run, tokens_for
from .variants import Variant, get_variant, stage1_variant, with_videos


@dataclass(frozen=True)
class Stage2Settings:
    """Every setting of a stage-2 run but the preset, variant, seed and device (:func:`stage2_settings`)."""

    # the method: pi0's recipe for the action expert (docs/method.md, section 8)
    loop: LoopSettings                                  # steps, batch, lr, warm-up, validation, lr decay
    augment: AugmentConfig = field(default_factory=AugmentConfig)  # image augmentation (train/augment.py)
    val_fraction: float = 0.1                           # labeled episodes held out per task
    labeled_fraction: float = 1.0                       # share of each task's training episodes kept, the first
                                                        # by seed (data-efficiency runs; 1: all)
    keep: str = "best"                                  # weights policies use: "best" (lowest validation loss)
                                                        # or "final" (the last)
    stage0: str | None = None                           # pi0 (B), boxes: the stage-0 checkpoint (None: the
                                                        # preset's backbone, train/checkpoint.py: find_stage0)
    weights: tuple | None = None                        # start from the stage-1 run of these video mixture
                                                        # weights (train --stage 1 --weights; None: the variant's)

    # research knobs: what trains (the paper: everything)
    freeze_vision: bool = False                         # keep the vision encoder fixed
    freeze_vlm: bool = False                            # keep the whole VLM fixed, train the Predictor only
    cache_copies: int = 0                               # freeze_vlm: h of every training frame computed once,
                                                        # under K augmentation draws (prefix_cache.py); 0: each step

    # extensions, not the paper (docs/deviations.md)
    boxes: bool = False                                 # stage-0 box centres join the state (grounding.py)
    box_labels: str = "simulator"                       # boxes: the training frames' centres, "simulator" or
                                                        # "detector" (its answers)
    head: str = "linear"                                # action decoder: "linear" (pi0) or "mlp" (predictor.py)
    human_pace: float | None = None                     # start from the stage-1 run whose human videos were read
                                                        # at this pace (datasets/stage1.py; None: as recorded)
    onset_share: float | None = None                    # start from the stage-1 run that drew this share at
                                                        # motion onset (datasets/stage1.py; None: uniform)
    stage1_boxes: bool | None = None                    # start from the stage-1 run that read the box centres
                                                        # (datasets/stage1.py, "Boxes"; needs boxes; None: no)
    fresh_subset: bool = False                          # labeled_fraction < 1: each training seed draws its own
                                                        # subset of the demos (False: the first by seed, one
                                                        # subset for every seed; keep_fraction)

    def __post_init__(self):
        if self.stage1_boxes and not self.boxes:
            raise BadInput("stage1_boxes (a stage 1 that read the box centres) needs boxes in stage 2's state too")
        if self.box_labels not in grounding.LABELS:
            raise BadInput(f"box_labels must be one of {', '.join(grounding.LABELS)}, got {self.box_labels!r}")
        if self.head not in ACTION_HEADS:
            raise BadInput(f"head must be one of {', '.join(ACTION_HEADS)}, got {self.head!r}")
        if self.keep not in KEEPS:
            raise BadInput(f"keep must be one of {', '.join(KEEPS)}, got {self.keep!r}")
        if not 0 < self.labeled_fraction <= 1:
            raise BadInput(f"labeled_fraction must be in (0, 1], got {self.labeled_fraction}")
        check_copies(self.cache_copies, self.freeze_vlm)

    def record(self, preset: str) -> dict:
        """The settings a checkpoint records (and ``--resume`` compares)."""
        return {"preset": preset, "loop": self.loop.to_dict(), "augment": self.augment.to_dict(),
                "freeze_vision": self.freeze_vision, "freeze_vlm": self.freeze_vlm, "boxes": self.boxes,
                "head": self.head, "box_labels": self.box_labels if self.boxes else None,
                "cache_copies": self.cache_copies, "keep": self.keep, "labeled_fraction": self.labeled_fraction,
                "val_fraction": self.val_fraction, **({"fresh_subset": True} if self.fresh_subset else {})}


STAGE2 = {
    "tiny": Stage2Settings(LoopSettings(steps=4, batch=4, lr=1e-3, warmup=2, val_every=2, val_samples=4)),
    # the classroom's code path (the cache, the boxes, the last weights) in a few steps
    "smoke": Stage2Settings(LoopSettings(steps=6, batch=4, lr=1e-3, warmup=2, val_every=3, val_samples=8,
                                         decay="cosine"), keep="final", freeze_vlm=True, cache_copies=2, boxes=True),
    # notebook 06, make demo: the frozen preset's recipe on 50 demos per task, 2000 x 256, the rate decayed by a
    # cosine (validation rollouts of pi0 (B): 34.4 -> 54.2 %; docs/experiments.md, "The classroom recipe")
    "classroom": Stage2Settings(LoopSettings(steps=2000, batch=256, lr=2e-3, warmup=100, val_every=100,
                                             val_samples=128, precision="bf16", decay="cosine"),
                                keep="final", freeze_vlm=True, cache_copies=4, boxes=True),
    # historical: the earlier classroom stage 2 (600 x 32, everything training) five times as long
    "long": Stage2Settings(LoopSettings(steps=3000, batch=32, lr=1e-3, warmup=100, val_every=100, val_samples=128)),
    # the earlier headline experiment (results/experiment/frozen150_boxes/): the VLM frozen, its KV cache computed
    # once (prefix_cache.py), stage 0's boxes, the last weights (chosen on validation rollouts); 6000 x 256 in bf16,
    # the samples of the committed runs' 24000 x 64 in fp32 in a quarter of the steps (docs/experiments.md, "Speed")
    "frozen": Stage2Settings(LoopSettings(steps=6000, batch=256, lr=2e-3, warmup=100, val_every=100, val_samples=128,
                                          precision="bf16"), keep="final", freeze_vlm=True, cache_copies=4, boxes=True),
    # the transfer experiment (docs/experiments.md): frozen's recipe on the classroom's 50 demos per task (a third
    # of frozen's demos in a third of its steps), from the stage 1 of STAGE1["transfer"] (onset share, box centres)
    "transfer": Stage2Settings(LoopSettings(steps=2000, batch=256, lr=2e-3, warmup=100, val_every=100,
                                            val_samples=128, precision="bf16"), keep="final", freeze_vlm=True,
                               cache_copies=4, boxes=True, fresh_subset=True, onset_share=0.5, stage1_boxes=True),
}


def stage2_settings(preset: str, **overrides) -> Stage2Settings:
    """The preset's row of :data:`STAGE2` (``presets.pick``) with ``overrides``: fields of
    :class:`Stage2Settings`, of its ``loop`` (steps, batch, lr, decay, ...) or ``shift`` (None keeps one)."""
    return with_overrides(pick(STAGE2, preset), **overrides)


def train_stage2(preset: str | None = None, variant: str = "motovla-rh", seed: int = 0, steps=None, batch=None,
                 lr=None, device=None, resume: bool = False, progress: bool = True, root=None,
                 settings: Stage2Settings | None = None, force: bool = False, **overrides) -> dict:
    """Train stage 2 of ``variant`` (from its stage-1 run; pi0 (B): from stage 0); save ``<run>/stage2.pt``
    (:func:`stage2_file`). ``settings``: the rest (default: the preset's, :func:`stage2_settings`);
    ``overrides``: fields of it replaced, e.g. ``boxes=True``. Returns the run (path, state, model, ...). A run
    that diverged or ended worse than the checkpoint it would replace keeps that one (``force``: unless merely
    worse; ``never_worse.py``)."""
    preset = check_preset(preset or current_preset())
    st = with_overrides(settings or stage2_settings(preset), steps=steps, batch=batch, lr=lr, **overrides)
    set_seed(seed)
    device = get_device(device)
    dist = init_dist(device)
    var = s1_knobs(variant, st)
    if var.stage1_boxes and var.cotrain:
        raise BadInput("stage1_boxes: co-training's point loss on the videos does not read box centres")
    s1 = stage1_run(var, preset, seed, root)                                 # None for pi0 (B)
    model, tok = build_stage2_model(var, s1, st.stage0, preset, root, grounding.N_BOX if st.boxes else 0, st.head)
    freeze_for_stage2(model, st)
    with main_first(dist):                                                  # generated once, by rank 0
        if dist.main and dist.world > 1:
            prepare_data(var, preset, model, root, progress)
    ds = load_labeled(preset, model.cfg.vlm.vision.image_size, st.val_fraction, root, progress, not st.cache_copies)
    keep_fraction(ds, st.labeled_fraction, seed if st.fresh_subset else None)
    detector = add_boxes(ds, st, preset, root, progress)                    # None without boxes
    stats = stage2_stats(ds)
    video = cotrain_data(var, s1, preset, model, root, progress) if var.cotrain else None
    model.to(device)
    path = stage2_path(preset, variant, seed, st, root)
    val = val_batch(ds, tok, stats, st, device)
    val = with_prefix(model, val) if st.freeze_vlm else val               # a frozen VLM's h of it, once
    meta = run_meta(var, seed, preset, st, model, stats, ds, s1, detector, root)
    state, opt_state = resume_state(path, resume, model, 2, var.name, meta["settings"], meta["backbone"])
    previous = set_aside(path, dist.main, state.step > 0)    # the earlier run's files: back if this one is worse
    batches = step_batches(model, tok, ds, stats, st, seed, device, video, progress, dist)

    def loss(m, b):                                   # L_action, + L_points on the videos when co-training
        out = action_loss(m, b, st.freeze_vlm)
        return out + stage1.masked_points_loss(m, b["points"], var.io, st.freeze_vlm) if "points" in b else out

    def save(m, opt, s):
        save_run(path, m, tok, meta, opt, s, f"stage 2, {var.display}, seed {seed}")

    state = fit(model, batches, loss, lambda m: float(action_loss(m, val, st.freeze_vlm)), st.loop, seed, save,
                state, opt_state, dist, progress, f"stage 2 {var.name}", st.keep)
    keep_better(path, state, previous, force, dist.main)    # never worse: train/never_worse.py
    return {"path": path, "state": state, "model": model, "tokenizer": tok, "stats": stats, "data": ds,
            "settings": st, "dist": dist}


# ----------------------------------------------------------------------------- the main path's parts
def stage1_run(var: Variant, preset: str, seed: int, root=None) -> dict | None:
    """The stage-1 checkpoint stage 2 of ``var`` starts from (co-training: MotoVLA (R + H)'s); None for pi0 (B)."""
    if not var.has_stage1:
        return None
    s1_var = stage1_variant(var)
    path = stage1.stage1_path(preset, run_name(s1_var), seed, root)
    if not path.exists():
        raise BadInput(f"stage 2 of {var.name!r} starts from stage 1: {path} not found "
                       f"(python -m minimotovla train --stage 1 --variant {s1_var.name} --seed {seed})")
    return load_run(path, stage=1, variant=s1_var.name)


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


def freeze_for_stage2(model: MotoVLA, st: Stage2Settings) -> None:
    """Everything trains but what ``st`` freezes: the vision encoder, or the whole VLM."""
    model.vlm.vision.requires_grad_(not st.freeze_vision)
    if st.freeze_vlm:
        model.vlm.requires_grad_(False)


def _with_state(cfg, extra: int, head: str = "linear"):
    """A copy of ``cfg`` whose action state has ``extra`` more numbers than q, with the action head ``head``."""
    return replace(cfg, predictor=replace(cfg.predictor, proprio_dim=cfg.predictor.proprio_dim + int(extra),
                                          action_head=head))


def prepare_data(var: Variant, preset: str, model, root=None, progress: bool = False) -> None:
    """Generate (co-training: and lift) what the run still needs (``train --procs``: rank 0 first, main_first)."""
    from ..sim.generate import ensure_datasets

    ensure_datasets(preset=preset, root=root, datasets=("labeled",))
    if var.cotrain:
        stage1.prepare_videos(preset, var, model.cfg.predictor.n_points, root, progress)


def load_labeled(preset: str, image_size: int, val_fraction: float, root=None, progress: bool = False,
                 preload_frames: bool = True):
    """The labeled set of ``preset`` (generated if missing), split, its frames at ``image_size`` (preloaded or read on use)."""
    from ..sim.generate import ensure_datasets, labeled_dir

    ensure_datasets(preset=preset, root=root, datasets=("labeled",))
    ds = load_stage2(labeled_dir(preset, root), Stage2Config(val_fraction=val_fraction))
    ds.frames = FrameCache(10**6, image_size)
    if preload_frames:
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


def val_batch(ds, tok, stats: Stage2Stats, st: Stage2Settings, device) -> dict:
    """The same validation samples (and noise) at every validation, without augmentation."""
    rows = ds.split_index("val")[np.random.default_rng([54321]).permutation(len(ds.split_index("val")))]
    return action_batch(ds, tok, stats, rows, range(min(st.loop.val_samples, len(rows))), 54321, 0,
                        replace(st.augment, enabled=False), device)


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


def run_meta(var: Variant, seed: int, preset: str, st: Stage2Settings, model, stats, ds, s1, detector,
             root=None) -> dict:
    """What the checkpoint keeps besides the weights: the run, its normalisation, settings, data and
    backbone; with boxes also the detector (the policy detects with this very VLM)."""
    meta = {"stage": 2, "variant": var.name, "display": var.display, "io": list(model.predictor.io), "seed": seed,
            "stats": stats.to_dict(), "points_stats": s1["stats"] if var.cotrain else None,
            "settings": st.record(preset), "data": {"labeled": _labeled_meta(ds), **(s1["data"] if s1 else {})},
            "backbone": s1.get("backbone") if s1 else backbone_id(stage0_path(preset, st.stage0, root))}
    if detector is not None:
        meta.update(detector=detector[0].state_dict(), detector_config=detector[2].to_dict())
    return meta


def step_batches(model, tok, ds, stats, st: Stage2Settings, seed: int, device, video=None, progress=False,
                 dist=None):
    """``make_batch(step, ids)`` of :func:`loop.fit`: the step's labeled samples (:func:`action_batch`).
    With ``cache_copies`` their h comes from a :class:`PrefixCache` built here (a random copy each);
    co-training adds the step's video batch under ``"points"`` (its h cached too). ``dist``: the processes
    of ``train --procs N``, which build the caches together (``parallel.py``)."""
    rows = ds.split_index("train")
    cache = PrefixCache(model, tok, len(rows), stage2_frames(ds, rows), ds.instructions, st.cache_copies,
                        st.augment, seed, progress=progress, dtype=storage_dtype(st.loop.precision),
                        dist=dist) if st.cache_copies else None
    video_cache = _video_cache(model, tok, video, st, seed, progress, dist) if cache is not None else None

    def make(step, ids):
        rng = step_rng(seed, step)
        drawn = rng.integers(len(rows), size=st.loop.batch)               # the step's samples
        b = action_batch(ds, tok, stats, rows[drawn], ids, seed, step, st.augment, device, images=cache is None)
        if cache is not None:                                             # h from the cache, a random copy each
            copy, ids = rng.integers(cache.copies, size=st.loop.batch), np.asarray(list(ids))
            b["h"] = cache.get(drawn[ids], copy[ids], device)
        if video is not None:
            b["points"] = stage1.points_batch(video[0], tok, video[1], step, ids, seed + 1, st.augment, device,
                                              batch=st.loop.batch,
                                              cache=video_cache)
        return b
    return make


def s1_knobs(variant: str, st: Stage2Settings) -> Variant:
    """``variant`` with the stage-1 run ``st`` starts from (weights, pace, onset share, box centres)."""
    return with_videos(get_variant(variant), st.weights, st.human_pace, st.onset_share, st.stage1_boxes)


def stage2_path(preset: str, variant: str, seed: int, st: Stage2Settings, root=None):
    """The checkpoint :func:`train_stage2` writes for ``variant`` under ``st``: ``<run>/``:func:`stage2_file`."""
    return run_dir(preset, run_name(s1_knobs(variant, st)), seed, root) / stage2_file(st.labeled_fraction, st.boxes, st.head)


def stage2_file(labeled_fraction: float = 1.0, boxes: bool = False, head: str = "linear") -> str:
    """A run's stage-2 checkpoint name, ``stage2[_labeled<f>][_boxes][_<head>].pt``: a run with an extension
    (boxes in the state, another action head) never replaces the paper's."""
    return ("stage2" + ("" if labeled_fraction >= 1 else f"_labeled{labeled_fraction:g}") + ("_boxes" if boxes else "")
            + ("" if head == "linear" else f"_{head}") + ".pt")


# ----------------------------------------------------------------------------- extensions
def add_boxes(ds, st: Stage2Settings, preset: str, root=None, progress: bool = False):
    """Boxes in the state (``grounding.py``): ``ds.boxes``, g of every frame of every episode (``box_labels``:
    from the simulator or from the detector's answers), and the detector, the stage-0 VLM (vlm, tok, cfg,
    ckpt) the policy detects with. Without boxes ``ds.boxes`` and the returned detector are None."""
    ds.boxes = None
    if not st.boxes:
        return None
    detector = load_stage0(stage0_path(preset, st.stage0, root), preset)
    if st.box_labels == "simulator":
        ds.boxes = grounding.simulator_centres(ds, progress)
    else:
        ds.boxes = grounding.dataset_centres(detector[0], detector[1], ds, progress)
    return detector


def cotrain_data(var: Variant, s1: dict, preset: str, model, root=None, progress: bool = False):
    """Co-training: (sampler of the stage-1 videos' training samples, their normalisation as stage 1 had it)."""
    data = stage1.load_video_data(preset, var, model.cfg.vlm.vision.image_size, model.cfg.predictor.n_points, root,
                                  progress=progress, videos_per_task=s1["settings"].get("videos_per_task"))
    return Stage1Sampler(data, var.weights, "train"), Stage1Stats.from_dict(s1["stats"])


def _video_cache(model, tok, video, st: Stage2Settings, seed: int, progress: bool, dist=None):
    """Co-training with a frozen VLM: h of every training *video* sample too, computed once (as stage 1's
    ``cache_copies``), so that the point loss costs a Predictor pass per step, not a VLM pass; None without it."""
    if video is None:
        return None
    return PrefixCache(model, tok, *stage1.video_frames(video[0]), st.cache_copies, st.augment, seed + 1,
                       progress=progress, dtype=storage_dtype(st.loop.precision), dist=dist)


def _labeled_meta(ds) -> dict:
    """Episodes, samples, seeds and the manifest hash of the labeled set a run saw."""
    tasks = [str(i) for i in ds.instructions]
    return {"episodes": len(ds.paths), "train_samples": len(ds.split_index("train")),
            "val_samples": len(ds.split_index("val")), "seeds": [int(s) for s in ds.seeds],
            "val_seeds": [int(s) for s, v in zip(ds.seeds, ds.val_episode) if v],
            "manifest_hash": manifest_hash(zip(ds.seeds, tasks))}

