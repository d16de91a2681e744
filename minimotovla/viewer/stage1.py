"""What stage 1 predicts, over a whole held-out video: a :class:`Recording` to play in the viewer.

Stage 1 (``train/stage1.py``) learns p(p_{t+1..t+c} | I_t, l, p_t): from the frame I_t, the instruction l and
the points p_t on the hand or gripper now, the c future clouds (``datasets/stage1.py``). Here a trained stage-1
run predicts them at every c-th frame of one **validation** video (an episode it never trained on), and the
recording holds three layers over the scene and the camera images:

- ``lifted cloud``: the video's lifted dynamic point cloud (``lifting/``), the points stage 1 learns from;
- ``true future``: the lifted points at t+1..t+c, where they were tracked (the target of each prediction);
- ``predicted future``: the model's expected chunk (``MotoVLA.expected``, the clean estimate at tau = 0
  averaged over 4 noises, as the offline checks score it, ``train/offline.py``), lighter for later steps.

Each chunk stays on screen for the c frames it is about (until the next prediction, where they tile the
video), so the video plays as a sequence of guesses about the next c frames. :func:`stage1_view` also returns
the mean errors (mm, over the tracked point-steps) of the prediction and of "nothing moves", the baseline it
has to beat.
"""
from __future__ import annotations

import numpy as np

from ..utils import BadInput
from .recording import COLORS, Recording

SPLITS = {"val": "validation", "train": "training"}  # which videos: held out (the view's point), or trained on


def pick_episode(ds, episode: int | None = None, split: str = "val") -> tuple[int, int, np.ndarray]:
    """(episode, block, frames) of a ``split`` video of ``ds``: its ``episode``-th video of the split (None: the
    one with the most samples), the block of points with the most samples in it, and those samples' frames."""
    rows = ds.split_index(split)                                              # (N, 3): episode, frame, block
    if not len(rows):
        raise BadInput(f"dataset {ds.name}: no {SPLITS.get(split, split)} samples to show")
    videos = np.unique(rows[:, 0])
    if episode is None:
        e = int(videos[np.argmax([np.sum(rows[:, 0] == v) for v in videos])])
    elif 0 <= episode < len(videos):
        e = int(videos[episode])
    else:
        raise BadInput(f"dataset {ds.name} has {len(videos)} {SPLITS[split]} videos; episode {episode} is not one")
    mine = rows[rows[:, 0] == e]
    blocks_, counts = np.unique(mine[:, 2], return_counts=True)
    b = int(blocks_[np.argmax(counts)])
    return e, b, np.sort(mine[mine[:, 2] == b, 1])


def spaced(frames, every: int) -> np.ndarray:
    """The frames, in order, each at least ``every`` after the last one kept (the first one kept)."""
    kept = []
    for f in np.sort(np.asarray(frames, int)):
        if not kept or f >= kept[-1] + every:
            kept.append(int(f))
    return np.array(kept, int)


def predict_video(model, tok, stats, ds, e: int, b: int, frames, io: str = "points") -> dict:
    """The expected chunks of episode ``e``, block ``b``, made at ``frames``: current (S, n, 3), true and
    predicted futures (S, c, n, 3), mask (S, c, n), camera frame, metres."""
    from ..datasets.stage1 import make_batch, point_state
    from ..train.offline import MEAN_OF, sample_chunks

    rows = np.array([(e, int(f), b) for f in frames])
    batch = make_batch(ds, rows)
    state = point_state(stats, batch)                                             # (S, n, 6 [+ 4])
    x = np.mean([stats.changes.denormalize(sample_chunks(model, tok, batch["image"], batch["instruction"], state,
                                                         io, seed=k, expected=True)).numpy()
                 for k in range(MEAN_OF)], 0)                             # (S, c, n, 3)
    cur = batch["p_prev"].numpy()                                                 # (S, n, 3)
    return {"current": cur, "true": cur[:, None] + batch["target"].numpy(), "predicted": cur[:, None] + x,
            "mask": batch["mask"].numpy(), "instruction": batch["instruction"][0]}


def errors_mm(p: dict) -> dict:
    """Mean distance (mm) to the true future over the tracked point-steps: the prediction, "nothing moves"."""
    m = p["mask"]
    if not m.any():
        raise BadInput("no tracked point-step to score in this video")
    dist = lambda a: float(1000 * np.linalg.norm(a - p["true"], axis=-1)[m].mean())   # noqa: E731
    return {"predicted_mm": dist(p["predicted"]), "nothing_moves_mm": dist(np.broadcast_to(
        p["current"][:, None], p["true"].shape)), "point_steps": int(m.sum())}


def run_data(ckpt: dict, model, root=None) -> list:
    """The stage-1 datasets a run trained on, loaded as it loaded them (its variant, lifting and videos per task)."""
    from ..train.runs import recorded_variant
    from ..train.stage1 import load_video_data

    return load_video_data(ckpt["settings"]["preset"], recorded_variant(ckpt), model.cfg.vlm.vision.image_size,
                           model.cfg.predictor.n_points, root, videos_per_task=ckpt["settings"].get("videos_per_task"),
                           preload_frames=False)                                      # only the episode shown is read


def stage1_view(path, dataset: str, episode: int | None = None, every: int | None = None, root=None,
                split: str = "val", data: list | None = None):
    """(Recording, summary) of the stage-1 run ``path`` on a validation video of its ``dataset`` ("human",
    "unlabeled", ...): predictions every ``every`` frames (None: every c, so the chunks tile the video).
    ``split="train"``: a video it trained on instead (the tiny preset holds out none). ``data``: the run's
    stage-1 datasets if already loaded (``train_stage1``'s ``data``, or :func:`run_data`), else they are loaded."""
    if split not in SPLITS:
        raise BadInput(f"split must be one of {', '.join(SPLITS)}, got {split!r}")
    from ..datasets.episode import load_episode
    from ..datasets.stage1 import Stage1Stats, blocks
    from ..train.runs import load_run, model_from_run, recorded_variant

    ckpt = load_run(path, stage=1)
    var = recorded_variant(ckpt)
    if var.io != "points":
        raise BadInput(f"{path}: variant {var.name} predicts {var.io}, not 3D points: nothing to show in 3D")
    if dataset not in var.stage1:
        raise BadInput(f"{path}: variant {var.name} trained on {', '.join(var.stage1)}, not {dataset!r}")
    model, tok = model_from_run(ckpt, path)
    model.eval()
    stats = Stage1Stats.from_dict(ckpt["stats"])
    data = data if data is not None else run_data(ckpt, model, root)
    ds = next((d for d in data if d.name == dataset), None)
    if ds is None:
        raise BadInput(f"the datasets given hold no {dataset!r} (they hold {', '.join(d.name for d in data)})")
    e, b, frames = pick_episode(ds, episode, split)
    frames = spaced(frames, every or model.cfg.predictor.chunk)
    p = predict_video(model, tok, stats, ds, e, b, frames, var.io)
    pc = ds.clouds[e]
    n = blocks(pc)[1]
    ep = load_episode(ds.episode_paths[e])
    summary = {"dataset": dataset, "split": split, "episode": ep.task + f" (seed {ep.seed})", "frames": [int(f) for f in frames],
               "instruction": p["instruction"], "variant": var.display, **errors_mm(p)}
    rec = Recording.from_episode(ep, title=f"stage 1, {var.display}: {dataset} {SPLITS[split]} video, {ep.task} "
                                           f"(seed {ep.seed})")
    rec.add_points("lifted cloud", pc.points[:, b * n:(b + 1) * n], color=(130, 130, 130),
                   valid=pc.valid[:, b * n:(b + 1) * n])
    c = p["true"].shape[1]                                              # a chunk shows the next c frames
    rec.add_points("true future", p["true"], color=COLORS["ground truth"], steps=frames, valid=p["mask"], hold=c)
    rec.add_points("predicted future", p["predicted"], color=(40, 90, 220), steps=frames, hold=c)
    rec.info["result"] = (f"mean distance to the true future: predicted {summary['predicted_mm']:.1f} mm, 'nothing moves' "
                          f"{summary['nothing_moves_mm']:.1f} mm ({summary['point_steps']} point-steps)")
    return rec, summary
