"""``python -m minimotovla train --stage N``: the command line of the training stages.

Stage 0 (this version): pretrain the tiny VLM on toy vision-language tasks
over rendered scenes (``train/stage0.py``), the stand-in for PaliGemma's
web pretraining: the answers' cross-entropy plus a per-patch segmentation loss
(``--aux-weight``), with two options for the location tokens (``--loc-init``,
``--loc-sigma``). Stages 1 (dynamics) and 2 (actions) are added by later issues
as further entries of ``STAGES``. Checkpoints: ``train/checkpoint.py``.
"""
from __future__ import annotations

import argparse
import math

import numpy as np

from ..presets import check_preset, current_preset
from ..utils import BadInput, check_float, check_int, check_writable_dir, get_device, outputs_root

MAX_STEPS = 1_000_000  # optimiser steps (the classroom preset uses a few thousand)
MAX_BATCH = 512        # images per batch (the classroom stage 0 uses 8, each with 8 questions)
MAX_THREADS = 256
MAX_AUX_WEIGHT = 100.0  # weight of the segmentation loss beside the answers' (the presets use 1)
MAX_LOC_SIGMA = 64.0    # std of the soft location targets, in bins (there are 64 bins)


def _main_stage0(args) -> int:
    from .stage0 import train_stage0

    out = train_stage0(args.preset, args.steps, args.batch, args.lr, args.seed, args.device,
                       progress=not args.no_progress, aux_weight=args.aux_weight, pack=True if args.pack else None,
                       loc_init=args.loc_init, loc_sigma=args.loc_sigma)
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
    print(f"checkpoint: {out['path']}  (full held-out table: python -m minimotovla vlm-report {out['path']})")
    return 0


STAGES = {0: _main_stage0}  # later issues add 1 (dynamics) and 2 (actions)


def add_arguments(parser) -> None:
    parser.add_argument("--stage", type=int, required=True, choices=[0, 1, 2], help="which stage to train")
    parser.add_argument("--preset", default=None, help="tiny / smoke / classroom (default: the current preset)")
    parser.add_argument("--steps", type=int, default=None, help="optimiser steps (default: the preset's)")
    parser.add_argument("--batch", type=int, default=None, help="images per batch (default: the preset's)")
    parser.add_argument("--lr", type=float, default=None, help="peak learning rate (default: the preset's)")
    parser.add_argument("--seed", type=int, default=0, help="training seed")
    parser.add_argument("--aux-weight", type=float, default=None,
                        help="stage 0: weight of the per-patch segmentation loss (0 = off; default: the preset's)")
    parser.add_argument("--pack", action="store_true",
                        help="stage 0: packed rows (image tokens see no prompt in training; needs --aux-weight 0)")
    parser.add_argument("--loc-init", action=argparse.BooleanOptionalAction, default=None,
                        help="stage 0: smooth initial embeddings of the location tokens (default: the preset's)")
    parser.add_argument("--loc-sigma", type=float, default=None,
                        help="stage 0: soft location targets, std in bins (0 = one-hot; default: the preset's)")
    parser.add_argument("--device", default=None, help="cpu (default), cuda, auto")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")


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
    for name, value, hi in (("--aux-weight", args.aux_weight, MAX_AUX_WEIGHT), ("--loc-sigma", args.loc_sigma, MAX_LOC_SIGMA)):
        if value is not None and not (math.isfinite(value) and 0 <= value <= hi):
            raise BadInput(f"{name} must be a finite number in [0, {hi:g}], got {value!r}")
    from .stage0_data import stage0_settings

    if args.pack and (stage0_settings(args.preset)["aux_weight"] if args.aux_weight is None else args.aux_weight) > 0:
        raise BadInput("--pack needs --aux-weight 0 (packed batches carry no segmentation labels)")
    if args.threads is not None:
        check_int("--threads", args.threads, 1, MAX_THREADS)
    check_writable_dir(outputs_root() / "checkpoints" / args.preset, "checkpoint folder")
    if args.device not in (None, "", "cpu"):
        get_device(args.device)  # a device that does not exist is refused here, not mid-run


def main(args) -> int:
    check_args(args)
    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    return STAGES[args.stage](args)
