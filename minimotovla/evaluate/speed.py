"""How fast closed-loop evaluation runs: episodes per second of a policy, for the bench.

    r = rollout_speed("outputs/checkpoints/classroom/pi0/seed0_boxes/stage2.pt", episodes=24, workers=2, worlds=8)
    r["episodes_per_s"], r["steps_per_s"]

The policy is built once first (as ``evaluate`` does, so a bad checkpoint fails before any timing);
the timed part is ``runner.run_plan``: the worker processes' start-up (each loads the policy), every
rollout, and nothing written. ``episodes`` is per task, as ``evaluate --episodes``.
"""
from __future__ import annotations

from ..sim import TASKS
from .policy import PolicySpec
from .runner import DEFAULT_WORLDS, prepare, run_plan


def rollout_speed(policy_path_or_spec, episodes: int, workers: int = 2, worlds: int = DEFAULT_WORLDS,
                  tasks=None, split: str = "eval", max_steps: int | None = None) -> dict:
    """Time ``episodes`` rollouts of every task (default: all of them) with ``workers`` processes of
    ``worlds`` worlds each. Returns episodes, control steps, seconds, episodes_per_s, steps_per_s,
    the success rate and the settings."""
    spec = policy_path_or_spec
    if not isinstance(spec, PolicySpec):
        spec = PolicySpec.parse(str(spec))
    tasks = list(TASKS) if tasks is None else list(tasks)
    plan = prepare(spec, tasks, episodes, split, max_steps=max_steps)
    r = run_plan(plan, workers, record_videos=0, out_dir=None, progress=False, worlds=worlds)
    steps = sum(e["steps"] for e in r["episodes"])
    n = len(r["episodes"])
    return {"policy": r["policy"]["name"], "tasks": tasks, "episodes": n, "steps": steps, "seconds": r["seconds"],
            "episodes_per_s": n / r["seconds"], "steps_per_s": steps / r["seconds"],
            "success": sum(e["success"] for e in r["episodes"]) / n, "workers": workers, "worlds": worlds}
