"""Generate the three datasets: ``python -m minimotovla generate [--preset P]``.

    outputs_root()/datasets/<preset>/
        labeled/     robot expert on the in-domain tasks, with q and actions (BridgeData stand-in)
        unlabeled/   robot expert videos of the in-domain tasks and of those shown in robot video only
                     (``tasks.py``: each task's ``datasets``); q and actions discarded (RT-1 stand-in)
        human/       the hand on the in-domain tasks and on those shown in human video only (RH20T stand-in)
    each with ep_<seed>.npz files and manifest.json (presets of LABELED / VIDEOS: also labeled_<n>, <dataset>_<n>)

``manifest.json`` = ``{"episodes": [...], "failed": [...], "config": {...}}``:
``episodes`` lists the successful runs (the training set, read by
``episode.read_manifest``), ``failed`` the runs whose success check said no
(their files are kept for inspection, never trained on), ``config`` what made
them. For every task the generator tries seeds until ``n`` runs succeeded or
``2 n + 2`` were tried.

Image size: 160 x 160 in the classroom preset, larger than the model's input (LK tracking gets better with
resolution, docs/toy-world.md), near 2 MB per episode on disk (depth is most of it). The classroom preset: 50
successful episodes per task and dataset, 900 in all (its generation time: README, "Runtimes").

Seeds: dataset episode seeds are ``SEED_BASE[dataset] + 1000 * task_index + k``,
all below ``sim.EVAL_SEED_START`` (evaluation uses seeds from there up).

Caching: an episode whose file and manifest row exist is skipped, so a second
run is quick; files and the manifest are written atomically (an interrupted
run leaves no half episode, and the next run continues). A changed image size,
step limit or world (``world_fingerprint``: a hash of the sim's source files)
regenerates the dataset; ``--force`` always does.
"""
from __future__ import annotations

import argparse
import json
import os
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from ..datasets.episode import MANIFEST, save_episode
from ..interrupts import Interrupted, deferred_ctrl_c, finished, remove_temporaries, spawn_executor
from ..presets import check_preset, current_preset, data_preset, pick
from ..utils import BadInput, atomic_write_text, check_int, check_writable_dir, outputs_root, read_json, safe_child
from .tasks import DATASETS, TASKS, get_task, tasks_for

DEFAULT_WORKERS = min(2, os.cpu_count() or 1)  # parallel generation processes (the classroom laptop has 2 cores)
MAX_WORKERS = 64
MAX_PER_TASK = 400  # --labeled-per-task at most (seed_for allows 1000 attempts, a task may take 2n + 2)
SEED_BASE = {"labeled": 0, "unlabeled": 100_000, "human": 200_000}  # + 1000 * task index + attempt


@dataclass(frozen=True)
class GenConfig:
    """How much data a preset generates."""

    image_size: tuple = (160, 160)  # (H, W) of the rendered frames
    max_steps: int = 60  # control steps before an episode is cut (5 Hz)
    per_task: dict = field(default_factory=dict)  # dataset -> successful episodes wanted per task
    tasks: dict = field(default_factory=dict)  # dataset -> task names (default: tasks_for(dataset))


PRESETS = {
    # unit tests: one short, small episode per dataset task (a few of them)
    "tiny": GenConfig(image_size=(96, 96), per_task={"labeled": 1, "unlabeled": 1, "human": 1},
                      tasks={"unlabeled": ["knock_over_can", "red_cube_on_plate"],
                             "human": ["push_button", "red_cube_on_plate"]}),
    # CI notebooks (~30 s)
    "smoke": GenConfig(image_size=(128, 128), per_task={"labeled": 2, "unlabeled": 1, "human": 1}),
    # the default: what a student trains on. 50 labeled demos per task: behaviour cloning in this world
    # reached 5 % closed-loop success with 12 and 58 % with 50 (docs/toy-world.md, "Why 50"); the video
    # datasets get as many per task, so the tasks only they show are not starved
    "classroom": GenConfig(image_size=(160, 160), per_task={"labeled": 50, "unlabeled": 50, "human": 50}),
}


# presets that share another's data (presets.BASE) but train stage 2 on more labeled demos per task, in labeled_<n>
# (the first are the shared set's own seeds). frozen: 3 x 50, chosen on validation rollouts (docs/experiments.md)
LABELED = {"frozen": 150}
# presets whose stage 1 reads more videos per task, in <dataset>_<n> (the first are the shared set's own seeds).
# transfer: 200 per task, 4 x the labeled demos (train/stage1.py: STAGE1); the leave-task-out control reads as many
# from fewer tasks (8/5 x 200 = 320 per human task, 6/5 x 200 = 240 per robot task), + 10 (lifting drops ~1 %)
VIDEOS = {"transfer": {"unlabeled": 250, "human": 330}}


def dataset_dir(preset: str | None = None, root: str | Path | None = None) -> Path:
    """``root/datasets/<preset>`` (root defaults to ``outputs_root()``; ``long`` uses the classroom data)."""
    return Path(root or outputs_root()) / "datasets" / data_preset(preset)


def video_dir(preset: str | None = None, dataset: str = "human", root: str | Path | None = None) -> Path:
    """The folder stage 1 of ``preset`` reads video dataset ``dataset`` from: ``<dataset>``, ``<dataset>_<n>`` (VIDEOS)."""
    preset = check_preset(preset or current_preset())
    n = VIDEOS.get(preset, {}).get(dataset)
    return dataset_dir(preset, root) / (dataset if n is None else f"{dataset}_{n}")


def labeled_dir(preset: str | None = None, root: str | Path | None = None) -> Path:
    """The labeled demos stage 2 of ``preset`` trains on: ``dataset_dir/labeled``, or ``labeled_<n>`` for a
    preset of :data:`LABELED` (stage 1's robot videos stay the shared ``labeled``)."""
    preset = check_preset(preset or current_preset())
    n = LABELED.get(preset)
    return dataset_dir(preset, root) / ("labeled" if n is None else f"labeled_{n}")


WORLD_SOURCES = ("arm.py", "scene.py", "textures.py", "tasks.py", "world.py", "render.py", "ik.py",
                 "expert.py", "record.py", "hand.py", "human.py")  # the files that decide what an episode holds


def world_fingerprint() -> str:
    """Short hash of the simulator's source: cached episodes made by other code are regenerated."""
    import hashlib

    h = hashlib.sha1()
    for name in WORLD_SOURCES:
        path = Path(__file__).with_name(name)
        h.update(path.read_bytes() if path.is_file() else b"")
    return h.hexdigest()[:12]


def config_for(preset: str) -> GenConfig:
    return pick(PRESETS, preset)


def task_list(cfg: GenConfig, dataset: str) -> list[str]:
    """Tasks demonstrated in ``dataset`` under ``cfg``."""
    return list(cfg.tasks.get(dataset, tasks_for(dataset)))


def seed_for(dataset: str, task: str, attempt: int) -> int:
    """Seed of the ``attempt``-th episode of ``task`` in ``dataset``."""
    if not 0 <= attempt < 1000:
        raise ValueError(f"attempt must be in [0, 1000), got {attempt}")
    return SEED_BASE[dataset] + 1000 * list(TASKS).index(task) + attempt


# ------------------------------------------------------------------ one episode
def run_episode(dataset: str, task: str, seed: int, image_size, max_steps: int):
    """Build the world for (dataset, task, seed), run its demonstrator, return the Episode."""
    from .expert import RobotExpert
    from .record import record_episode
    from .world import build_world

    embodiment = "human" if dataset == "human" else "robot"
    world = build_world(seed, task, embodiment=embodiment, image_size=image_size)
    rng = np.random.default_rng(seed + 7)
    if embodiment == "human":
        from .human import HumanDemonstrator
        agent = HumanDemonstrator(world, task, rng)
    else:
        agent = RobotExpert(world, get_task(task), rng)
    ep = record_episode(world, agent, max_steps, extra={"dataset": dataset})
    world.close()
    if dataset == "unlabeled":
        ep.q, ep.actions = None, None  # video only: the actions are discarded
    return ep


def _job(args) -> dict:
    """Worker: record one episode, save it atomically, return its manifest row."""
    folder, dataset, task, seed, image_size, max_steps = args
    t0 = time.perf_counter()
    ep = run_episode(dataset, task, seed, tuple(image_size), max_steps)
    path = save_episode(ep, Path(folder) / f"ep_{seed:06d}.npz")
    return _row(ep, dataset, path.name, time.perf_counter() - t0, path.stat().st_size)


def _row(ep, dataset: str, file: str, seconds: float, nbytes: int) -> dict:
    return {"file": file, "dataset": dataset, "task": ep.task, "instruction": ep.instruction, "embodiment": ep.embodiment,
            "seed": int(ep.seed), "success": bool(ep.success), "T": ep.T, "image_size": list(ep.image_size),
            "seconds": round(seconds, 3), "bytes": int(nbytes)}


# ------------------------------------------------------------------ one dataset
def _load_state(folder: Path, cfg_json: dict, force: bool) -> list[dict]:
    """Rows already done (both kept and failed), or [] when (re)starting."""
    path = folder / MANIFEST
    if force or not path.is_file():
        return []
    try:  # the manifest is this command's own cache: a damaged one is rebuilt, with a note
        data = read_json(path, BadInput, "manifest")
        old = data.get("config", {}) if isinstance(data, dict) else None
        rows = data.get("episodes", []) + data.get("failed", []) if isinstance(old, dict) else None
        if rows is None or not all(_row_ok(folder, r) for r in rows):
            raise BadInput(f"manifest {path} has an unexpected layout")
    except (BadInput, TypeError) as exc:
        print(f"note: {exc}; the dataset is regenerated")
        return []
    if any(old.get(k) != cfg_json[k] for k in ("image_size", "max_steps", "embodiment", "world")):
        return []
    return [r for r in rows if (folder / r["file"]).is_file()]


def _row_ok(folder: Path, row) -> bool:
    """A manifest row as this module writes it, whose file stays inside ``folder``."""
    if not isinstance(row, dict) or not {"file", "task", "seed", "success"} <= set(row):
        return False
    safe_child(folder, row["file"], "manifest file")  # BadInput if it leads outside the folder
    return isinstance(row["seed"], int) and isinstance(row["success"], bool) and isinstance(row["task"], str)


def _write_manifest(folder: Path, rows: list[dict], cfg_json: dict) -> None:
    rows = sorted(rows, key=lambda r: r["file"])
    data = {"episodes": [r for r in rows if r["success"]], "failed": [r for r in rows if not r["success"]],
            "config": cfg_json}
    atomic_write_text(folder / MANIFEST, json.dumps(data, indent=1))


def _prepare(dataset: str, cfg: GenConfig, folder: Path, force: bool) -> tuple[dict, list[dict]]:
    """(config record, rows already done) of one dataset folder; stale files removed."""
    if dataset not in DATASETS:
        raise ValueError(f"dataset must be one of {DATASETS}, got {dataset!r}")
    folder.mkdir(parents=True, exist_ok=True)
    cfg_json = {"dataset": dataset, "embodiment": "human" if dataset == "human" else "robot",
                "image_size": list(cfg.image_size), "max_steps": cfg.max_steps, "per_task": cfg.per_task[dataset],
                "tasks": task_list(cfg, dataset), "world": world_fingerprint()}
    rows = _load_state(folder, cfg_json, force)
    if not rows:
        for old in folder.glob("ep_*.npz"):
            old.unlink()
    return cfg_json, rows


def generate_datasets(folders: dict, cfg: GenConfig, force: bool = False, pool=None, progress=None) -> dict:
    """Fill each ``folders[dataset]`` with ``cfg.per_task[dataset]`` successful episodes per
    task, all datasets' jobs in one queue (so workers stay busy); return dataset -> rows.
    Ctrl-C keeps every finished episode (the manifests are written after each) and raises
    ``interrupts.Interrupted``; the next call continues."""
    state = {name: _prepare(name, cfg, Path(folder), force) for name, folder in folders.items()}
    with deferred_ctrl_c() as ctrl_c:
        while True:
            jobs = [job for name, folder in folders.items()
                    for job in _pending_jobs(Path(folder), name, cfg, state[name][1], cfg.per_task[name])]
            if not jobs:
                break
            if progress is not None:
                progress.total = progress.n + len(jobs)
                progress.refresh()
            total = sum(len(rows) for _, rows in state.values()) + len(jobs)
            for row in finished(_job, jobs, pool, ctrl_c):
                cfg_json, rows = state[row["dataset"]]
                rows.append(row)
                _write_manifest(Path(folders[row["dataset"]]), rows, cfg_json)  # after every episode: resumable
                if progress is not None:
                    progress.update(1)
            if ctrl_c.requested:
                for folder in folders.values():
                    remove_temporaries(folder)
                raise Interrupted.counted(sum(len(rows) for _, rows in state.values()), total)
    for name, (cfg_json, rows) in state.items():
        _write_manifest(Path(folders[name]), rows, cfg_json)
    return {name: rows for name, (_, rows) in state.items()}


def generate_dataset(dataset: str, cfg: GenConfig, folder: Path, force: bool = False, pool=None,
                     progress=None) -> list[dict]:
    """One dataset only (see ``generate_datasets``); return its rows."""
    return generate_datasets({dataset: folder}, cfg, force, pool, progress)[dataset]


def record_on_seeds(folder: Path, dataset: str, cfg: GenConfig, seeds: dict, per_task: int, note: dict) -> list[dict]:
    """A dataset folder (episodes + manifest, as :func:`generate_dataset` writes) of ``per_task`` successful
    episodes per task, each task's scenes tried in the order of ``seeds[task]`` (seeds of another range than
    the datasets', e.g. validation scenes); ``note`` is added to the manifest's config. Resumable: episodes
    already there are kept, and the manifest is written after every episode. The successful rows."""
    cfg_json, rows = _prepare(dataset, cfg, Path(folder), force=False)
    cfg_json.update(note, tasks=list(seeds), per_task=per_task)
    for task, order in seeds.items():
        done = {r["seed"]: r for r in rows if r["task"] == task}
        for seed in order:
            if sum(r["success"] for r in done.values()) >= per_task:
                break
            if seed not in done:
                done[seed] = _job((str(folder), dataset, task, int(seed), list(cfg.image_size), cfg.max_steps))
                rows.append(done[seed])
                _write_manifest(Path(folder), rows, cfg_json)
    _write_manifest(Path(folder), rows, cfg_json)
    return [r for r in rows if r["success"] and r["task"] in seeds]


def _pending_jobs(folder, dataset, cfg, rows, n) -> list[tuple]:
    """Next seeds to try: per task, as many as successes are still missing (within 2n+2 tries)."""
    jobs = []
    for task in task_list(cfg, dataset):
        mine = [r for r in rows if r["task"] == task]
        missing = n - sum(r["success"] for r in mine)
        tried = {r["seed"] for r in mine}
        free = [k for k in range(2 * n + 2) if seed_for(dataset, task, k) not in tried]
        for k in free[:max(missing, 0)]:
            jobs.append((str(folder), dataset, task, seed_for(dataset, task, k), list(cfg.image_size), cfg.max_steps))
    return jobs


def dataset_folders(preset: str, root, datasets, labeled_per_task: int | None = None) -> dict:
    """dataset name -> the folder ``ensure_datasets`` fills: ``dataset_dir / name``, except a :data:`LABELED`
    preset's labeled set (``labeled_dir``) when no explicit ``labeled_per_task`` is asked for."""
    folders = {name: video_dir(preset, name, root) for name in datasets}
    if labeled_per_task is None and preset in LABELED and "labeled" in folders:
        folders["labeled"] = labeled_dir(preset, root)
    return folders


def ensure_datasets(preset: str | None = None, root: str | Path | None = None,
                    datasets=DATASETS, force: bool = False, workers: int | None = None,
                    show_progress: bool = False, labeled_per_task: int | None = None) -> Path:
    """Generate whatever is missing of ``datasets`` for ``preset``; return ``root/datasets/<preset>``.
    ``workers`` processes render in parallel (default: ``DEFAULT_WORKERS``). ``labeled_per_task``
    asks for that many labeled demos per task instead of the preset's (the first ones are the
    preset's own, same seeds): stage 2 then trains on all of them, so use another ``root``. A preset of
    :data:`LABELED` gets its own labeled set (``labeled_dir``)."""
    workers = DEFAULT_WORKERS if workers is None else int(workers)
    preset = check_preset(preset or current_preset())
    cfg, out = config_for(preset), dataset_dir(preset, root)
    folders = dataset_folders(preset, root, datasets, labeled_per_task)
    if labeled_per_task is None and preset in LABELED and "labeled" in folders:
        labeled_per_task = LABELED[preset]
    if labeled_per_task is not None:
        cfg = replace(cfg, per_task={**cfg.per_task, "labeled": int(labeled_per_task)})
    cfg = replace(cfg, per_task={**cfg.per_task, **VIDEOS.get(preset, {})})
    unknown = set(datasets) - set(DATASETS)
    if unknown:
        raise ValueError(f"unknown datasets {sorted(unknown)}; expected some of {DATASETS}")
    progress = None
    if show_progress:
        from tqdm import tqdm
        progress = tqdm(desc=f"generate {preset}", unit="ep")
    pool = spawn_executor(workers) if workers > 1 else None
    try:
        generate_datasets(folders, cfg, force=force, pool=pool, progress=progress)
    finally:
        if pool:
            pool.shutdown()
        if progress is not None:
            progress.close()
    return out


# ------------------------------------------------------------------ CLI
def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--preset", default=None, help="a preset name (default: current preset)")
    parser.add_argument("--out", default=None, help="outputs root (default: outputs_root()); data goes to OUT/datasets/PRESET")
    parser.add_argument("--datasets", default=",".join(DATASETS), help="comma-separated subset of labeled,unlabeled,human")
    parser.add_argument("--force", action="store_true", help="regenerate even if episodes exist")
    parser.add_argument("--workers", type=int, default=DEFAULT_WORKERS, help="parallel processes")
    parser.add_argument("--labeled-per-task", type=int, default=None, metavar="N",
                        help="labeled demos per task instead of the preset's (more data: use another --out)")


def summary(folder: Path, datasets, folders: dict | None = None) -> str:
    """Kept / failed counts per dataset and task, success rates, frames and sizes (``folders``: a dataset's
    own folder where it is not ``folder / name``)."""
    lines = []
    for name in datasets:
        where = (folders or {}).get(name, folder / name)
        data = json.loads((where / MANIFEST).read_text())
        lines.append(f"{name}:" if where == folder / name else f"{name} ({where.name}):")
        for task in data["config"]["tasks"]:
            kept = [r for r in data["episodes"] if r["task"] == task]
            failed = [r for r in data["failed"] if r["task"] == task]
            rate = len(kept) / max(1, len(kept) + len(failed))
            lines.append(f"  {task:22s} kept {len(kept):3d}  failed {len(failed):2d}  success {100 * rate:5.1f}%")
    return "\n".join(lines)


def check_args(args) -> list[str]:
    """Every generate setting before any work; returns the dataset names."""
    preset = check_preset(args.preset or current_preset())
    datasets = [d.strip() for d in args.datasets.split(",") if d.strip()]
    unknown = sorted(set(datasets) - set(DATASETS))
    if not datasets or unknown:
        raise BadInput(f"--datasets must be a comma-separated subset of {','.join(DATASETS)}, got {args.datasets!r}")
    if len(set(datasets)) != len(datasets):
        raise BadInput(f"--datasets names a dataset twice: {args.datasets!r}")
    check_int("--workers", args.workers, 1, MAX_WORKERS)
    if args.labeled_per_task is not None:
        check_int("--labeled-per-task", args.labeled_per_task, 1, MAX_PER_TASK)
    check_writable_dir(dataset_dir(preset, args.out), "--out" if args.out else "outputs folder")
    return datasets


def main(args) -> int:
    datasets = check_args(args)
    t0 = time.perf_counter()
    out = ensure_datasets(args.preset, args.out, datasets, force=args.force, workers=args.workers, show_progress=True,
                          labeled_per_task=args.labeled_per_task)
    seconds = time.perf_counter() - t0
    preset = check_preset(args.preset or current_preset())
    print(summary(out, datasets, dataset_folders(preset, args.out, datasets, args.labeled_per_task)))
    print(f"wrote {out} in {seconds:.1f} s ({args.workers} worker(s))")
    return 0


def episode_paths(folder: str | Path) -> list[Path]:
    """Paths of the kept (successful) episodes of one dataset folder, in manifest order."""
    from ..datasets.episode import read_manifest
    return [Path(folder) / r["file"] for r in read_manifest(folder)]


__all__ = ["GenConfig", "LABELED", "VIDEOS", "video_dir", "PRESETS", "ensure_datasets", "labeled_dir",
           "generate_dataset", "run_episode", "seed_for", "dataset_dir", "episode_paths"]
