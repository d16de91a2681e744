"""Stage-2 samples: (image, instruction, proprioception, the next c actions) of labeled robot demos.

A sample of the Action Predictor (docs/method.md, section 8), in the paper's names::

    image I_t       (3, H, W) float in [0, 1]   frame f of a labeled episode
    instruction l   str
    q_{t-1}         (7,)    q[f]: (x, y, z, roll, pitch, yaw, gripper) of the pinch site, robot base frame
    actions         (c, 7)  actions[f], ..., actions[f+c-1]: (dx, dy, dz, droll, dpitch, dyaw, gripper closedness)

**Alignment** (``sim/record.py``, ``sim/ik.py``): frame f is rendered, then ``actions[f]``
is executed (target pose = q[f] + delta, IK, servos for 1/5 s, gripper servo to the
closedness), and frame f+1 with q[f+1] is what it led to. So ``actions[f + k]`` takes
q[f+k] to q[f+k+1] (up to tracking error of the servos), and the c actions of a sample
are the whole chunk executed from the observation (I at f, q at f). The paper's q_{t-1}
is that observed state (its index counts the last completed step), the same alignment as
p_{t-1} in stage 1. ``tests/test_stage2.py`` replays the recorded actions through the
simulator and gets the recorded q back. Frames f run over 0..T-1-c.

**Normalisation** (:func:`stage2_stats`, training split only): q and the actions are
standardised per dimension, (x - mean) / std, except the gripper (dimension 6 of both),
which is closedness in [0, 1] (0 open, 1 closed) and is mapped to [-1, 1] by the fixed
mean 0.5 and std 0.5 (2 g - 1): its values cluster at 0 and 1, so a fitted std would
depend on how long the demos hold the gripper shut; decoding clips back to [0, 1].

**Split**: by episode, the rule of ``datasets/split.py`` (the same seed gives the same
validation episodes as in stage 1 on the labeled set). Validation episodes are scenes the
model never trained on: the offline checks against memorisation need them.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..utils import BadInput, check_float, check_int
from .episode import EpisodeError, load_labels, read_manifest
from .split import AxisStats, FrameCache, Moments, check_split, episode_split

GRIPPER = 6  # index of the gripper closedness in q and in an action


@dataclass(frozen=True)
class Stage2Config:
    """How stage-2 samples are cut from labeled episodes."""

    c: int = 4                 # action chunk length (paper: 4; the whole chunk is executed)
    val_fraction: float = 0.1  # share of each task's episodes held out for validation (whole episodes)
    split_seed: int = 0        # seed of the episode split (datasets/split.py)
    cache_episodes: int = 64   # RGB videos of this many episodes kept in memory by the batch function

    def validate(self) -> Stage2Config:
        check_int("c", self.c, 1, 64)
        check_float("val_fraction", self.val_fraction, -1e-12, 0.9)
        check_int("split_seed", self.split_seed, 0, 2**32 - 1)
        check_int("cache_episodes", self.cache_episodes, 1, 100_000)
        return self


@dataclass
class Stage2Dataset:
    """Every sample of one labeled episode folder."""

    cfg: Stage2Config        # the settings the index was cut with
    paths: list              # Path of each episode
    seeds: list              # episode seeds
    instructions: list       # episode instructions
    q: list                  # (T, 7) proprioception per episode
    actions: list            # (T-1, 7) actions per episode
    val_episode: np.ndarray  # (E,) bool: the episode is in the validation split
    index: np.ndarray        # (S, 2) int: (episode, frame f) of every sample
    frames: FrameCache = field(repr=False, default=None)

    def split_index(self, split: str) -> np.ndarray:
        val = self.val_episode[self.index[:, 0]] if len(self.index) else np.zeros(0, bool)
        return self.index[val if check_split(split) == "val" else ~val]


def load_stage2(episode_dir, cfg: Stage2Config | None = None) -> Stage2Dataset:
    """The stage-2 dataset of a labeled episode folder (``datasets/<preset>/labeled``)."""
    cfg = (cfg or Stage2Config()).validate()
    episode_dir = Path(episode_dir)
    paths, seeds, tasks, instr, qs, acts = [], [], [], [], [], []
    for row in read_manifest(episode_dir):                  # every row's file stays inside episode_dir
        ep = load_labels(episode_dir / row["file"])             # its images are read later, by the batches
        if ep["q"] is None or ep["actions"] is None:
            raise EpisodeError(f"episode {episode_dir / row['file']} has no q / actions: stage 2 needs labeled demos")
        paths.append(episode_dir / row["file"])
        seeds.append(ep["seed"])
        tasks.append(ep["task"])
        instr.append(ep["instruction"])
        qs.append(ep["q"].astype(np.float32))
        acts.append(ep["actions"].astype(np.float32))
    val = episode_split(seeds, tasks, cfg.val_fraction, cfg.split_seed)
    index = [np.stack([np.full(max(len(q) - cfg.c, 0), e), np.arange(max(len(q) - cfg.c, 0))], 1)
             for e, q in enumerate(qs)]                     # (T-c, 2) per episode: frames 0..T-1-c
    index = np.concatenate(index).astype(int) if index else np.zeros((0, 2), int)
    return Stage2Dataset(cfg, paths, seeds, instr, qs, acts, val, index, FrameCache(cfg.cache_episodes))


def sample_arrays(ds: Stage2Dataset, e: int, f: int) -> dict:
    """One sample: q_prev (7,) = q[f], actions (c, 7) = actions[f:f+c]."""
    return {"q_prev": ds.q[e][f], "actions": ds.actions[e][f:f + ds.cfg.c]}


@dataclass
class Stage2Stats:
    """Normalisation of stage 2, from the training split (gripper: fixed 0.5 / 0.5)."""

    q: AxisStats        # per-dimension mean/std of q_{t-1}
    actions: AxisStats  # per-dimension mean/std of the actions in the training chunks

    def to_dict(self) -> dict:
        return {"q": self.q.to_dict(), "actions": self.actions.to_dict()}

    @classmethod
    def from_dict(cls, d: dict) -> Stage2Stats:
        return cls(AxisStats.from_dict(d["q"]), AxisStats.from_dict(d["actions"]))

    def decode_actions(self, x):
        """Normalised actions (..., 7) back to metres / radians / closedness (gripper clipped to [0, 1])."""
        a = self.actions.denormalize(x)
        a[..., GRIPPER] = a[..., GRIPPER].clip(0.0, 1.0)
        return a


def stage2_stats(ds: Stage2Dataset) -> Stage2Stats:
    """Statistics over the training samples (every sample's q_prev and its c actions)."""
    q, a = Moments(7), Moments(7)
    for e, f in ds.split_index("train"):
        s = sample_arrays(ds, e, f)
        q.add(s["q_prev"])
        a.add(s["actions"])
    qs, acts = q.stats("proprioception"), a.stats("action")
    for st in (qs, acts):
        st.mean[GRIPPER], st.std[GRIPPER] = 0.5, 0.5        # closedness in [0, 1] -> [-1, 1]
    return Stage2Stats(qs, acts)


def make_batch(ds: Stage2Dataset, rows, images: bool = True) -> dict:
    """Torch batch of the samples ``rows`` ((B, 2) episode, f)::

        image (B, 3, H, W) float [0, 1]; instruction list[str]; q_prev (B, 7); actions (B, c, 7)

    ``images=False``: no ``image`` and no frame read (a Predictor on a cached h, ``train/prefix_cache.py``).
    """
    import torch

    from ..model.vlm import images_from_uint8

    rows = np.asarray(rows, int).reshape(-1, 2)               # (B, 2)
    if not len(rows):
        raise BadInput("make_batch needs at least one sample")
    samples = [sample_arrays(ds, e, f) for e, f in rows]
    b = {"instruction": [ds.instructions[e] for e, _ in rows],
         "q_prev": torch.from_numpy(np.stack([s["q_prev"] for s in samples])),      # (B, 7)
         "actions": torch.from_numpy(np.stack([s["actions"] for s in samples]))}    # (B, c, 7)
    if images:
        rgb = np.stack([ds.frames.get(ds.paths[e], ds.seeds[e])[f] for e, f in rows])  # (B, H, W, 3)
        b["image"] = images_from_uint8(rgb)                   # (B, 3, H, W)
    return b


def sample_batch(ds: Stage2Dataset, B: int, rng: np.random.Generator, split: str = "train") -> dict:
    """B samples drawn uniformly from one split."""
    rows = ds.split_index(split)
    if not len(rows):
        raise BadInput(f"no {split} samples in the stage-2 dataset")
    return make_batch(ds, rows[rng.integers(len(rows), size=B)])


def keep_fraction(ds, fraction: float, seed: int | None = None) -> None:
    """Keep ``fraction`` of each task's *training* episodes; validation stays whole. Which: the first by
    episode seed (``seed`` None: every training seed the same subset), or a random subset drawn with the
    training ``seed`` (``Stage2Settings.fresh_subset``: each training seed its own, as a data-efficiency
    curve over seeds needs)."""
    if not 0 < fraction <= 1:
        raise BadInput(f"labeled_fraction must be in (0, 1], got {fraction}")
    if fraction >= 1:
        return
    drop = np.zeros(len(ds.paths), bool)
    for k, instr in enumerate(sorted(set(ds.instructions))):
        train = [e for e in np.argsort(ds.seeds, kind="stable") if ds.instructions[e] == instr and not ds.val_episode[e]]
        if seed is not None:
            train = list(np.random.default_rng([int(seed), k, 7]).permutation(train))
        drop[train[kept_episodes(len(train), fraction):]] = True
    ds.index = ds.index[~drop[ds.index[:, 0]]]


def kept_episodes(n: int, fraction: float) -> int:
    """How many of a task's ``n`` training episodes ``keep_fraction`` keeps: round(fraction x n), at least one."""
    return n if fraction >= 1 else max(1, int(round(fraction * n)))
