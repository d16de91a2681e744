"""Scene seeds of closed-loop rollouts: two ranges of their own, never a training scene.

The project's seed ranges (CONTRIBUTING.md, "Seeds"):

=====================  ===========================  =====================================
range                  seeds                        used by
=====================  ===========================  =====================================
datasets               0 .. 999,999                 ``sim/generate.py: seed_for``
evaluation (``eval``)  1,000,000 .. 1,999,999       the numbers a report shows
validation (``val``)   2,000,000 .. 2,999,999       choosing settings (never ``eval``)
stage-0 scenes         3,000,000 .. 3,599,999       ``train/stage0_data.py``
=====================  ===========================  =====================================

Task ``i`` (its index in ``sim.TASKS``) uses ``start + TASK_STRIDE * i + k`` for its
``k``-th episode, so the tasks never share a seed. ``check_eval_seeds`` refuses
seeds outside their split's range, and seeds a checkpoint says it trained or
validated on (``Policy.used_seeds``).
"""
from __future__ import annotations

from ..sim import EVAL_SEED_START, TASKS
from ..utils import BadInput

VALIDATION_SEED_START = 2_000_000  # validation rollouts: from here up to VALIDATION_SEED_END
VALIDATION_SEED_END = 3_000_000  # exclusive; the stage-0 scenes start here
SPLITS = {"eval": (EVAL_SEED_START, VALIDATION_SEED_START), "val": (VALIDATION_SEED_START, VALIDATION_SEED_END)}
TASK_STRIDE = 10_000  # seeds per task: at most this many episodes of one task
MAX_EPISODES = TASK_STRIDE


def split_range(split: str) -> tuple[int, int]:
    """``(first, end)`` of a split's seeds (``end`` exclusive)."""
    if split not in SPLITS:
        raise BadInput(f"split must be one of {', '.join(SPLITS)}, got {split!r}")
    return SPLITS[split]


def task_seeds(task: str, episodes: int, split: str = "eval", start: int | None = None) -> list[int]:
    """Seeds of ``episodes`` episodes of ``task``: ``start + TASK_STRIDE * task index + k``."""
    if task not in TASKS:
        raise BadInput(f"unknown task {task!r}; known tasks: {', '.join(TASKS)}")
    if not 1 <= episodes <= MAX_EPISODES:
        raise BadInput(f"episodes must be in 1..{MAX_EPISODES:,}, got {episodes}")
    first = split_range(split)[0] if start is None else int(start)
    base = first + TASK_STRIDE * list(TASKS).index(task)
    return list(range(base, base + episodes))


def check_eval_seeds(seeds, split: str = "eval", used_seeds=None) -> list[int]:
    """Refuse (BadInput) seeds outside ``split``'s range or among ``used_seeds``; return them as ints."""
    lo, hi = split_range(split)
    seeds = [int(s) for s in seeds]
    outside = [s for s in seeds if not lo <= s < hi]
    if outside:
        what = "evaluation" if split == "eval" else "validation"
        clash = " (that is the validation range)" if split == "eval" and outside[0] >= VALIDATION_SEED_START else ""
        raise BadInput(f"{what} seeds must be in {lo:,}..{hi - 1:,}, got {outside[0]:,}{clash}"
                       f"{f' and {len(outside) - 1} more' if len(outside) > 1 else ''}; "
                       f"datasets use seeds below {EVAL_SEED_START:,} and stage 0 from {VALIDATION_SEED_END:,}")
    if used_seeds:
        overlap = sorted(set(seeds) & {int(s) for s in used_seeds})
        if overlap:
            raise BadInput(f"{len(overlap)} {split} seeds (first {overlap[0]:,}) are seeds the checkpoint trained or "
                           "validated on; pick another --seed-start")
    return seeds
