"""``python -m minimotovla train --stage N``: the command line of the training stages.

- Stage 0: pretrain the tiny VLM on toy vision-language tasks over rendered scenes
  (``train/stage0.py``), the stand-in for PaliGemma's web pretraining: the answers'
  cross-entropy plus a per-patch segmentation loss (``--aux-weight``).
- Stage 1: the dynamics Predictor on lifted video (``train/stage1.py``).
- Stage 2: actions from the labeled demos (``train/stage2.py``).

Stages 1 and 2 take ``--variant`` (``train/variants.py``: pi0 (B), MotoVLA (R), MotoVLA (R + H)
and the ablations), ``--resume``, and run under ``torchrun --nproc_per_node N`` (DDP).
Checkpoints: ``train/checkpoint.py`` (stage 0), ``train/runs.py`` (stages 1, 2).
"""
from __future__ import annotations

import argparse
import math
import os
from pathlib import Path

import numpy as np

from ..presets import check_preset, current_preset
from ..utils import BadInput, check_float, check_int, check_writable_dir, get_device, outputs_root
from .loop import DECAYS, PRECISIONS
from .variants import variant_help

MAX_STEPS = 1_000_000  # optimiser steps (the classroom preset uses a few thousand)
MAX_BATCH = 512        # images per batch (the classroom stage 0 uses 8, each with 8 questions)
MAX_THREADS = 256
MAX_PROCS = 64         # --procs: processes at most
MAX_AUX_WEIGHT = 100.0  # weight of the segmentation loss beside the answers' (the presets use 1)
MAX_LOC_SIGMA = 64.0    # std of the soft location targets, in bins (there are 64 bins)
MAX_SHIFT = 16          # --shift: pixels of random image shift at most (the classroom images are 96 px)
MAX_CACHE_COPIES = 64   # --cache-copies: augmented copies of the KV cache at most (each about 0.5 GB at the classroom size)
MAX_WEIGHT = 1e6        # --weights: each mixture weight at most (only their ratios matter)
STAGE12_ONLY = ("freeze_vlm", "freeze_vision", "shift", "boxes", "box_labels", "head", "cache_copies",
                "human_pace", "onset_share", "stage1_boxes", "precision", "force")  # flags stage 0 refuses
STAGE0_ONLY = ("aux_weight", "ref_weight", "pack", "loc_init", "loc_sigma", "schedule", "ground",
               "init")  # flags stages 1 / 2 refuse


def _main_stage0(args) -> int:
    from .stage0 import train_stage0

    out = train_stage0(args.preset, args.steps, args.batch, args.lr, args.seed, args.device,
                       progress=not args.no_progress, aux_weight=args.aux_weight, pack=True if args.pack else None,
                       loc_init=args.loc_init, loc_sigma=args.loc_sigma, schedule=args.schedule,
                       eval_split=args.eval_split, ref_weight=args.ref_weight, ground=args.ground, init=args.init)
    m, s = out["metrics"], out["settings"]
    print(f"stage 0 ({s['preset']}): {s['steps']} steps x {s['batch']} images x {s['per_image']} questions "
          f"in {s['train_seconds']:.0f} s, "
          f"final loss {np.mean(out['history']['loss'][-20:]):.3f}")
    if m:
        print(f"{s['eval_split']} scenes (n={m['n_scenes']}): "
              f"detection centre error {m['detect_centre_err_px']:.2f} px of the "
              f"{out['config'].vlm.vision.image_size}-px input (median {m['detect_centre_err_median_px']:.2f}), "
              f"IoU {m['detect_iou']:.2f} (IoU>0.5: {m['detect_iou50']:.0%}); yes/no accuracy {m['exists_acc']:.1%}; "
              f"object list exact {m['list_exact']:.1%}, F1 {m['list_f1']:.2f}")
    print(f"checkpoint: {out['path']}  (full held-out table: python -m minimotovla vlm-report {out['path']})")
    return 0


def _main_stage12(args) -> int:
    from .stage1 import stage1_settings, train_stage1
    from .stage2 import stage2_settings, train_stage2

    common = dict(decay=args.decay, weights=args.weights, freeze_vlm=args.freeze_vlm, cache_copies=args.cache_copies,
                  human_pace=args.human_pace, onset_share=args.onset_share, precision=args.precision,
                  stage1_boxes=args.stage1_boxes)                                                   # None: preset's
    if args.stage == 1:
        train, st = train_stage1, stage1_settings(args.preset, args.variant, **common)
    else:
        train, st = train_stage2, stage2_settings(args.preset, **common, freeze_vision=args.freeze_vision,
                                                  labeled_fraction=args.labeled_fraction, shift=args.shift,
                                                  boxes=args.boxes, head=args.head, box_labels=args.box_labels)
    out = train(args.preset, args.variant, args.seed, args.steps, args.batch, args.lr, args.device, args.resume,
                not args.no_progress, settings=st, force=bool(args.force))
    if not out["dist"].main:
        return 0
    s, h = out["state"], out["state"].history
    B = out["settings"].loop.batch
    print(f"stage {args.stage} ({args.variant}, {args.preset}, seed {args.seed}): {s.step} steps x {B} samples in "
          f"{s.seconds:.0f} s ({s.step * B / max(s.seconds, 1e-9):.1f} samples/s); final loss "
          f"{np.mean(h['loss'][-20:]):.4f}; best validation loss {s.best_val:.4f} at step {s.best_step}")
    print(f"checkpoint: {out['path']}  (loss curve: {out['path'].with_name(out['path'].stem + '_loss.png')})")
    return 0


STAGES = {0: _main_stage0, 1: _main_stage12, 2: _main_stage12}


GROUPS = ("the method", "stage 0 recipe", "extensions and research knobs", "run control")  # train --help


def add_arguments(parser) -> None:
    method, stage0, extra, run = (parser.add_argument_group(title) for title in GROUPS)
    method.add_argument("--stage", type=int, required=True, choices=[0, 1, 2],
                        help="0: VLM pretraining; 1: dynamics from videos; 2: actions from labeled demos")
    method.add_argument("--variant", default="motovla-rh", help="stages 1, 2: " + variant_help())
    method.add_argument("--preset", default=None,
                        help="tiny / smoke / classroom / long / frozen (default: the current preset)")
    method.add_argument("--steps", type=int, default=None, help="optimiser steps (default: the preset's)")
    method.add_argument("--batch", type=int, default=None, help="images per batch (default: the preset's)")
    method.add_argument("--lr", type=float, default=None, help="peak learning rate (default: the preset's)")
    method.add_argument("--seed", type=int, default=0, help="training seed")
    method.add_argument("--labeled-fraction", type=float, default=1.0,
                        help="stage 2: share of each task's labeled training episodes (data-efficiency runs)")

    stage0.add_argument("--aux-weight", type=float, default=None,
                        help="weight of the per-patch segmentation loss (0 = off; default: the preset's)")
    stage0.add_argument("--ref-weight", type=float, default=None,
                        help="weight of the referring loss (image tokens point at the named object; "
                             "0 = off; default: the preset's)")
    stage0.add_argument("--pack", action="store_true",
                        help="packed rows (image tokens see no prompt in training; needs --aux-weight 0 --ref-weight 0)")
    stage0.add_argument("--loc-init", action=argparse.BooleanOptionalAction, default=None,
                        help="smooth initial embeddings of the location tokens (default: the preset's)")
    stage0.add_argument("--loc-sigma", type=float, default=None,
                        help="soft location targets, std in bins (0 = one-hot; default: the preset's)")
    stage0.add_argument("--schedule", default=None, choices=["cosine", "wsd"],
                        help="learning rate after warm-up: cosine to 10 %% (the preset's) or wsd, constant then a "
                             "linear decay over the last 20 %% (an alternative; train/stage0.py: lr_at)")
    stage0.add_argument("--ground", type=float, default=None, metavar="SHARE",
                        help="share of the questions that ask which object and target an instruction names "
                             "(ground <instruction>, train/paraphrase.py; default: the preset's, 0)")
    stage0.add_argument("--init", default=None, metavar="STAGE0_PT",
                        help="continue this stage-0 checkpoint (e.g. data/stage0_classroom.pt) for --steps more "
                             "steps instead of training a fresh VLM")
    stage0.add_argument("--eval-split", default="heldout", choices=["heldout", "val"],
                        help="scenes of the report printed after training (val: choosing settings)")

    extra.add_argument("--freeze-vlm", action=argparse.BooleanOptionalAction, default=None,
                       help="stages 1, 2: keep the whole VLM as it starts, train only the Predictor "
                            "(default: the preset's; stage 1 freezes it, --no-freeze-vlm is the paper's stage 1)")
    extra.add_argument("--freeze-vision", action=argparse.BooleanOptionalAction, default=None,
                       help="stage 2: keep the vision encoder fixed (default: the preset's; the paper trains it)")
    extra.add_argument("--cache-copies", type=int, default=None, metavar="K",
                       help="stage 1, or stage 2 with --freeze-vlm: compute the frozen VLM's KV cache of every "
                            "training frame once, under K augmentation draws (train/prefix_cache.py; much faster; "
                            "default: the preset's, 0: every step)")
    extra.add_argument("--precision", default=None, choices=list(PRECISIONS),
                       help="stages 1, 2: the training pass in float32, or bf16 mixed precision (autocast; weights "
                            "and optimiser stay float32; train/loop.py: autocast; default: the preset's)")
    extra.add_argument("--decay", default=None, choices=list(DECAYS),
                       help="stages 1, 2: learning rate after warm-up, constant (the paper's; default) or cosine to 10 %%")
    extra.add_argument("--shift", type=int, default=None, metavar="PX",
                       help="stage 2: largest random image shift of the augmentation, pixels (default: the preset's)")
    extra.add_argument("--weights", default=None,
                       help="stage 1: mixture weights of the variant's video datasets, e.g. 1,1 (robot, human); "
                            "stage 2: start from the stage-1 run of those weights")
    extra.add_argument("--human-pace", type=float, default=None, metavar="X",
                       help="stage 1: read the human videos at X frames per step (1.5: the hand at the gripper's "
                            "pace; an extension, datasets/stage1.py); stage 2: start from that stage-1 run")
    extra.add_argument("--onset-share", type=float, default=None, metavar="S",
                       help="stage 1: draw this share of each batch at motion onset, where only the words tell what "
                            "comes next (an extension, datasets/stage1.py); stage 2: start from that stage-1 run")
    extra.add_argument("--stage1-boxes", action=argparse.BooleanOptionalAction, default=None,
                       help="stage 1: the instruction's box centres beside every point (the simulator's; an "
                            "extension, datasets/stage1.py); stage 2 (with --boxes): start from that stage-1 run "
                            "(default: the preset's, on at transfer; --no-stage1-boxes turns it off)")
    extra.add_argument("--boxes", action=argparse.BooleanOptionalAction, default=None,
                       help="stage 2: stage 0's box centres of the task's objects join the state "
                            "(train/grounding.py; an extension, not the paper; default: the preset's, on at frozen)")
    extra.add_argument("--box-labels", default=None, choices=["simulator", "detector"],
                       help="stage 2 with --boxes: the training frames' centres from the simulator (default) or "
                            "from the detector's answers")
    extra.add_argument("--head", default=None, choices=["linear", "mlp"],
                       help="stage 2: action decoder, linear (pi0; default) or an MLP that also reads the state "
                            "(model/predictor.py; an extension, not the paper)")

    run.add_argument("--resume", action="store_true", help="stages 1, 2: continue the run's checkpoint exactly")
    run.add_argument("--force", action="store_const", const=True, default=None,
                     help="stages 1, 2: replace the run's checkpoint even if this run ends with a worse validation "
                          "loss (a diverged run never replaces it; train/never_worse.py)")
    run.add_argument("--device", default=None, help="cpu (default), cuda, auto")
    run.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's)")
    run.add_argument("--procs", type=int, default=1, metavar="N",
                     help="stages 1, 2: N processes of one thread each, each computing 1/N of every batch "
                          "(data-parallel, train/parallel.py; 2 on a 2-core CPU: about 1.3-1.5x one process)")
    run.add_argument("--no-progress", action="store_true", help="no progress bars")


def check_args(args) -> None:
    """Every setting before any work (so a bad one never replaces a good checkpoint)."""
    if args.stage not in STAGES:
        raise BadInput(f"--stage {args.stage} is not implemented in this version (only: {sorted(STAGES)})")
    args.preset = check_preset(args.preset or current_preset())
    if args.steps is not None:
        check_int("--steps", args.steps, 1, MAX_STEPS)
    if args.batch is not None:
        check_int("--batch", args.batch, 1, MAX_BATCH)
    if args.lr is not None:
        check_float("--lr", args.lr, 0, 1)
    check_int("--seed", args.seed, 0, 2**32 - 1)
    if args.stage in (1, 2):
        _check_stage12(args)
    elif args.decay is not None:
        raise BadInput("--decay applies to stages 1 and 2 (stage 0 has --schedule)")
    elif any(getattr(args, f) is not None for f in STAGE12_ONLY):
        raise BadInput("--freeze-vlm / --freeze-vision / --shift / --boxes / --box-labels / --head / --cache-copies "
                       "/ --human-pace / --onset-share / --stage1-boxes / --precision / --force apply to stages 1, 2 only")
    for name, value, hi in (("--aux-weight", args.aux_weight, MAX_AUX_WEIGHT), ("--loc-sigma", args.loc_sigma, MAX_LOC_SIGMA),
                            ("--ref-weight", args.ref_weight, MAX_AUX_WEIGHT), ("--ground", args.ground, 1.0)):
        if value is not None and not (math.isfinite(value) and 0 <= value <= hi):
            raise BadInput(f"{name} must be a finite number in [0, {hi:g}], got {value!r}")
    if args.init is not None and not Path(args.init).is_file():
        raise BadInput(f"--init: stage-0 checkpoint {args.init} not found")
    from .stage0_data import stage0_settings

    st = stage0_settings(args.preset)
    if args.pack and (st["aux_weight"] if args.aux_weight is None else args.aux_weight) > 0:
        raise BadInput("--pack needs --aux-weight 0 (packed batches carry no segmentation labels)")
    if args.pack and (st["ref_weight"] if args.ref_weight is None else args.ref_weight) > 0:
        raise BadInput("--pack needs --ref-weight 0 (packed batches carry no segmentation labels)")
    if args.threads is not None:
        check_int("--threads", args.threads, 1, MAX_THREADS)
    check_int("--procs", args.procs, 1, MAX_PROCS)
    if args.procs > 1 and args.stage == 0:
        raise BadInput("--procs applies to stages 1 and 2")
    if args.procs > 1 and args.threads not in (None, 1):
        raise BadInput("--procs runs one thread per process: leave --threads out")
    if args.procs > 1 and (args.batch or _batch_default(args)) % args.procs:
        raise BadInput(f"--procs {args.procs}: the batch ({args.batch or _batch_default(args)}) must be a multiple of it")
    check_writable_dir(outputs_root() / "checkpoints" / args.preset, "checkpoint folder")
    if args.device not in (None, "", "cpu"):
        get_device(args.device)  # a device that does not exist is refused here, not mid-run


def _check_stage12(args) -> None:
    from .variants import get_variant

    var = get_variant(args.variant)
    if args.stage == 1 and not var.has_stage1:
        raise BadInput(f"variant {args.variant!r} has no stage 1 (pi0 (B) trains stage 2 only)")
    if args.weights is not None:
        try:
            w = [float(x) for x in str(args.weights).split(",")]
        except ValueError:
            raise BadInput(f"--weights must be numbers separated by commas, got {args.weights!r}") from None
        if len(w) != len(var.stage1) or not all(0 <= x <= MAX_WEIGHT for x in w) or sum(w) <= 0:
            raise BadInput(f"--weights needs {len(var.stage1)} numbers in 0..{MAX_WEIGHT:g} with a positive sum "
                           f"(one per dataset of {args.variant}: {', '.join(var.stage1)}), got {args.weights!r}")
        args.weights = w
    if args.human_pace is not None:
        if not (math.isfinite(args.human_pace) and 0.1 <= args.human_pace <= 8):
            raise BadInput(f"--human-pace must be a number in [0.1, 8], got {args.human_pace!r}")
        if "human" not in var.stage1:
            raise BadInput(f"--human-pace: variant {args.variant!r} trains on no human videos")
    if args.onset_share is not None:
        if not (math.isfinite(args.onset_share) and 0 <= args.onset_share <= 1):
            raise BadInput(f"--onset-share must be a number in [0, 1], got {args.onset_share!r}")
        if not var.stage1:
            raise BadInput(f"--onset-share: variant {args.variant!r} has no stage 1")
    if args.stage1_boxes:
        if not var.stage1:
            raise BadInput(f"--stage1-boxes: variant {args.variant!r} has no stage 1")
        if var.cotrain:
            raise BadInput("--stage1-boxes: co-training's point loss on the videos does not read box centres")
    if not (math.isfinite(args.labeled_fraction) and 0 < args.labeled_fraction <= 1):
        raise BadInput(f"--labeled-fraction must be in (0, 1], got {args.labeled_fraction!r}")
    if args.shift is not None:
        check_int("--shift", args.shift, 0, MAX_SHIFT)
    for flag, stage in (("freeze_vision", 2), ("shift", 2), ("boxes", 2), ("head", 2), ("box_labels", 2)):
        if getattr(args, flag) is not None and args.stage != stage:
            raise BadInput(f"--{flag.replace('_', '-')} applies to stage {stage} only")
    preset = _preset_settings(args)                                   # what a flag left out means
    if args.box_labels is not None and not (preset.boxes if args.boxes is None else args.boxes):
        raise BadInput("--box-labels needs --boxes")
    if args.stage1_boxes and args.stage == 2 and not (preset.boxes if args.boxes is None else args.boxes):
        raise BadInput("--stage1-boxes in stage 2 needs --boxes (the state stage 1 read the centres in)")
    if args.cache_copies is not None:
        check_int("--cache-copies", args.cache_copies, 0, MAX_CACHE_COPIES)
        frozen = preset.freeze_vlm if args.freeze_vlm is None else args.freeze_vlm
        if args.cache_copies and not frozen:
            raise BadInput("--cache-copies needs --freeze-vlm (a VLM that trains changes its KV cache every step)")
    given = [f for f in STAGE0_ONLY if getattr(args, f) not in (None, False)]
    if given:
        raise BadInput(f"--{given[0].replace('_', '-')} applies to stage 0 only")


def _batch_default(args) -> int:
    """The batch a stage-1 or stage-2 run of ``args`` uses when --batch is left out (the preset's)."""
    return _preset_settings(args).loop.batch


def _preset_settings(args):
    """The preset's Stage1Settings or Stage2Settings of the run ``args`` asks for (no flag applied)."""
    if args.stage == 1:
        from .stage1 import stage1_settings

        return stage1_settings(args.preset, args.variant)
    from .stage2 import stage2_settings

    return stage2_settings(args.preset)


def main(args) -> int:
    check_args(args)
    if args.procs > 1 and "WORLD_SIZE" not in os.environ:            # start the N processes; each runs main
        from .parallel import launch

        return launch(main, args, args.procs)
    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    return STAGES[args.stage](args)
