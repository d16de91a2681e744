"""``python -m minimotovla data-report``: how much training data the datasets really give.

    python -m minimotovla data-report [--preset P] [--n-queries K] [--min-valid 0.25]

Generates and lifts what is missing (cached, like ``lift``), then prints one JSON object:

- ``stage1``: per dataset, the kept (lifted) episodes, the stage-1 samples (train / val,
  ``datasets/stage1.py``) and the fraction of valid point-steps inside their targets
  (mask-True entries of the (c, n) masks);
- ``valid_fraction_in_targets``: the same fraction for the robot videos (labeled +
  unlabeled) and the human videos;
- ``stage2``: episodes and samples of the labeled demos (``datasets/stage2.py``);
- ``human_points_on_hand``: the share of lifted human points whose query pixel shows the
  palm or a finger (the simulator's ``seg_body``, scoring only), not the wrist or forearm.
"""
from __future__ import annotations

import json
import time

import numpy as np

from .datasets.episode import load_episode
from .datasets.stage1 import Stage1Config, blocks, load_stage1
from .datasets.stage2 import Stage2Config, load_stage2
from .lifting.config import MAX_QUERIES, LiftConfig, preset_config
from .presets import check_preset, current_preset
from .utils import check_float, check_int

ROBOT, HUMAN = ("labeled", "unlabeled"), ("human",)


def target_valid_counts(ds) -> tuple[int, int]:
    """(valid point-steps, all point-steps) inside the targets of every sample of ``ds``."""
    valid, total, c = 0, 0, ds.cfg.c
    for e, pc in enumerate(ds.clouds):
        rows = ds.index[ds.index[:, 0] == e]
        if not len(rows):
            continue
        qf, n = blocks(pc)
        v = pc.valid.reshape(pc.T, len(qf), n)                    # (T, k, n)
        f, b = rows[:, 1], rows[:, 2]                              # (S,), (S,)
        future = f[:, None] + 1 + np.arange(c)                     # (S, c) target frames
        mask = v[f, b][:, None, :] & v[future, b[:, None]]         # (S, c, n)
        valid, total = valid + int(mask.sum()), total + mask.size
    return valid, total


def hand_share(ds) -> float | None:
    """Share of the points whose query pixel shows the palm or a finger (seg_body of the episode)."""
    from .sim.hand import ARM_PARTS

    on_hand, total = 0, 0
    for pc, path in zip(ds.clouds, ds.episode_paths):
        ep = load_episode(path)
        hand = [i for i, name in enumerate(ep.body_names)
                if name.startswith("hand") and not any(name.endswith(part) for part in ARM_PARTS)]
        qf = pc.point_query_frames()                               # (n,)
        u, v = np.rint(pc.tracks_2d[qf, np.arange(pc.n)]).astype(int).T  # query pixels, (n,) each
        on_hand += int(np.isin(ep.seg_body[qf, v, u], hand).sum())
        total += pc.n
    return on_hand / total if total else None


def data_report(preset: str, lift_cfg: LiftConfig, s1: Stage1Config, s2: Stage2Config) -> dict:
    """The report (module docstring); lifts what is missing."""
    from .lifting.cli import DATASETS, ensure_lifted
    from .sim.generate import ensure_datasets

    root = ensure_datasets(preset=preset)
    out = {"preset": preset, "lift_variant": lift_cfg.variant(), "stage1_config": s1.__dict__, "stage1": {}}
    counts, sets = {}, {}
    for name in DATASETS:
        ds = load_stage1(ensure_lifted(preset, name, lift_cfg), root / name, s1, name)
        sets[name] = ds
        counts[name] = target_valid_counts(ds)
        train, val = len(ds.split_index("train")), len(ds.split_index("val"))
        out["stage1"][name] = {"episodes": len(ds.clouds), "val_episodes": int(ds.val_episode.sum()),
                               "samples": len(ds.index), "train": train, "val": val,
                               "valid_fraction_in_targets": round(counts[name][0] / max(counts[name][1], 1), 4)}
    out["valid_fraction_in_targets"] = {
        group: round(sum(counts[d][0] for d in names) / max(sum(counts[d][1] for d in names), 1), 4)
        for group, names in (("robot", ROBOT), ("human", HUMAN))}
    ds2 = load_stage2(root / "labeled", s2)
    out["stage2"] = {"episodes": len(ds2.paths), "val_episodes": int(ds2.val_episode.sum()), "samples": len(ds2.index),
                     "train": len(ds2.split_index("train")), "val": len(ds2.split_index("val"))}
    share = hand_share(sets["human"])
    out["human_points_on_hand"] = None if share is None else round(share, 4)
    return out


# ------------------------------------------------------------------ CLI
def add_arguments(parser) -> None:
    parser.add_argument("--preset", default=None, help="tiny | smoke | classroom | long (default: the current preset)")
    parser.add_argument("--n-queries", type=int, default=None,
                        help=f"query frames per lifted episode, 1..{MAX_QUERIES} (default: the preset's, "
                             "lifting/config.py: PRESET_QUERIES)")
    parser.add_argument("--min-valid", type=float, default=Stage1Config.min_valid,
                        help="skip stage-1 samples whose current cloud has fewer valid points than this fraction")
    parser.add_argument("--val-fraction", type=float, default=Stage1Config.val_fraction,
                        help="share of each task's episodes held out for validation")


def check_args(args) -> tuple[str, LiftConfig, Stage1Config, Stage2Config]:
    """Every setting before any work."""
    preset = check_preset(args.preset or current_preset())
    lift = preset_config(preset) if args.n_queries is None else \
        preset_config(preset, n_queries=check_int("--n-queries", args.n_queries, 1, MAX_QUERIES))
    check_float("--min-valid", args.min_valid, -1e-12, 1.0)
    check_float("--val-fraction", args.val_fraction, -1e-12, 0.9)
    s1 = Stage1Config(min_valid=float(args.min_valid), val_fraction=float(args.val_fraction)).validate()
    return preset, lift.validate(), s1, Stage2Config(val_fraction=float(args.val_fraction)).validate()


def main(args) -> int:
    preset, lift, s1, s2 = check_args(args)
    t0 = time.perf_counter()
    report = data_report(preset, lift, s1, s2)
    report["seconds"] = round(time.perf_counter() - t0, 1)
    print(json.dumps(report, indent=1))
    return 0
