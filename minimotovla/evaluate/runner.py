"""Many rollouts: every task x episode, in worker processes, summarised and written.

    summary = evaluate(PolicySpec("expert"), ["red_cube_on_plate"], episodes=24, out_dir="outputs/evaluate/expert")
    summary["tasks"]["red_cube_on_plate"]["success"], summary["means"]["in_domain"]

Every setting is checked before any rollout (``prepare``): the tasks, the
number of episodes, the seeds (``seeds.py``; also against the policy's
``used_seeds``), and the policy itself is built once in this process, so a bad
checkpoint is refused up front. ``workers`` > 1 runs this process (with that
policy) and ``workers`` - 1 more, started with the "spawn" context (safer for
MuJoCo's GL contexts and for torch); each of those builds its own policy from
the picklable ``PolicySpec`` once. Every worker uses one thread (torch; the
spawned ones also OpenMP and Mesa's software renderer) and steps ``worlds`` worlds
side by side (``batched.py``: one policy call per decision for all of them),
taking the next job from a shared queue whenever one of its episodes ends.
An episode's outcome depends on its task and seed only, never on the worker,
the worlds beside it or their number; the rows come back in job order, so a
run gives the same rows for any ``workers`` and ``worlds``. The first
``record_videos`` episodes of each task are recorded and written by the
worker that ran them (``files.py``).

Ctrl-C (``interrupts.py``): the workers ignore it; this process stops its own
rollouts at the next decision, ends the workers, removes their temporary
files and raises ``interrupts.Interrupted``. No summary is written (a run is
all of its episodes: the same command run again starts over).
"""
from __future__ import annotations

import os
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from datetime import datetime, timezone
from multiprocessing import get_context
from pathlib import Path
from queue import Empty

from ..interrupts import Interrupted, ctrl_c_ignored, deferred_ctrl_c, remove_temporaries, stop_processes, worker_setup
from ..sim import TASKS
from ..sim.world import DEFAULT_IMAGE_SIZE
from ..utils import BadInput, check_int, check_writable_dir, git_revision, recorded_path
from . import files
from .batched import run_worlds
from .policy import Policy, PolicySpec
from .report import summarise
from .rollout import MAX_STEPS
from .seeds import MAX_EPISODES, check_eval_seeds, task_seeds

MAX_WORKERS = 64  # worker processes at most
MAX_WORLDS = 256  # worlds side by side in one worker at most
DEFAULT_WORLDS = 16  # worlds side by side per worker (8 and 16 measured, batched.py)
MAX_STEP_LIMIT = 1000  # the largest step limit a caller may set
AGAIN = "run the same command again to start over"  # the hint of an interrupted evaluation


@dataclass
class EvalPlan:
    """Everything checked and ready to run."""

    spec: object  # the PolicySpec workers build from (or a Policy instance: one worker only)
    policy: Policy  # the policy built once here (it validated the spec; used in-process when workers == 1)
    split: str  # "eval" or "val"
    seeds: dict  # task -> list of seeds
    max_steps: dict  # task -> step limit
    image_size: tuple  # (H, W) of the observations
    phrasing: str = "exact"  # the episodes' instructions: the task table's, or a paraphrase per episode from
                             # that split of train/paraphrase.py's templates ("train", "heldout")


def _check_tasks(tasks) -> list[str]:
    tasks = [tasks] if isinstance(tasks, str) else list(tasks)
    unknown = [t for t in tasks if t not in TASKS]
    if not tasks or unknown or len(set(tasks)) != len(tasks):
        raise BadInput(f"--tasks must be distinct names among {', '.join(TASKS)}, got {','.join(map(str, tasks))!r}")
    return tasks


PHRASINGS = ("exact", "train", "heldout")  # EvalPlan.phrasing


def prepare(spec, tasks, episodes: int, split: str = "eval", seed_start: int | None = None,
            max_steps: int | None = None, image_size=DEFAULT_IMAGE_SIZE, phrasing: str = "exact") -> EvalPlan:
    """Check every setting and build the policy once; BadInput before any work."""
    tasks = _check_tasks(tasks)
    if phrasing not in PHRASINGS:
        raise BadInput(f"--instructions must be one of {', '.join(PHRASINGS)}, got {phrasing!r}")
    episodes = check_int("--episodes", episodes, 1, MAX_EPISODES)
    if seed_start is not None:
        seed_start = check_int("--seed-start", seed_start, 0, 10**9)
    seeds = {t: task_seeds(t, episodes, split, seed_start) for t in tasks}
    check_eval_seeds([s for v in seeds.values() for s in v], split)
    if not isinstance(spec, PolicySpec) and not all(callable(getattr(spec, m, None)) for m in ("reset", "act")):
        raise BadInput(f"evaluate needs a PolicySpec or a Policy, got {type(spec).__name__}")
    policy = spec.build() if isinstance(spec, PolicySpec) else spec
    if callable(getattr(policy, "check_tasks", None)):       # a vocabulary without a task's words
        policy.check_tasks(tasks)
    check_eval_seeds([s for v in seeds.values() for s in v], split, getattr(policy, "used_seeds", None))
    limits = {t: MAX_STEPS[t] if max_steps is None else check_int("max_steps", max_steps, 1, MAX_STEP_LIMIT)
              for t in tasks}
    return EvalPlan(spec, policy, split, seeds, limits, tuple(image_size), phrasing)


def instruction_of(plan: EvalPlan, task: str, seed: int) -> str:
    """The instruction an episode is given: the task's own, or its paraphrase for the scene ``seed``."""
    from ..train.paraphrase import paraphrase

    return TASKS[task].instruction if plan.phrasing == "exact" else paraphrase(task, plan.phrasing, seed)


# ------------------------------------------------------------------ the jobs, in workers or here
def _jobs(plan: EvalPlan, record_videos: int, out_dir, model: str) -> list[tuple]:
    return [(t, s, plan.max_steps[t], out_dir is not None and k < record_videos, plan.image_size,
             None if out_dir is None else str(out_dir), model, instruction_of(plan, t, s))
            for t, seeds in plan.seeds.items() for k, s in enumerate(seeds)]


def _roll(policy, jobs, worlds: int, stop=None) -> Iterator[tuple[int, dict, dict]]:
    """(job index, outcome row, recorded files) per episode, as ``worlds`` worlds side by side finish them;
    ``jobs``: (index, job) pairs, read lazily. A recorded episode's files are written here. ``stop``: see
    ``batched.run_worlds``."""
    where: dict = {}                                   # index -> (record, out_dir, model) of the jobs begun

    def rollout_jobs():
        for i, job in jobs:
            where[i] = job[3], job[5], job[6]
            yield i, (*job[:5], job[7])

    for i, res in run_worlds(policy, rollout_jobs(), worlds, stop):
        record, out_dir, model = where.pop(i)
        yield i, res.outcome(), files.save_recording(res, out_dir, model) if record else {}


@contextmanager
def _one_thread():
    """Rollouts in this process use one torch thread, as a worker does (then the count is restored): the
    batches are small, and torch's extra threads only wait for each other on a shared machine."""
    torch = sys.modules.get("torch")
    before = torch.get_num_threads() if torch is not None else None
    if torch is not None:
        torch.set_num_threads(1)
    try:
        yield
    finally:
        if torch is not None:
            torch.set_num_threads(before)


def _worker(spec, worlds: int, jobs, results) -> None:
    """A worker process: build the policy once, then roll out jobs from the queue until its ``None``.
    Ctrl-C is ignored; SIGTERM ends it (``interrupts.worker_setup``)."""
    worker_setup()
    os.environ.setdefault("OMP_NUM_THREADS", "1")  # one thread per worker: the workers are the parallelism
    os.environ.setdefault("LP_NUM_THREADS", "1")  # Mesa's llvmpipe (software EGL) too; read when the GL context opens
    try:
        policy = spec.build()
        if "torch" in sys.modules:
            sys.modules["torch"].set_num_threads(1)
        for out in _roll(policy, iter(jobs.get, None), worlds):
            results.put(out)
    except SystemExit:                                 # told to stop (SIGTERM)
        raise
    except BaseException as exc:  # noqa: BLE001 -- the main process raises it (a bad spec, a crash outside an episode)
        results.put(("error", exc))


def _results(plan: EvalPlan, jobs: list, workers: int, worlds: int, bar) -> list[tuple[dict, dict]]:
    """(outcome row, recorded files) of every job, in job order. This process is one of the ``workers``
    (with the policy ``prepare`` built); the others are spawned and read the same job queue. Ctrl-C:
    ``Interrupted``, once the workers have ended."""
    got: dict = {}
    with deferred_ctrl_c() as ctrl_c:
        _collect(plan, jobs, min(workers, len(jobs)), worlds, bar, got, ctrl_c)
    if len(got) < len(jobs):                          # Ctrl-C (else every job is done)
        raise Interrupted(f"{len(got)} of {len(jobs)} episodes rolled out, no summary written", AGAIN)
    return [got[i] for i in range(len(jobs))]


def _collect(plan: EvalPlan, jobs: list, n: int, worlds: int, bar, got: dict, ctrl_c) -> None:
    """Fill ``got`` (job index -> (row, files)) in ``n`` processes, this one included, until every job is
    done or ``ctrl_c`` (``interrupts.CtrlC``) is requested; the spawned workers have ended on return."""
    def stop() -> bool:
        return ctrl_c.requested

    def done(out) -> None:
        if out[0] == "error":
            raise out[1]
        got[out[0]] = out[1:]
        bar.update()

    if n == 1:
        with _one_thread():
            for out in _roll(plan.policy, enumerate(jobs), worlds, stop):
                done(out)
        return
    ctx = get_context("spawn")
    queue, results = ctx.Queue(), ctx.Queue()
    for item in enumerate(jobs):
        queue.put(item)
    for _ in range(n):
        queue.put(None)
    procs = [ctx.Process(target=_worker, args=(plan.spec, worlds, queue, results), daemon=True) for _ in range(n - 1)]
    with ctrl_c_ignored():                             # the workers inherit Ctrl-C ignored
        for proc in procs:
            proc.start()
    try:
        with _one_thread():
            for out in _roll(plan.policy, iter(queue.get, None), worlds, stop):
                done(out)
                while True:                            # what the other workers finished meanwhile
                    try:
                        done(results.get_nowait())
                    except Empty:
                        break
        while len(got) < len(jobs) and not stop():
            try:
                out = results.get(timeout=0.2)
            except Empty:
                if any(proc.exitcode not in (None, 0) for proc in procs) or all(not p.is_alive() for p in procs):
                    raise RuntimeError(f"an evaluation worker process died (exit codes "
                                       f"{[proc.exitcode for proc in procs]})") from None
                continue
            done(out)
    finally:
        queue.cancel_join_thread()                     # jobs left unread after an error must not block the exit
        stop_processes(procs)


# ------------------------------------------------------------------ the whole run
def run_plan(plan: EvalPlan, workers: int = 2, record_videos: int = 2, out_dir=None, progress: bool = True,
             worlds: int = DEFAULT_WORLDS) -> dict:
    """Run a prepared plan; the summary (plus ``episodes``, every episode's row)."""
    from tqdm import tqdm

    workers = check_int("--workers", workers, 1, MAX_WORKERS)
    worlds = check_int("--worlds", worlds, 1, MAX_WORLDS)
    record_videos = check_int("--videos", record_videos, 0, MAX_EPISODES)
    if workers > 1 and not isinstance(plan.spec, PolicySpec):
        raise BadInput("workers > 1 needs a PolicySpec (each worker builds its own policy); use workers=1")
    if out_dir is not None:
        check_writable_dir(out_dir, "--out")
    model = getattr(plan.policy, "name", type(plan.policy).__name__)
    jobs = _jobs(plan, record_videos, out_dir, model)
    t0, rows, recorded = time.perf_counter(), [], {}
    with tqdm(total=len(jobs), desc=f"evaluate {model}", unit="ep", disable=not progress) as bar:
        try:
            results = _results(plan, jobs, workers, worlds, bar)
        except Interrupted:
            _remove_temporaries(out_dir)
            raise
        for (row, written), job in zip(results, jobs):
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
               **({"instructions": plan.phrasing} if plan.phrasing != "exact" else {}),
               "worlds": worlds,
               "git_revision": git_revision(), "date": datetime.now(timezone.utc).isoformat(timespec="seconds"),
               **summarise(rows), "seconds": seconds, "episodes_per_second": len(rows) / seconds,
               "recorded": recorded}
    if any(f["video"].endswith(".mp4") for v in recorded.values() for f in v):
        summary["video_note"] = "WebM (VP8) writing failed with this OpenCV; the videos are MP4 (mp4v)"
    if out_dir is not None:
        files.write_tables(out_dir, rows, summary, model)
    return {**summary, "episodes": rows, "out_dir": None if out_dir is None else recorded_path(out_dir)}


def record_episodes(spec, chosen: dict, split: str = "eval", out_dir=None, workers: int = 1,
                    progress: bool = False) -> dict:
    """Roll out and record exactly the episodes ``chosen`` (task -> scene seeds), e.g. one success and one
    failure of each task found by an earlier :func:`evaluate` (an episode is a function of its task and seed,
    so it ends the same way again); the summary of those episodes."""
    chosen = {t: [int(s) for s in v] for t, v in chosen.items() if len(v)}
    if not chosen:
        raise BadInput("record_episodes: no episode chosen")
    plan = prepare(spec, list(chosen), 1, split)
    check_eval_seeds([s for v in chosen.values() for s in v], split, getattr(plan.policy, "used_seeds", None))
    plan.seeds = chosen
    return run_plan(plan, workers, max(len(v) for v in chosen.values()), out_dir, progress)


def _remove_temporaries(out_dir) -> None:
    """What stopped workers may have left of ``utils.atomic_path`` in ``out_dir`` and its folders."""
    if out_dir is not None and os.path.isdir(out_dir):
        for folder in [out_dir, *(p for p in Path(out_dir).rglob("*") if p.is_dir())]:
            remove_temporaries(folder)


def evaluate(spec, tasks, episodes: int, workers: int = 2, split: str = "eval", seed_start: int | None = None,
             record_videos: int = 2, out_dir=None, progress: bool = True, max_steps: int | None = None,
             image_size=DEFAULT_IMAGE_SIZE, worlds: int = DEFAULT_WORLDS, phrasing: str = "exact") -> dict:
    """Roll ``spec`` out on ``episodes`` seeds of every task; summary dict (see the module docstring).

    ``max_steps`` overrides the per-task step limits (``rollout.MAX_STEPS``), for quick checks;
    ``worlds``: worlds side by side in each worker (``batched.py``); ``phrasing``: the episodes'
    instructions (``EvalPlan.phrasing``)."""
    plan = prepare(spec, tasks, episodes, split, seed_start, max_steps, image_size, phrasing)
    return run_plan(plan, workers, record_videos, out_dir, progress, worlds)
