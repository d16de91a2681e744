"""Many rollouts: every task x episode, in worker processes, summarised and written.

    summary = evaluate(PolicySpec("expert"), ["red_cube_on_plate"], episodes=24, out_dir="outputs/evaluate/expert")
    summary["tasks"]["red_cube_on_plate"]["success"], summary["means"]["in_domain"]

Every setting is checked before any rollout (``prepare``): the tasks, the
number of episodes, the seeds (``seeds.py``; also against the policy's
``used_seeds``), and the policy itself is built once in this process, so a bad
checkpoint is refused up front. ``workers`` > 1 runs a ``multiprocessing`` pool
with the "spawn" context (safer for MuJoCo's GL contexts and for torch); each
worker builds its own policy from the picklable ``PolicySpec`` once and uses one
thread (torch, OpenMP, Mesa's software renderer). Results come back in job order, so they are the same for any
number of workers. The first ``record_videos`` episodes of each task are
recorded and written by the worker that ran them (``files.py``).
"""
from __future__ import annotations

import os
import sys
import time
from dataclasses import dataclass
from datetime import datetime, timezone
from multiprocessing import get_context

from ..sim import TASKS
from ..sim.world import DEFAULT_IMAGE_SIZE
from ..utils import BadInput, check_int, check_writable_dir, git_revision, recorded_path
from . import files
from .policy import Policy, PolicySpec
from .report import summarise
from .rollout import MAX_STEPS, rollout_episode
from .seeds import MAX_EPISODES, check_eval_seeds, task_seeds

MAX_WORKERS = 64  # worker processes at most
MAX_STEP_LIMIT = 1000  # the largest step limit a caller may set


@dataclass
class EvalPlan:
    """Everything checked and ready to run."""

    spec: object  # the PolicySpec workers build from (or a Policy instance: one worker only)
    policy: Policy  # the policy built once here (it validated the spec; used in-process when workers == 1)
    split: str  # "eval" or "val"
    seeds: dict  # task -> list of seeds
    max_steps: dict  # task -> step limit
    image_size: tuple  # (H, W) of the observations


def _check_tasks(tasks) -> list[str]:
    tasks = [tasks] if isinstance(tasks, str) else list(tasks)
    unknown = [t for t in tasks if t not in TASKS]
    if not tasks or unknown or len(set(tasks)) != len(tasks):
        raise BadInput(f"--tasks must be distinct names among {', '.join(TASKS)}, got {','.join(map(str, tasks))!r}")
    return tasks


def prepare(spec, tasks, episodes: int, split: str = "eval", seed_start: int | None = None,
            max_steps: int | None = None, image_size=DEFAULT_IMAGE_SIZE) -> EvalPlan:
    """Check every setting and build the policy once; BadInput before any work."""
    tasks = _check_tasks(tasks)
    episodes = check_int("--episodes", episodes, 1, MAX_EPISODES)
    if seed_start is not None:
        seed_start = check_int("--seed-start", seed_start, 0, 10**9)
    seeds = {t: task_seeds(t, episodes, split, seed_start) for t in tasks}
    check_eval_seeds([s for v in seeds.values() for s in v], split)
    if not isinstance(spec, PolicySpec) and not all(callable(getattr(spec, m, None)) for m in ("reset", "act")):
        raise BadInput(f"evaluate needs a PolicySpec or a Policy, got {type(spec).__name__}")
    policy = spec.build() if isinstance(spec, PolicySpec) else spec
    check_eval_seeds([s for v in seeds.values() for s in v], split, getattr(policy, "used_seeds", None))
    limits = {t: MAX_STEPS[t] if max_steps is None else check_int("max_steps", max_steps, 1, MAX_STEP_LIMIT)
              for t in tasks}
    return EvalPlan(spec, policy, split, seeds, limits, tuple(image_size))


# ------------------------------------------------------------------ one job, in a worker or here
_WORKER: dict = {}  # the worker process's policy (or the error building it)


def _init_worker(spec) -> None:
    os.environ.setdefault("OMP_NUM_THREADS", "1")  # one thread per worker: the workers are the parallelism
    os.environ.setdefault("LP_NUM_THREADS", "1")  # Mesa's llvmpipe (software EGL) too; read when the GL context opens
    try:
        _WORKER["policy"] = spec.build()
    except Exception as exc:  # noqa: BLE001 -- reported by the first job (a failing initializer would respawn forever)
        _WORKER["error"] = exc
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(1)


def _job(policy, job) -> tuple[dict, dict]:
    task, seed, max_steps, record, image_size, out_dir, model = job
    res = rollout_episode(policy, task, seed, max_steps, record=record, image_size=image_size)
    return res.outcome(), files.save_recording(res, out_dir, model) if record else {}


def _run_job(job) -> tuple[dict, dict]:
    if "error" in _WORKER:
        raise _WORKER["error"]
    return _job(_WORKER["policy"], job)


def _jobs(plan: EvalPlan, record_videos: int, out_dir, model: str) -> list[tuple]:
    return [(t, s, plan.max_steps[t], out_dir is not None and k < record_videos, plan.image_size,
             None if out_dir is None else str(out_dir), model)
            for t, seeds in plan.seeds.items() for k, s in enumerate(seeds)]


def _results(plan: EvalPlan, jobs: list, workers: int, bar):
    if workers == 1:
        for job in jobs:
            yield _job(plan.policy, job)
            bar.update()
        return
    pool = get_context("spawn").Pool(min(workers, len(jobs)), initializer=_init_worker, initargs=(plan.spec,))
    try:
        for out in pool.imap(_run_job, jobs):
            yield out
            bar.update()
        pool.close()
    finally:
        pool.terminate()
        pool.join()


# ------------------------------------------------------------------ the whole run
def run_plan(plan: EvalPlan, workers: int = 2, record_videos: int = 2, out_dir=None, progress: bool = True) -> dict:
    """Run a prepared plan; the summary (plus ``episodes``, every episode's row)."""
    from tqdm import tqdm

    workers = check_int("--workers", workers, 1, MAX_WORKERS)
    record_videos = check_int("--videos", record_videos, 0, MAX_EPISODES)
    if workers > 1 and not isinstance(plan.spec, PolicySpec):
        raise BadInput("workers > 1 needs a PolicySpec (each worker builds its own policy); use workers=1")
    if out_dir is not None:
        check_writable_dir(out_dir, "--out")
    model = getattr(plan.policy, "name", type(plan.policy).__name__)
    jobs = _jobs(plan, record_videos, out_dir, model)
    t0, rows, recorded = time.perf_counter(), [], {}
    with tqdm(total=len(jobs), desc=f"evaluate {model}", unit="ep", disable=not progress) as bar:
        for (row, written), job in zip(_results(plan, jobs, workers, bar), jobs):
            rows.append(row)
            if written:
                recorded.setdefault(job[0], []).append(written)
    seconds = time.perf_counter() - t0
    spec = plan.spec.to_dict() if isinstance(plan.spec, PolicySpec) else {"kind": "instance",
                                                                          "class": type(plan.spec).__name__}
    if spec.get("path"):
        spec["path"] = recorded_path(spec["path"])                    # relative to the home: the same on every machine
    summary = {"policy": {"name": model, **spec}, "split": plan.split, "seeds": plan.seeds,
               "max_steps": plan.max_steps, "image_size": list(plan.image_size), "workers": workers,
               "git_revision": git_revision(), "date": datetime.now(timezone.utc).isoformat(timespec="seconds"),
               **summarise(rows), "seconds": seconds, "episodes_per_second": len(rows) / seconds,
               "recorded": recorded}
    if any(f["video"].endswith(".mp4") for v in recorded.values() for f in v):
        summary["video_note"] = "WebM (VP8) writing failed with this OpenCV; the videos are MP4 (mp4v)"
    if out_dir is not None:
        files.write_tables(out_dir, rows, summary, model)
    return {**summary, "episodes": rows, "out_dir": None if out_dir is None else recorded_path(out_dir)}


def evaluate(spec, tasks, episodes: int, workers: int = 2, split: str = "eval", seed_start: int | None = None,
             record_videos: int = 2, out_dir=None, progress: bool = True, max_steps: int | None = None,
             image_size=DEFAULT_IMAGE_SIZE) -> dict:
    """Roll ``spec`` out on ``episodes`` seeds of every task; summary dict (see the module docstring).

    ``max_steps`` overrides the per-task step limits (``rollout.MAX_STEPS``), for quick checks."""
    plan = prepare(spec, tasks, episodes, split, seed_start, max_steps, image_size)
    return run_plan(plan, workers, record_videos, out_dir, progress)
