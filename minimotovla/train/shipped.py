"""Trained policies shipped with the repository (``data/policy_transfer_<variant>.pt``).

The transfer experiment's primary rows, training seed 0 (``docs/experiments.md``): pi0 (B), MotoVLA (R)
and MotoVLA (R + H), each a stage-2 run of the ``transfer`` preset with the boxes of its stage-0 detector
in the state. So a student sees a trained robot act without first spending the CPU-minutes a run costs:
``python -m minimotovla evaluate data/policy_transfer_motovla-rh.pt --episodes 4 --videos 1``.

A shipped file is the run's checkpoint, trimmed to what a policy needs:

- the weights policies use (``best``, :func:`runs.run_weights`), once; the optimizer's state is dropped;
- the detector, the stage-0 VLM that finds the boxes, stored once with the policy's own VLM where the two
  are the same tensors (the VLM is frozen at this preset, so they are): ``torch.save`` writes a shared
  tensor once, and loading gives two equal state dicts;
- ``shipped``: where it came from (the run's path relative to the project's home, its step, revision) and
  a **check**: the outcome of a handful of validation episodes, rolled out with the packed file itself.
  ``tests/test_shipped_policies.py`` rolls them out again and compares.

It stays an ordinary stage-2 checkpoint: ``load_policy``, ``evaluate`` and the notebooks read it like
one they trained. :func:`load_shipped` adds the checks a shipped file owes its reader: the preset it
was trained for and the stage-0 backbone it was trained from (``data/stage0_transfer.pt``, by hash).
"""
from __future__ import annotations

import argparse
from pathlib import Path

import torch

from ..utils import BadInput, atomic_path, check_int, git_revision, recorded_path, repo_root

PRESET = "transfer"  # the preset the shipped policies were trained at
VARIANTS = ("pi0", "motovla-r", "motovla-rh")  # the primary rows (train/variants.py names)
SEED = 0  # their training seed
CHECK_TASKS = ("red_cube_on_plate", "blue_cube_on_towel", "knock_over_can")  # the recorded check's tasks
CHECK_EPISODES = 4  # validation episodes per check task
DROP = ("optimizer",)  # checkpoint fields a policy never reads


def shipped_policy_path(variant: str) -> Path:
    """``data/policy_transfer_<variant>.pt`` in the checkout (BadInput for a variant that is not shipped)."""
    if variant not in VARIANTS:
        raise BadInput(f"no shipped policy for {variant!r}; shipped: {', '.join(VARIANTS)}")
    root = repo_root()
    if root is None:
        raise BadInput("the shipped policies live in the repository's data/ folder; this is not a checkout")
    return root / "data" / f"policy_{PRESET}_{variant}.pt"


def source_path(variant: str, seed: int = SEED, root=None) -> Path:
    """Where ``python -m minimotovla experiment --preset transfer`` wrote the run that gets shipped."""
    from .stage2 import stage2_path, stage2_settings

    return stage2_path(PRESET, variant, seed, stage2_settings(PRESET, boxes=True), root)


def trimmed(ckpt: dict) -> dict:
    """``ckpt`` with the best weights as its only weights, no optimizer, the detector sharing the VLM's
    tensors where they are equal (so the file holds them once)."""
    from .runs import run_weights

    weights = run_weights(ckpt, "best")
    out = {k: v for k, v in ckpt.items() if k not in DROP}
    out.update(model=weights, best=None, best_step=ckpt.get("best_step", ckpt["step"]))
    if ckpt.get("detector") is not None:
        vlm = {k[len("vlm."):]: v for k, v in weights.items() if k.startswith("vlm.")}
        out["detector"] = {k: vlm[k] if k in vlm and torch.equal(vlm[k], v) else v
                           for k, v in ckpt["detector"].items()}
    return out


def check_episodes(path, tasks=CHECK_TASKS, episodes: int = CHECK_EPISODES, workers: int = 1) -> list[dict]:
    """Roll the policy in ``path`` out on ``episodes`` validation scenes of each task (no videos):
    one ``{task, seed, success, steps}`` per episode, in task and seed order."""
    from ..evaluate.policy import PolicySpec
    from ..evaluate.runner import evaluate

    s = evaluate(PolicySpec("checkpoint", str(path)), list(tasks), episodes, workers, "val", record_videos=0,
                 progress=False)
    return [{k: e[k] for k in ("task", "seed", "success", "steps")} for e in s["episodes"]]


def pack(src, out, tasks=CHECK_TASKS, episodes: int = CHECK_EPISODES, workers: int = 2) -> dict:
    """Write the trimmed ``src`` run to ``out`` with its recorded check; the ``shipped`` record.
    Nothing appears under ``out`` unless the whole file was written and checked."""
    from .runs import load_run

    src, out = Path(src), Path(out)
    if out.resolve() == src.resolve():
        raise BadInput(f"{out}: the shipped file would replace the run it is made from")
    ckpt = load_run(src, stage=2)
    if ckpt["settings"].get("preset") != PRESET or not ckpt["settings"].get("boxes"):
        raise BadInput(f"{src}: a shipped policy is a {PRESET}-preset run with boxes")
    packed = trimmed(ckpt)
    packed["shipped"] = {"source": recorded_path(src), "source_step": int(ckpt["step"]),
                         "source_revision": ckpt.get("git_revision"), "packed_revision": git_revision()}
    with atomic_path(out) as tmp:
        torch.save(packed, tmp)                         # the check rolls out the file itself
        packed["shipped"]["check"] = {"split": "val", "tasks": list(tasks), "episodes_per_task": episodes,
                                      "outcomes": check_episodes(tmp, tasks, episodes, workers)}
        torch.save(packed, tmp)
    return packed["shipped"]


def load_shipped(variant: str, **options):
    """The shipped policy of ``variant`` (``train.policy.load_policy`` options), refused (BadInput) when the
    file is not the variant's, not of the transfer preset, or trained from another stage-0 backbone than
    the one shipped beside it."""
    from .checkpoint import backbone_id, shipped_stage0_path
    from .policy import load_policy
    from .runs import load_run, other_backbone

    path = shipped_policy_path(variant)
    if not path.is_file():
        raise BadInput(f"{recorded_path(path)} is missing (data/README.md says how to regenerate it)")
    ckpt = load_run(path, stage=2, variant=variant)
    if ckpt["settings"].get("preset") != PRESET:
        raise BadInput(f"{recorded_path(path)} was trained at preset {ckpt['settings'].get('preset')!r}, "
                       f"not {PRESET!r}")
    backbone = shipped_stage0_path(PRESET)
    other = other_backbone(ckpt, backbone_id(backbone)) if backbone is not None and backbone.exists() else None
    if other:
        raise BadInput(f"{recorded_path(path)}: {other}")
    return load_policy(path, **options)


# ----------------------------------------------------------------------------- command line
def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--variant", choices=VARIANTS, required=True, help="which primary row to ship")
    p.add_argument("--seed", type=int, default=SEED, help="training seed of the run (default %(default)s)")
    p.add_argument("--out", default=None, help="the file to write (default data/policy_transfer_<variant>.pt)")
    p.add_argument("--force", action="store_true", help="replace an existing shipped file")
    p.add_argument("--workers", type=int, default=2, help="rollout workers of the recorded check")


def main(args) -> int:
    check_int("--workers", args.workers, 1, 64)
    out = Path(args.out) if args.out else shipped_policy_path(args.variant)
    if out.exists() and not args.force:
        raise BadInput(f"{out} exists; --force replaces it")
    src = source_path(args.variant, check_int("--seed", args.seed, 0, 2**31 - 1))
    if not src.is_file():
        raise BadInput(f"{recorded_path(src)} not found: train it first "
                       f"(python -m minimotovla experiment --preset {PRESET})")
    rec = pack(src, out, workers=args.workers)
    wins = sum(o["success"] for o in rec["check"]["outcomes"])
    print(f"wrote {recorded_path(out)} ({out.stat().st_size / 1e6:.1f} MB) from {rec['source']}, step "
          f"{rec['source_step']}; check: {wins}/{len(rec['check']['outcomes'])} validation episodes succeed")
    return 0
