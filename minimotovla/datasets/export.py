"""``python -m minimotovla export``: a dataset of episodes -> a LeRobotDataset v3.0 folder.

    python -m minimotovla export --format lerobot labeled out/widowx_labeled
    python -m minimotovla export --format lerobot human out/human --preset classroom --episodes 20
    python -m minimotovla export --format lerobot my_episodes/ out/mine --require-actions

DATASET is ``labeled`` (the preset's labeled demos, ``sim/generate.py: labeled_dir``), ``unlabeled`` or
``human`` (the preset's videos, ``video_dir``, as ``lift`` reads them), or else the path of a folder with a
``manifest.json`` (write ``./labeled`` for a folder of that name). OUT must be new or empty: the export is
written into a temporary folder beside it and renamed at the end, so a failure leaves nothing behind.

The folder, readable without minimotovla (``datasets/lerobot_format.py`` describes every file)::

    OUT/meta/info.json, meta/stats.json, meta/tasks.parquet, meta/episodes/chunk-000/file-000.parquet
    OUT/data/chunk-000/file-000.parquet
    OUT/videos/observation.images.front/chunk-000/file-000.mp4, file-001.mp4, ...  (one per episode)

What each dataset gives (features are dataset-wide, so every episode must hold the same arrays):

- labeled robot demos: ``observation.images.front``, ``observation.state`` (``q``: x, y, z, roll, pitch, yaw,
  gripper) and ``action`` (delta xyz, delta rpy, gripper closedness). ``actions[t]`` is what was executed after
  frame ``t``, and the last frame of an episode has none: an episode of T frames gives **T - 1 frames**, each
  an observation with the action really taken from it (the last observation is left out, not given a made-up
  action: a zero action would open the gripper, a repeated one move the arm on).
- unlabeled robot videos: every frame, the camera only; no ``action``, and no ``observation.state`` either, since
  generation discards both (``sim/generate.py``). A folder of robot episodes with ``q`` but no actions gives
  every frame with ``observation.state``.
- human videos: every frame, the camera only (no ``observation.state``, no ``action``).

``--require-actions`` refuses a dataset without actions. State and action are stored as float32 (LeRobot's
type for them: the episodes' float64 values rounded to the nearest float32); the camera as MPEG-4 video (lossy).
An episode's task is its instruction. ``info.json`` of a labeled export (totals of the smoke preset's first 3
episodes)::

    {"codebase_version": "v3.0", "robot_type": "widowx", "total_episodes": 3, "total_frames": 108,
     "total_tasks": 2, "chunks_size": 1000, "data_files_size_in_mb": 100, "video_files_size_in_mb": 200,
     "fps": 5, "splits": {"train": "0:3"},
     "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
     "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
     "features": {
       "observation.images.front": {"dtype": "video", "shape": [128, 128, 3],
          "names": ["height", "width", "channels"],
          "info": {"video.height": 128, "video.width": 128, "video.codec": "mpeg4", "video.pix_fmt": "yuv420p",
                   "video.is_depth_map": false, "video.fps": 5, "video.channels": 3, "has_audio": false}},
       "observation.state": {"dtype": "float32", "shape": [7], "names": ["x", "y", "z", "roll", ...]},
       "action": {"dtype": "float32", "shape": [7], "names": ["dx", "dy", "dz", "droll", ...]},
       "timestamp": {"dtype": "float32", "shape": [1], "names": null},
       "frame_index": ..., "episode_index": ..., "index": ..., "task_index": {"dtype": "int64", ...}}}
"""
from __future__ import annotations

import os
import secrets
import shutil
from pathlib import Path

import numpy as np

from ..utils import BadInput, check_int, check_separate, check_writable_dir, resolve_path
from . import lerobot_format as lr
from .episode import EpisodeError, load_episode, read_manifest

FORMATS = ("lerobot",)
DATASETS = ("labeled", "unlabeled", "human")
ROBOT_TYPES = {"robot": "widowx", "human": "human"}


def resolve_dataset(name: str, preset: str | None = None) -> Path:
    """The folder of DATASET: a dataset name of the preset (:data:`DATASETS`), else a path."""
    if name not in DATASETS:
        if not Path(name).is_dir():
            raise BadInput(f"DATASET {name!r} is neither a dataset name ({', '.join(DATASETS)}) nor a folder")
        return Path(name)
    from ..sim.generate import labeled_dir, video_dir

    return labeled_dir(preset) if name == "labeled" else video_dir(preset, name)


def check_out(src: Path, out: Path) -> None:
    """OUT: not the dataset nor nested with it, new or an empty folder, in a place that can be written."""
    check_separate(src, out, "DATASET", "OUT")
    if out.is_symlink() or (out.exists() and not out.is_dir()):
        raise BadInput(f"OUT {out} exists and is not a folder; choose a new folder")
    if out.is_dir() and any(out.iterdir()):
        raise BadInput(f"OUT {out} is not empty: an export never writes over files; choose a new folder")
    check_writable_dir(out, "OUT")


def spec_of(ep, require_actions: bool) -> lr.Spec:
    """The features of the export, from its first episode."""
    if require_actions and ep.actions is None:
        raise BadInput("the dataset has no actions (an unlabeled or human dataset) and --require-actions was given; "
                       "export the labeled demos, or leave --require-actions out")
    fps = float(ep.fps)
    if fps != round(fps):
        raise BadInput(f"LeRobot needs a whole number of frames per second; the episodes are at {fps} Hz")
    return lr.Spec(fps=round(fps), height=ep.image_size[0], width=ep.image_size[1], state=ep.q is not None,
                   action=ep.actions is not None, robot_type=ROBOT_TYPES[ep.embodiment])


def _arrays(state: bool, action: bool) -> str:
    return " and ".join(["state"] * state + ["actions"] * action) or "neither state nor actions"


def check_same(spec: lr.Spec, ep, name: str) -> None:
    """Every episode must have the first one's arrays, image size and rate (LeRobot's features are shared)."""
    if (ep.q is not None, ep.actions is not None) != (spec.state, spec.action):
        raise BadInput(f"episode {name} has {_arrays(ep.q is not None, ep.actions is not None)}, the first episode "
                       f"{_arrays(spec.state, spec.action)}: a LeRobot dataset has the same features in every episode")
    if ep.image_size != (spec.height, spec.width) or round(float(ep.fps)) != spec.fps:
        raise BadInput(f"episode {name} has {ep.image_size} images at {ep.fps} Hz, the first episode "
                       f"{(spec.height, spec.width)} at {spec.fps} Hz: one export holds one image size and rate")


def write_lerobot(src: Path, rows: list[dict], folder: Path, require_actions: bool = False) -> dict:
    """Write the episodes ``rows`` of dataset ``src`` into ``folder`` (empty), one at a time; info.json's content."""
    spec, tasks, columns, pixels, episodes, video, start = None, {}, [], [], [], None, 0
    for i, row in enumerate(rows):
        ep = load_episode(src / row["file"])
        spec = spec or spec_of(ep, require_actions)
        check_same(spec, ep, row["file"])
        n, task = spec.frames(ep.T), tasks.setdefault(ep.instruction, len(tasks))
        cols = lr.frame_columns(spec, ep.q, ep.actions, n, i, start, task)
        path = folder / lr.VIDEO_PATH.format(video_key=lr.VIDEO_KEY, **lr.chunk_file(i))
        lr.write_video(ep.rgb[:n], path, spec.fps)
        read_back = lr.video_info(path, n)  # every file is checked (all its frames are there)
        video = video or read_back          # the first says what codec OpenCV used
        pix = lr.pixel_sample(ep.rgb[:n])
        episodes.append(lr.episode_row(spec, i, ep.instruction, n, start, lr.stats_of(cols, pix, n)))
        columns.append(cols)
        pixels.append(pix)
        start += n
    data = {k: np.concatenate([c[k] for c in columns]) for k in columns[0]}
    lr.write_parquet(lr.frames_table(data), folder / lr.DATA_PATH.format(**lr.chunk_file(0)))
    lr.write_parquet(lr.episodes_table(episodes), folder / lr.EPISODES_PATH.format(**lr.chunk_file(0)))
    lr.write_parquet(lr.tasks_table(list(tasks)), folder / lr.TASKS_PATH)
    lr.write_json(lr.stats_of(data, np.concatenate(pixels), len(data["index"])), folder / "meta/stats.json")
    info = lr.info_json(spec, len(rows), len(data["index"]), len(tasks), video)
    lr.write_json(info, folder / "meta/info.json")
    return info


def _new_parents(out: Path) -> list[Path]:
    """The missing folders above ``out``, created (deepest last), to be removed again if the export fails."""
    missing = [p for p in reversed(out.parents) if not p.exists()]
    for p in missing:
        p.mkdir()
    return missing


def export_lerobot(src, out, episodes: int | None = None, require_actions: bool = False) -> dict:
    """Export dataset folder ``src`` (its first ``episodes`` episodes, or all) to the new folder ``out``: written
    into a temporary sibling and renamed onto ``out`` at the end; on any failure nothing is left. info.json."""
    src, out = Path(src), Path(out)
    rows = read_manifest(src)[:episodes]
    if not rows:
        raise BadInput(f"dataset {src} has no episodes to export")
    check_out(src, out)
    made = _new_parents(resolve_path(out, "OUT"))
    tmp = out.parent / f".{out.name}.{os.getpid()}-{secrets.token_hex(4)}.export-tmp"
    try:
        tmp.mkdir()
        info = write_lerobot(src, rows, tmp, require_actions)
        if out.is_dir():
            out.rmdir()  # empty (checked): replaced by the export
        tmp.rename(out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        for p in reversed(made):
            p.rmdir()
        raise
    return info


# ---------------------------------------------------------------- the CLI
def add_arguments(parser) -> None:
    parser.add_argument("dataset", metavar="DATASET", help=f"{', '.join(DATASETS)} (of --preset) or a dataset folder")
    parser.add_argument("out", metavar="OUT", help="the new folder to write (must not exist, or be empty)")
    parser.add_argument("--format", default="lerobot", choices=FORMATS, help="LeRobotDataset v3.0 (the only one)")
    parser.add_argument("--preset", default=None, help="dataset preset of a DATASET name (default: the current one)")
    parser.add_argument("--episodes", type=int, default=None, help="export only the first N episodes")
    parser.add_argument("--require-actions", action="store_true",
                        help="refuse a dataset without actions (unlabeled or human videos)")


def main(args) -> int:
    if args.episodes is not None:
        check_int("--episodes", args.episodes, 1, 10**7)
    if args.preset is not None:
        from ..presets import check_preset

        check_preset(args.preset)
    src = resolve_dataset(args.dataset, args.preset)
    try:
        info = export_lerobot(src, Path(args.out), args.episodes, args.require_actions)
    except (EpisodeError, lr.VideoError) as exc:  # a missing or corrupt episode, or no video writer
        raise BadInput(str(exc)) from exc
    video = info["features"][lr.VIDEO_KEY]["info"]
    keys = [k for k in info["features"] if k not in lr.INDEX_COLUMNS]
    print(f"export: {info['total_episodes']} episodes, {info['total_frames']} frames, {info['total_tasks']} tasks "
          f"of {src} -> {args.out}")
    print(f"        LeRobotDataset {info['codebase_version']}, {info['fps']} fps, features {', '.join(keys)}; "
          f"video {video['video.codec']} {video['video.pix_fmt']} {video['video.width']}x{video['video.height']}")
    return 0
