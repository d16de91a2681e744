"""Load an exported folder with LeRobot itself: ``make lerobot-check`` runs it in .venv-lerobot.

    .venv-lerobot/bin/python scripts/lerobot_check.py FOLDER

FOLDER is what ``python -m minimotovla export --format lerobot`` wrote. This script needs only the
``lerobot`` package (not minimotovla): it opens the folder as ``LeRobotDataset(repo_id, root=FOLDER)``, with
the PyAV video decoder (torchcodec needs FFmpeg's shared libraries on the machine), prints the versions, the
length, fps and features, one item's keys and shapes, and checks a few things LeRobot promises: every frame of
the first and last episode decodes, frames are in [0, 1], and the task strings come back.
"""
from __future__ import annotations

import importlib.metadata
import sys
from pathlib import Path

from lerobot.datasets.lerobot_dataset import CODEBASE_VERSION, LeRobotDataset


def describe(value) -> str:
    shape = getattr(value, "shape", None)
    return f"{tuple(shape)} {value.dtype}" if shape is not None else repr(value)


def check_episode(ds: LeRobotDataset, episode: int) -> int:
    """Decode every frame of ``episode``; the number of frames."""
    ep = ds.meta.episodes[episode]
    for i in range(ep["dataset_from_index"], ep["dataset_to_index"]):
        item = ds[i]
        assert item["episode_index"].item() == episode and item["index"].item() == i, (episode, i)
        for key in ds.meta.video_keys:
            frame = item[key]
            assert frame.shape[0] == 3 and 0.0 <= frame.min() and frame.max() <= 1.0, (key, frame.shape)
    return ep["dataset_to_index"] - ep["dataset_from_index"]


def main(folder: str) -> int:
    versions = {p: importlib.metadata.version(p) for p in ("lerobot", "torch", "torchvision", "datasets", "av",
                                                           "pyarrow")}
    print("versions:", ", ".join(f"{k} {v}" for k, v in versions.items()), f"(codebase {CODEBASE_VERSION})")
    ds = LeRobotDataset(repo_id="minimotovla/export", root=Path(folder), video_backend="pyav")
    print(f"len(dataset) = {len(ds)}, episodes = {ds.num_episodes}, fps = {ds.fps}, "
          f"robot_type = {ds.meta.robot_type}")
    print("features:")
    for key, ft in ds.features.items():
        print(f"  {key}: {ft['dtype']} {tuple(ft['shape'])} {ft.get('names')}")
    print("tasks:", list(ds.meta.tasks.index))
    item = ds[0]
    print("item 0:")
    for key, value in item.items():
        print(f"  {key}: {describe(value)}")
    frames = sum(check_episode(ds, e) for e in sorted({0, ds.num_episodes - 1}))
    assert item["task"] == ds.meta.episodes[0]["tasks"][0], (item["task"], ds.meta.episodes[0]["tasks"])
    assert len(ds) == ds.meta.total_frames == ds.meta.episodes[-1]["dataset_to_index"]
    print(f"ok: LeRobot {versions['lerobot']} loads the export; {frames} frames of the first and last episode "
          "decoded")
    return 0


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit(__doc__)
    sys.exit(main(sys.argv[1]))
