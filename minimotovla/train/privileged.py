"""The privileged policy: the stage-2 recipe with the true object positions instead of the image.

What the labeled data gives when perception is solved (the experiment's reference row).
A small MLP is trained by the same flow matching as stage 2 (chunk c = 4, Beta tau, AdamW
with weight decay 0, warm-up then constant learning rate, gradient clip 1.0, 10 Euler
steps at inference, the same normalisation of q and actions) on the same labeled demos,
conditioned on::

    s = [ q_{t-1} (7) ; position of the task's object (3) ; of its target (3, zeros if none) ;
          one-hot task id (7) ]                   positions in the robot base frame, metres

    v_theta(x_tau, tau | s) = MLP([s_norm ; x_tau (c*7) ; sinusoid(tau) (64)])

read from the simulator (the episode's ``body_pos`` in training, ``obs["world"]`` in rollouts).
It is not a MotoVLA: no VLM, no language; it sees the object the task names, which is what
the probes found decides success here (docs/deviations.md).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn

from .. import flow
from ..datasets.episode import load_episode, read_manifest
from ..datasets.split import AxisStats, Moments, episode_split
from ..datasets.stage2 import GRIPPER, Stage2Stats
from ..sim import TASKS
from ..sim.scene import BASE_POS
from ..utils import BadInput, atomic_path, git_revision
from .loop import LoopSettings, lr_at

TASK_NAMES = list(TASKS)
FEATURES = 7 + 3 + 3 + len(TASK_NAMES)
PRIVILEGED = {"tiny": LoopSettings(steps=20, batch=16, lr=1e-3, warmup=5, val_every=10, val_samples=16),
              "smoke": LoopSettings(steps=20, batch=16, lr=1e-3, warmup=5, val_every=10, val_samples=16),
              # 12000 x 64: validation rollouts (12 per in-domain task, seed 0) gave 31 % in-domain at 3000 x 32,
              # 44 % at 4000 x 64 (the setting until 2026-12-15) and 77 % here; about 35 s on 2 cores
              "classroom": LoopSettings(steps=12000, batch=64, lr=1e-3, warmup=200, val_every=250, val_samples=512)}


def features(q, task: str, obj_pos, target_pos) -> np.ndarray:
    """s of the module docstring, (20,)."""
    onehot = np.eye(len(TASK_NAMES))[TASK_NAMES.index(task)]
    tgt = np.zeros(3) if target_pos is None else np.asarray(target_pos) - BASE_POS
    return np.concatenate([q, np.asarray(obj_pos) - BASE_POS, tgt, onehot]).astype(np.float32)


class FlowMLP(nn.Module):
    def __init__(self, c: int = 4, width: int = 256):
        super().__init__()
        self.c = c
        self.net = nn.Sequential(nn.Linear(FEATURES + c * 7 + 64, width), nn.SiLU(), nn.Linear(width, width), nn.SiLU(),
                                 nn.Linear(width, width), nn.SiLU(), nn.Linear(width, c * 7))

    def forward(self, s, x_tau, tau):
        t = flow.sinusoidal_embedding(tau, 64)                                     # (B, 64)
        return self.net(torch.cat([s, x_tau.flatten(1), t], 1)).view(-1, self.c, 7)


def load_demos(episode_dir, c: int = 4):
    """(features (N, 20), actions (N, c, 7), is_val (N,), seeds) of every labeled sample."""
    S, A, ep_ids, seeds, tasks = [], [], [], [], []
    for e, row in enumerate(read_manifest(Path(episode_dir))):
        ep = load_episode(Path(episode_dir) / row["file"])
        task = TASKS[ep.task]
        io, it = ep.body_names.index(task.obj), ep.body_names.index(task.target) if task.target else None
        for f in range(len(ep.q) - c):
            S.append(features(ep.q[f], ep.task, ep.body_pos[f, io], None if it is None else ep.body_pos[f, it]))
            A.append(ep.actions[f:f + c])
            ep_ids.append(e)
        seeds.append(ep.seed), tasks.append(ep.task)
    if not S:
        raise BadInput(f"no labeled samples in {episode_dir}")
    val = episode_split(seeds, tasks)[np.array(ep_ids)]
    return np.stack(S), np.stack(A).astype(np.float32), val, seeds


@dataclass
class PrivilegedStats:
    s: AxisStats          # features
    actions: Stage2Stats  # q (unused) and actions, as stage 2


def _stats(S, A) -> PrivilegedStats:
    ms, ma = Moments(FEATURES), Moments(7)
    ms.add(S), ma.add(A)
    s, a = ms.stats("features"), ma.stats("action")
    s.mean[13:], s.std[13:] = 0.0, 1.0                                             # the one-hot stays as is
    a.mean[GRIPPER], a.std[GRIPPER] = 0.5, 0.5
    return PrivilegedStats(s, Stage2Stats(a, a))


def train_privileged(episode_dir, out_path, st: LoopSettings, seed: int = 0) -> dict:
    """Train the MLP flow policy; save ``out_path`` (weights of the lowest validation loss)."""
    torch.manual_seed(seed)
    S, A, val, seeds = load_demos(episode_dir)
    stats = _stats(S[~val], A[~val].reshape(-1, 7))
    s_t = torch.from_numpy(stats.s.normalize(S).astype(np.float32))
    x_t = stats.actions.actions.normalize(torch.from_numpy(A))
    tr, va = np.flatnonzero(~val), np.flatnonzero(val)[:st.val_samples]
    model, rng = FlowMLP(), np.random.default_rng(seed)
    opt = torch.optim.AdamW(model.parameters(), lr=st.lr, weight_decay=0.0)
    g = torch.Generator().manual_seed(seed + 1)
    eps_v, tau_v = torch.randn(len(va), 4, 7, generator=g), flow.sample_tau(len(va), g)
    best, best_val, hist = None, float("inf"), {"loss": [], "val_step": [], "val_loss": []}
    for step in range(st.steps):
        for grp in opt.param_groups:
            grp["lr"] = lr_at(step, st.lr, st.warmup)
        i = tr[rng.integers(len(tr), size=st.batch)]
        loss = flow.flow_matching_loss(lambda x, tau: model(s_t[i], x, tau), x_t[i], generator=g)
        opt.zero_grad(), loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        hist["loss"].append(float(loss.detach()))
        if (step + 1) % st.val_every == 0 or step + 1 == st.steps:
            with torch.no_grad():
                v = float(flow.flow_matching_loss(lambda x, tau: model(s_t[va], x, tau), x_t[va], eps_v, tau_v))
            hist["val_step"].append(step + 1), hist["val_loss"].append(v)
            if v < best_val:
                best_val, best = v, {k: t.clone() for k, t in model.state_dict().items()}
    ckpt = {"policy_kind": "privileged", "model": best, "s": stats.s.to_dict(), "actions": stats.actions.to_dict(),
            "seeds": [int(x) for x in seeds], "history": hist, "best_val": best_val, "seed": seed,
            "settings": st.to_dict(), "git_revision": git_revision()}
    with atomic_path(out_path) as tmp:
        torch.save(ckpt, tmp)
    return ckpt


class PrivilegedPolicy:
    """Reads the true object positions from ``obs["world"]`` (evaluator Policy interface).

    ``noise_mm`` > 0 stands in for a perception error: at each episode's start every position the
    policy reads (the task's object and its target) gets its own horizontal offset, x and y drawn
    from N(0, noise_mm^2) by a generator seeded with the episode seed, kept for the whole episode
    (an object seen in the wrong place stays there); heights stay true (the objects rest on the
    table). ``evaluate/noise.py`` sweeps it: how precise must perception be for this data?"""

    name = "privileged (object poses)"

    def __init__(self, path, steps: int = 10, noise_mm: float = 0.0):
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
        self.model = FlowMLP()
        self.model.load_state_dict(ckpt["model"])
        self.model.eval()
        self.s, self.stats = AxisStats.from_dict(ckpt["s"]), Stage2Stats.from_dict(ckpt["actions"])
        self.used_seeds, self.steps = set(ckpt["seeds"]), steps
        self.noise_mm = check_noise_mm(noise_mm)
        if self.noise_mm:
            self.name = f"privileged, {self.noise_mm:g} mm position error"

    def reset(self, world, seed: int) -> None:
        self.gen = torch.Generator().manual_seed(int(seed))
        offsets = np.random.default_rng([int(seed), NOISE_STREAM]).normal(0.0, self.noise_mm / 1000, (2, 2))
        self.offset = np.concatenate([offsets, np.zeros((2, 1))], 1)                 # (object | target, xyz) metres

    @torch.no_grad()
    def act(self, obs: dict) -> np.ndarray:
        world, task = obs["world"], obs["world"].task
        obj = world.body_pose(task.obj)[0] + self.offset[0]
        tgt = world.body_pose(task.target)[0] + self.offset[1] if task.target else None
        s = torch.from_numpy(self.s.normalize(features(obs["q"], task.name, obj, tgt)))[None]
        noise = torch.randn(1, 4, 7, generator=self.gen)
        x = flow.euler_sample(lambda x, tau: self.model(s.float(), x, tau), noise, num_steps=self.steps)
        return self.stats.decode_actions(x[0].double()).numpy()                   # (c, 7)


NOISE_STREAM = 4242  # second key of the offsets' generator, so they do not repeat the flow noise's draws
MAX_NOISE_MM = 1000.0


def check_noise_mm(noise_mm) -> float:
    """``noise_mm`` as a float in [0, MAX_NOISE_MM] (BadInput otherwise)."""
    try:
        v = float(noise_mm)
    except (TypeError, ValueError):
        raise BadInput(f"position noise must be a number of millimetres, got {noise_mm!r}") from None
    if not 0 <= v <= MAX_NOISE_MM:   # also refuses NaN
        raise BadInput(f"position noise must be in [0, {MAX_NOISE_MM:g}] mm, got {noise_mm!r}")
    return v
