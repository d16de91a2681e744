"""Stage-1 samples: (image, instruction, current cloud, the next c clouds as changes, mask).

A sample of the 3D Dynamics Predictor (docs/method.md, section 7), in the paper's names::

    image I_t            (3, H, W) float in [0, 1]     the frame f of the episode
    instruction l        str
    p_{t-1}              (n, 3) camera frame, metres   the cloud at frame f (the state seen with I_t)
    dp_{t-1}             (n, 3)                        its last change p_{t-1} - p_{t-2}: frame f minus f-1,
                                                       0 where either is untracked (and at f = 0)
    target               (c, n, 3)                     p_{t+k} - p_{t-1}, k = 0..c-1: frames f+1..f+c minus frame f
    mask                 (c, n) bool                   valid at frame f AND at frame f+1+k

**The state** the Predictor reads is the cloud *and its last change* (:func:`point_state`),
a deviation from the paper's p_{t-1} alone (docs/deviations.md, "The state"): one frame does not
tell whether the hand is moving or pausing between moves, and the last change does.

**Alignment.** The paper's p_{t-1} is the state observed together with the image I_t
(its index counts the last completed step), so both come from the same frame f; the c
targets are the next c frames. Stage 2 (``datasets/stage2.py``) uses the same alignment
with q_{t-1} and the actions. Frames f run over 0..T-1-c (every target frame exists).

**Where samples come from.** A lifted dataset folder (``lifting/cli.py``:
``lifted/<preset>/<dataset>/<variant>``, its ``manifest.json`` rows) and the episode
folder it was lifted from (``datasets/<preset>/<dataset>``). The episode of a cloud is
``episode_dir / row["file"]`` (the name lifting used, checked by ``read_manifest``), never a
path stored inside a file (``extra["episode_path"]`` is ignored). A cloud lifted with
several query frames (``LiftConfig.n_queries`` = k) holds k blocks of n points; a sample at
frame f uses the block whose query frame is nearest to the middle of its window, f + c/2
(ties: the earlier), so every sample is read near a query frame, where tracks are good.

**Skipped samples.** A sample whose current cloud has fewer than ``min_valid * n`` valid
points (default a quarter) is not in the index: with most points lost, the state token is
mostly hold-filled coordinates and the targets mostly masked.

**Pace** (``Stage1Config.pace``, default 1: the frames as recorded). A sample reads its clouds at
times f, f + pace, ..., f + c pace and its last change from f - pace, linearly interpolated between the two
frames around each time (valid where both are): ``pace = 1.5`` plays a video 1.5 times faster, so a hand that
takes about 1.5x the robot's steps for the same task (``results/transfer/README.md``) moves at the gripper's
pace. The image stays frame f. An extension for the embodiment gap, not the paper (docs/deviations.md).

**io.** ``"points"`` gives 3D clouds (n, 3) and changes in metres; ``"tracks2d"`` gives the
pixel tracks ``DynamicPointCloud.tracks_2d`` (n, 2) and their changes in pixels (the 2D
ablation). The lifted variants of the other ablations (``points-32``: n = 32, ``grid``)
are simply other lifted folders.

**Normalisation** (:func:`stage1_stats`): per-axis mean and std of the target changes
(over mask-True entries), of the current cloud (over its valid points) and of its last change
(where tracked), on the training split only; ``Stage1Stats.to_dict`` stores them with a checkpoint.

**Mixing R and R+H** (:class:`Stage1Sampler`): each batch element first draws a dataset
with probability weight / sum of weights (1:1 by default), then a sample of that dataset
uniformly.

**Motion onset** (:func:`onset_frame`, ``Stage1Sampler(onset_share=...)``). An episode's motion
starts once: the first frame whose points are ``ONSET_MM`` from where they began. Before it and
just after it, the points' past says nothing about where they go; only the image and the words
can. Those are a few samples of an episode's 20-50, so a model trained on uniform draws can do
well while reading the words hardly at all (``results/instruction/``). With an
``onset_share`` s, each element of a batch is drawn with probability s among its dataset's
*early* samples (frames up to ``onset + 1``: the rest before the motion and its first steps),
and uniformly otherwise. An extension, not the paper (docs/deviations.md).

**Boxes** (``datasets/boxes.py: add_centres``, ``train --stage 1 --stage1-boxes``). Where the instruction's object and
target are in the image, g_t = [cy_obj, cx_obj, cy_target, cx_target] (``sim/boxes.py``, the simulator's
projection of their true centres: what stage 0's detector is trained to say), joins every point's state
as the way from the point's own pixel (y_i, x_i) (its track, as a fraction of the image) to each::

    state[i] = [p_{t-1, i}, p_{t-1, i} - p_{t-2, i}, (g_t - [y_i, x_i, y_i, x_i]) / 0.25]    (B, n, 2 D + 4)

(0 for an untracked point), so the words reach the Predictor as a direction as well as through h: at
motion onset the hand goes towards the object the instruction names. The first form, g_t itself beside
every point, left the direction to be computed through the camera's projection and was less sensitive
to the words (``results/instruction/``). A swapped instruction brings its own boxes
(``train/offline.py: score_stage1``). An extension, not the paper (docs/deviations.md); stage 2 then reads
the same g beside q (``train/grounding.py``).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..utils import BadInput, check_float, check_int
from .episode import read_manifest
from .pointcloud import load_pointcloud
from .split import AxisStats, FrameCache, Moments, check_split, episode_split

IOS = ("points", "tracks2d")
ONSET_MM = 5.0  # an embodiment has started moving once its points are this far (mean) from frame 0
EARLY_AFTER = 2  # the early samples of an episode: frames f < onset + EARLY_AFTER (its start, the onset, one more)


@dataclass(frozen=True)
class Stage1Config:
    """How stage-1 samples are cut from lifted clouds."""

    c: int = 4                     # chunk length: future clouds per sample (paper: 4)
    io: str = "points"             # "points": 3D clouds (n, 3) in metres; "tracks2d": pixel tracks (n, 2) (ablation)
    min_valid: float = 0.25        # skip a sample whose current cloud has fewer valid points than this fraction of n
    val_fraction: float = 0.1      # share of each task's episodes held out for validation (whole episodes)
    split_seed: int = 0            # seed of the episode split (datasets/split.py)
    cache_episodes: int = 64       # RGB videos of this many episodes kept in memory by the batch function
    pace: float = 1.0              # recorded frames per step of a sample: 1 as recorded, 1.5 plays 1.5x faster
    per_task: int | None = None    # read the first this many episodes (by seed) of each task (None: all)
    leave_out: tuple = ()          # tasks whose episodes are not read (the leave-task-out control)
    total: int | None = None       # instead of per_task: this many in all, as evenly over the tasks as they allow

    def validate(self) -> Stage1Config:
        check_int("c", self.c, 1, 64)
        if self.io not in IOS:
            raise BadInput(f"io must be one of {IOS}, got {self.io!r}")
        check_float("min_valid", self.min_valid, -1e-12, 1.0)
        check_float("val_fraction", self.val_fraction, -1e-12, 0.9)
        check_int("split_seed", self.split_seed, 0, 2**32 - 1)
        check_int("cache_episodes", self.cache_episodes, 1, 100_000)
        check_float("pace", self.pace, 0.1, 8.0)
        for name in ("per_task", "total"):
            if getattr(self, name) is not None:
                check_int(name, getattr(self, name), 1, 10_000_000)
        return self


@dataclass
class Stage1Dataset:
    """Every valid sample of one lifted dataset folder."""

    name: str                 # dataset name (e.g. "unlabeled", "human")
    cfg: Stage1Config         # the settings the index was cut with
    clouds: list              # DynamicPointCloud per kept episode
    episode_paths: list       # Path of each cloud's source episode
    val_episode: np.ndarray   # (E,) bool: the episode is in the validation split
    index: np.ndarray         # (S, 3) int: (episode, frame f, block) of every valid sample
    frames: FrameCache = field(repr=False, default=None)
    centres: list | None = field(repr=False, default=None)  # boxes: (T, J, 2) object centres per episode
    image_sizes: list | None = field(repr=False, default=None)  # boxes: (H, W) of each episode's images
    box_state: bool = False   # the samples carry g, the instruction's box centres (module docstring, "Boxes")

    def split_index(self, split: str) -> np.ndarray:
        """(S_split, 3) the samples of the train or val episodes."""
        val = self.val_episode[self.index[:, 0]] if len(self.index) else np.zeros(0, bool)
        return self.index[val if check_split(split) == "val" else ~val]


def load_stage1(lifted_dir, episode_dir, cfg: Stage1Config | None = None, name: str | None = None) -> Stage1Dataset:
    """The stage-1 dataset of a lifted folder and the episode folder it was lifted from."""
    cfg = (cfg or Stage1Config()).validate()
    lifted_dir, episode_dir = Path(lifted_dir), Path(episode_dir)
    rows = select_episodes(read_manifest(lifted_dir), cfg.per_task, cfg.leave_out, cfg.total)  # inside lifted_dir
    read_manifest(episode_dir)                              # the episode folder is a dataset too
    clouds, paths = [], []
    for row in rows:
        clouds.append(load_pointcloud(lifted_dir / row["file"]))
        paths.append(episode_dir / row["file"])             # same plain name, checked by read_manifest above
    val = episode_split([pc.seed for pc in clouds], [pc.task for pc in clouds], cfg.val_fraction, cfg.split_seed)
    index = [sample_index(pc, cfg, e) for e, pc in enumerate(clouds)]
    index = np.concatenate(index) if index else np.zeros((0, 3), int)
    return Stage1Dataset(name or lifted_dir.parent.name, cfg, clouds, paths, val, index, FrameCache(cfg.cache_episodes))


def select_episodes(rows: list[dict], per_task: int | None = None, leave_out=(), total: int | None = None) -> list[dict]:
    """The manifest rows a stage-1 dataset reads: none of the tasks in ``leave_out``, and of each other task the
    first ``per_task`` by seed (None: all), in manifest order; or ``total`` in all, spread as evenly as the tasks
    allow (:func:`spread`). Too few episodes is an error: the comparison it was asked for (as many videos as
    another row) would not hold."""
    kept = [r for r in rows if r.get("task") not in set(leave_out)]
    if per_task is None and total is None:
        return kept
    by_task: dict = {}
    for r in kept:
        by_task.setdefault(r.get("task"), []).append(r)
    have = {t: len(v) for t, v in by_task.items()}
    take = dict.fromkeys(have, per_task) if total is None else spread(total, have)
    short = {t: n for t, n in have.items() if n < take[t]}
    if short:
        raise BadInput(f"stage 1 asks for {per_task or total} episodes {'per task' if total is None else 'in all'}, "
                       "the dataset has fewer of " + ", ".join(f"{t} ({n})" for t, n in sorted(short.items())))
    first = {id(r) for t, v in by_task.items() for r in sorted(v, key=lambda r: r.get("seed", 0))[:take[t]]}
    return [r for r in kept if id(r) in first]


def spread(total: int, have: dict) -> dict:
    """Episodes to take of each task, ``total`` in all: an equal share each, a task with fewer gives what it has and
    the others share the rest (filled from the smallest up; the remainder to the first tasks). More than all of
    them hold: every task's share of ``total`` (an error for the caller)."""
    take, left, tasks = {}, int(total), sorted(have, key=lambda t: (have[t], t))
    for i, t in enumerate(tasks):
        take[t] = min(have[t], left // (len(tasks) - i))
        left -= take[t]
    for t in sorted(have):                                  # what equal shares left over: one more each
        extra = min(left, have[t] - take[t], 1)
        take[t], left = take[t] + extra, left - extra
    if left:
        return dict.fromkeys(have, -(-total // len(have)))
    return take


def blocks(pc) -> tuple[np.ndarray, int]:
    """(query frame of each block (k,), points per block n) of a lifted cloud."""
    qf = pc.point_query_frames()                            # (k n,)
    k = len(pc.extra.get("query_frames") or [pc.query_frame])
    return qf[:: pc.n // k], pc.n // k


def sample_index(pc, cfg: Stage1Config, episode: int = 0) -> np.ndarray:
    """(S, 3) int rows (episode, f, block) of the valid samples of one cloud (module docstring)."""
    qf, n = blocks(pc)
    f = np.arange(max(int(np.floor(pc.T - 1 - cfg.c * cfg.pace + 1e-9)) + 1, 0))  # (F,) frames whose c future times exist
    block = np.argmin(np.abs(qf[None, :] - (f[:, None] + cfg.c * cfg.pace / 2)), axis=1)  # (F,) nearest query frame
    valid = pc.valid.reshape(pc.T, len(qf), n)              # (T, k, n)
    n_valid = valid[f, block].sum(-1) if len(f) else np.zeros(0)  # (F,) valid points of the current cloud
    keep = n_valid >= cfg.min_valid * n
    return np.stack([np.full(keep.sum(), episode), f[keep], block[keep]], axis=1).astype(int)


def onset_frame(pc, truth: bool = True) -> int | None:
    """The first frame whose points are ``ONSET_MM`` from frame 0, mean over the points tracked in both; None if
    the embodiment never moves that far. ``truth``: the simulator's points where the cloud has them (the probe's
    reference); False: the lifted points only (what training may use)."""
    gt = truth and pc.points_gt is not None
    p = pc.points_gt if gt else pc.points                                    # (T, n, 3)
    both = np.ones(pc.valid.shape, bool) if gt else pc.valid & pc.valid[:1]  # (T, n)
    d = np.array([np.linalg.norm(p[t][both[t]] - p[0][both[t]], axis=-1).mean() if both[t].any() else 0.0
                  for t in range(pc.T)])                                    # (T,) mean distance from frame 0, m
    moved = np.flatnonzero(1000 * d > ONSET_MM)
    return int(moved[0]) if len(moved) else None


def early_samples(ds: Stage1Dataset, rows: np.ndarray) -> np.ndarray:
    """(len(rows),) bool: the sample is at or before its episode's motion onset (frames f < onset + EARLY_AFTER,
    the lifted points' onset; an episode that never moves has none)."""
    onset = {e: onset_frame(ds.clouds[e], truth=False) for e in np.unique(rows[:, 0])} if len(rows) else {}
    return np.array([onset[e] is not None and f < onset[e] + EARLY_AFTER for e, f, _ in rows], bool)


def sample_arrays(ds: Stage1Dataset, e: int, f: int, b: int) -> dict:
    """One sample as numpy arrays: p_prev (n, D), target (c, n, D), mask (c, n), valid_prev (n,),
    dp_prev (n, D) the last change p_f - p_{f-1} (0 where untracked), valid_dp (n,). With a pace the
    times f + pace (k + 1) and f - pace (module docstring, "Pace")."""
    pc, c, pace = ds.clouds[e], ds.cfg.c, ds.cfg.pace
    _, n = blocks(pc)
    p = pc.points if ds.cfg.io == "points" else pc.tracks_2d  # (T, k n, D)
    p = p[:, b * n:(b + 1) * n].astype(np.float32)           # (T, n, D): this block
    v = pc.valid[:, b * n:(b + 1) * n]                       # (T, n)
    p_next, v_next = at_times(p, v, f + pace * np.arange(1, c + 1))  # (c, n, D), (c, n): times f + pace (k+1)
    mask = v[f][None] & v_next                               # (c, n): valid at f and at f + pace (k+1)
    target = (p_next - p[f][None]) * mask[..., None]         # (c, n, D); masked entries are 0
    p_last, v_last = at_times(p, v, np.array([max(f - pace, 0.0)]))  # (1, n, D), (1, n): time f - pace
    valid_dp = v[f] & v_last[0] & (f - pace >= -1e-9)        # (n,): tracked at f - pace and at f (none before 0)
    dp = (p[f] - p_last[0]) * valid_dp[:, None]              # (n, D): the last change, 0 where untracked
    return {"p_prev": p[f], "target": target, "mask": mask, "valid_prev": v[f], "dp_prev": dp, "valid_dp": valid_dp}


def at_times(p: np.ndarray, v: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Points at fractional frame times ``t`` (K,): linear between frames floor(t) and floor(t) + 1, valid where
    both are (where t is a whole frame, that frame alone): ((K, n, D), (K, n)). ``p`` (T, n, D), ``v`` (T, n)."""
    i0 = np.floor(t + 1e-9).astype(int)                      # (K,) the frame at or before each time
    a = np.clip(t - i0, 0.0, 1.0).astype(np.float32)         # (K,) how far towards the next frame
    i1 = np.minimum(i0 + (a > 1e-6), len(p) - 1)             # (K,) the next frame (itself for a whole frame)
    pts = (1 - a)[:, None, None] * p[i0] + a[:, None, None] * p[i1]  # (K, n, D)
    return pts, v[i0] & v[i1]


@dataclass
class Stage1Stats:
    """Normalisation of stage 1, from the training split."""

    changes: AxisStats  # per-axis mean/std of the target changes p_{t+k} - p_{t-1} (mask-True entries)
    p_prev: AxisStats   # per-axis mean/std of the current cloud p_{t-1} (its valid points)
    dp_prev: AxisStats  # per-axis mean/std of the last change p_{t-1} - p_{t-2} (points tracked at both)
    io: str = "points"  # which io they were computed for

    def to_dict(self) -> dict:
        return {"changes": self.changes.to_dict(), "p_prev": self.p_prev.to_dict(),
                "dp_prev": self.dp_prev.to_dict(), "io": self.io}

    @classmethod
    def from_dict(cls, d: dict) -> Stage1Stats:
        if "dp_prev" not in d:
            raise BadInput("stage-1 statistics without the last change dp_prev: a checkpoint from before the "
                           "state held it (docs/deviations.md, 'The state'); train it again")
        return cls(AxisStats.from_dict(d["changes"]), AxisStats.from_dict(d["p_prev"]),
                   AxisStats.from_dict(d["dp_prev"]), d["io"])


def stage1_stats(datasets) -> Stage1Stats:
    """Statistics over the training samples of one or several Stage1Datasets."""
    datasets = [datasets] if isinstance(datasets, Stage1Dataset) else list(datasets)
    D = 3 if datasets[0].cfg.io == "points" else 2
    changes, prev, dprev = Moments(D), Moments(D), Moments(D)
    for ds in datasets:
        for e, f, b in ds.split_index("train"):
            s = sample_arrays(ds, e, f, b)
            changes.add(s["target"][s["mask"]])              # (N, D)
            prev.add(s["p_prev"][s["valid_prev"]])           # (N', D)
            dprev.add(s["dp_prev"][s["valid_dp"]])           # (N'', D)
    return Stage1Stats(changes.stats("target change"), prev.stats("current cloud"), dprev.stats("last change"),
                       datasets[0].cfg.io)


def point_state(stats: Stage1Stats, b: dict):
    """The Predictor's state of a batch (:func:`make_batch`): each point's normalised position and last
    change, an untracked entry at 0: (B, n, 2 D) = [p_{t-1}, p_{t-1} - p_{t-2}]; with boxes (``b["g"]`` and
    ``b["uv"]``, module docstring) the way from each point's pixel to the boxes beside it: (B, n, 2 D + 4)."""
    import torch

    p = stats.p_prev.normalize(b["p_prev"]) * b["valid_prev"][..., None]     # (B, n, D)
    dp = stats.dp_prev.normalize(b["dp_prev"]) * b["valid_dp"][..., None]    # (B, n, D)
    parts = [p, dp]
    if "g" in b:                                                            # boxes (module docstring)
        from ..sim.boxes import SCALE

        B, n = p.shape[:2]
        way = b["g"].view(B, 1, 2, 2).to(p.dtype) - b["uv"][:, :, None, :].to(p.dtype)  # (B, n, 2, 2)
        parts.append(way.reshape(B, n, 4) / SCALE * b["valid_prev"][..., None])       # (B, n, 4)
    return torch.cat(parts, -1)                                             # (B, n, 2 D [+ 4])


def make_batch(ds: Stage1Dataset, rows, images: bool = True) -> dict:
    """Torch batch of the samples ``rows`` ((B, 3) episode, f, block) of ``ds``::

        image (B, 3, H, W) float [0, 1]; instruction list[str]; p_prev, dp_prev (B, n, D);
        target (B, c, n, D); mask (B, c, n) bool; valid_prev, valid_dp (B, n) bool; D = 3 (points) or 2 (tracks2d);
        with boxes (``ds.box_state``) g (B, 4) and uv (B, n, 2), the points' pixels [y, x] in [0, 1]

    ``images=False``: without the image (the Predictor reads a cached h, ``train/prefix_cache.py``).
    """
    import torch

    from ..model.vlm import images_from_uint8

    rows = np.asarray(rows, int).reshape(-1, 3)               # (B, 3)
    samples = [sample_arrays(ds, e, f, b) for e, f, b in rows]
    out = {k: torch.from_numpy(np.stack([s[k] for s in samples])) for k in samples[0]} if samples else {}
    if images:
        rgb = np.stack([ds.frames.get(ds.episode_paths[e], ds.clouds[e].seed)[f] for e, f, _ in rows])  # (B, H, W, 3)
        out["image"] = images_from_uint8(rgb)                  # (B, 3, H, W)
    out["instruction"] = [ds.clouds[e].instruction for e, _, _ in rows]
    out["dataset"] = [ds.name] * len(rows)
    if ds.box_state:                                             # boxes (module docstring)
        from .boxes import box_batch, point_pixels

        out["g"] = box_batch(ds, rows)                            # (B, 4)
        out["uv"] = torch.from_numpy(np.stack([point_pixels(ds, e, f, b, blocks(ds.clouds[e])[1])
                                               for e, f, b in rows]))                 # (B, n, 2)
    return out


class Stage1Sampler:
    """Random batches over several stage-1 datasets, each element's dataset drawn by weight."""

    def __init__(self, datasets: list, weights=None, split: str = "train", onset_share: float = 0.0):
        self.datasets, self.split = list(datasets), check_split(split)
        self.onset_share = check_float("onset_share", onset_share, -1e-12, 1.0)  # module docstring, "Motion onset"
        w = np.ones(len(self.datasets)) if weights is None else np.asarray(weights, float)
        if len(w) != len(self.datasets) or not np.all(np.isfinite(w)) or w.min() < 0 or w.sum() <= 0:
            raise BadInput(f"weights must be one non-negative number per dataset with a positive sum, got {weights}")
        self.p = w / w.sum()                                        # (N,) probability of each dataset
        self.rows = [ds.split_index(split) for ds in self.datasets]
        empty = [ds.name for ds, r, p in zip(self.datasets, self.rows, self.p) if len(r) == 0 and p > 0]
        if empty:
            raise BadInput(f"no {split} samples in datasets {empty}")
        # positions (in each dataset's rows) of its early samples: drawn with probability onset_share
        self.early = [np.flatnonzero(early_samples(ds, r)) if self.onset_share > 0 else np.zeros(0, int)
                      for ds, r in zip(self.datasets, self.rows)]

    def draw(self, B: int, rng: np.random.Generator) -> list:
        """(dataset index, sample row) for B elements."""
        return [(d, self.rows[d][i]) for d, i in self.draw_index(B, rng)]

    def draw_index(self, B: int, rng: np.random.Generator) -> list:
        """(dataset index, position in that dataset's ``rows``) for B elements: the draw of :meth:`draw`."""
        which = rng.choice(len(self.datasets), size=B, p=self.p)   # (B,)
        if self.onset_share <= 0:                                  # uniform within a dataset (the paper's draw)
            return [(int(d), int(rng.integers(len(self.rows[d])))) for d in which]
        out = []
        for d in which:
            early = self.early[d]
            if len(early) and rng.random() < self.onset_share:
                out.append((int(d), int(early[rng.integers(len(early))])))
            else:
                out.append((int(d), int(rng.integers(len(self.rows[d])))))
        return out

    def offsets(self) -> np.ndarray:
        """(N + 1,) where each dataset's rows start in the concatenation of all of them (the prefix cache's order)."""
        return np.concatenate([[0], np.cumsum([len(r) for r in self.rows])]).astype(int)

    def batch(self, B: int, rng: np.random.Generator) -> dict:
        """One batch of B samples (as :func:`make_batch`, datasets mixed by weight)."""
        import torch

        parts = [make_batch(self.datasets[d], [row]) for d, row in self.draw(B, rng)]
        out = {k: torch.cat([p[k] for p in parts]) for k in parts[0] if k not in ("instruction", "dataset")}
        out["instruction"] = [s for p in parts for s in p["instruction"]]
        out["dataset"] = [s for p in parts for s in p["dataset"]]
        return out
