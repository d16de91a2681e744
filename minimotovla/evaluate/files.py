"""What an evaluation writes, all atomically (``utils.atomic_path`` and friends)::

    OUT/episodes.csv                 one row per episode (task, seed, success, steps, the flags, reason, seconds)
    OUT/episodes.json                the same rows as JSON
    OUT/summary.json                 per task and group means (report.py), the policy spec, seeds,
                                     git revision, date, step limits
    OUT/videos/<task>_<seed>.webm    a few rollouts per task, predicted chunks drawn (video.py)
    OUT/rollouts/results.json        marks the folder below as evaluation results for the viewer
    OUT/rollouts/<model>/ep_<seed>.npz       the same rollouts as Episode files (datasets/episode.py)
    OUT/rollouts/<model>/ep_<seed>.pred.npz  their predicted chunks, pred_q (S, c, 7) (datasets/results.py)

``python -m minimotovla view OUT/rollouts`` plays the recorded rollouts in 3D.
"""
from __future__ import annotations

import csv
import io
import json
import re
from pathlib import Path

import numpy as np

from ..datasets.episode import save_episode
from ..datasets.results import PRED_SUFFIX, save_predictions
from ..utils import atomic_write_text
from .rollout import EpisodeResult, chunk_poses
from .video import video_frames, write_video

ROLLOUTS = "rollouts"  # the viewer's results folder inside OUT
VIDEOS = "videos"  # the videos folder inside OUT


def slug(name: str) -> str:
    """A file-name-safe form of a policy's display name ("MotoVLA (R + H)" -> "MotoVLA_R_H")."""
    return re.sub(r"[^A-Za-z0-9._-]+", "_", name).strip("_.") or "policy"


def predicted_poses(res: EpisodeResult) -> np.ndarray:
    """(S, c, 7) end-effector poses of every predicted chunk (shorter chunks padded with their last pose)."""
    poses = [chunk_poses(res.q[s], c) for s, c in zip(res.chunk_steps, res.chunks)]
    c = max(len(p) for p in poses)
    return np.stack([np.concatenate([p, np.repeat(p[-1:], c - len(p), axis=0)]) for p in poses])  # (S, c, 7)


def save_recording(res: EpisodeResult, out_dir, model: str) -> dict:
    """Write the video and the viewer's Episode + predictions of a recorded rollout; the paths, relative to OUT."""
    out_dir, ep = Path(out_dir), res.episode
    if ep is None or not res.chunks:
        return {}
    pred, steps = predicted_poses(res), np.asarray(res.chunk_steps)
    video = write_video(out_dir / VIDEOS / f"{res.task}_{res.seed}.webm", list(video_frames(ep, pred, steps, res.reason)))
    path = out_dir / ROLLOUTS / slug(model) / f"ep_{res.seed:07d}.npz"
    save_episode(ep, path)
    save_predictions(path.with_name(path.stem + PRED_SUFFIX), steps=steps, pred_q=pred, model=model)
    return {"video": video.relative_to(out_dir).as_posix(), "episode": path.relative_to(out_dir).as_posix()}


def write_tables(out_dir, rows: list, summary: dict, model: str) -> list[Path]:
    """episodes.csv, episodes.json, summary.json and rollouts/results.json; the paths written."""
    out_dir = Path(out_dir)
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=list(rows[0]), lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    files = {out_dir / "episodes.csv": buf.getvalue(),
             out_dir / "episodes.json": json.dumps({"episodes": rows}, indent=1),
             out_dir / "summary.json": json.dumps(summary, indent=1)}
    if summary.get("recorded"):
        files[out_dir / ROLLOUTS / "results.json"] = json.dumps(
            {"model": model, "folder": slug(model), "summary": "../summary.json"}, indent=1)
    for path, text in files.items():
        atomic_write_text(path, text)
    return list(files)
