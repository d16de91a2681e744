"""Toy problems for learning flow matching (notebook 01 and the demo).

Two toys, small MLPs, trainers, metrics and pictures:

- **Ring of Gaussians** (2D, 8 modes): a multimodal distribution an MLP velocity
  field learns in seconds. Metrics: sliced Wasserstein distance to fresh data,
  fraction of samples near a mode, number of modes covered.
- **Obstacle toy** (multimodal *actions*): a gripper goes from ``START`` to
  ``GOAL`` past a round obstacle whose x-position is the observation ``o``.
  Expert demos pass left or right with equal probability. The action is a
  chunk of ``c`` 2D waypoints, shape (B, c, 2). An MSE regressor predicts the
  mean of the two modes, straight through the obstacle; a flow-matching policy
  samples one mode or the other. Metric: collision rate.

Flow matching itself lives in :mod:`minimotovla.flow`; nothing here redefines it.
"""
from __future__ import annotations

import contextlib
import math
from dataclasses import dataclass

import torch
from torch import nn

from .flow import SIGMA_MIN, euler_sample, flow_matching_loss, sinusoidal_embedding

# ----------------------------------------------------------------------------- ring of Gaussians


@dataclass
class RingToy:
    modes: int = 8        # number of Gaussian modes, evenly spaced on a circle
    radius: float = 2.0   # circle radius
    std: float = 0.15     # standard deviation of each mode


def ring_centers(toy: RingToy) -> torch.Tensor:
    """Mode centres on the circle, shape (modes, 2)."""
    angle = 2 * math.pi * torch.arange(toy.modes) / toy.modes
    return toy.radius * torch.stack([torch.cos(angle), torch.sin(angle)], dim=1)


def sample_ring(n: int, toy: RingToy = RingToy(), generator: torch.Generator | None = None) -> torch.Tensor:
    """n samples of the mixture (equal weights), shape (n, 2)."""
    k = torch.randint(toy.modes, (n,), generator=generator)
    return ring_centers(toy)[k] + toy.std * torch.randn(n, 2, generator=generator)


def exact_ring_velocity(x_tau: torch.Tensor, tau: torch.Tensor, toy: RingToy = RingToy()) -> torch.Tensor:
    """The exact marginal velocity E[u | x_tau] of the ring (a reference for a learned field), (B, 2).

    Given mode k (centre m_k, std s), x_tau and u are jointly Gaussian, with a = 1 - (1 - sigma_min) tau:
        x_tau | k ~ N(tau m_k, (a^2 + tau^2 s^2) I),   Cov(u, x_tau | k) = (tau s^2 - (1 - sigma_min) a) I,
    so E[u | x_tau, k] = m_k + beta (x_tau - tau m_k), beta = (tau s^2 - (1 - sigma_min) a) / (a^2 + tau^2 s^2),
    and the modes are weighted by their posterior w_k(x_tau) (softmax of the Gaussian log-likelihoods).
    """
    m = ring_centers(toy).to(x_tau)  # (K, 2)
    t = tau.to(x_tau)[:, None]  # (B, 1)
    a = 1 - (1 - SIGMA_MIN) * t
    var = a ** 2 + t ** 2 * toy.std ** 2  # (B, 1)
    d2 = ((x_tau[:, None, :] - t[:, None, :] * m[None]) ** 2).sum(-1)  # (B, K)
    Em = torch.softmax(-d2 / (2 * var), dim=1) @ m  # (B, 2) posterior mean of the centre
    beta = (t * toy.std ** 2 - (1 - SIGMA_MIN) * a) / var  # (B, 1)
    return Em + beta * (x_tau - t * Em)


def mode_stats(samples: torch.Tensor, toy: RingToy = RingToy(), k_std: float = 3.0) -> dict:
    """``near``: fraction of samples within k_std std of a mode centre;
    ``modes``: how many modes got at least 1 % of the samples (nearest centre, among the near ones)."""
    d = torch.cdist(samples.double(), ring_centers(toy).double())  # (n, modes)
    dmin, nearest = d.min(dim=1)
    near = dmin < k_std * toy.std
    counts = torch.bincount(nearest[near], minlength=toy.modes)
    return {"near": near.double().mean().item(), "modes": int((counts >= 0.01 * len(samples)).sum())}


def sliced_wasserstein(a: torch.Tensor, b: torch.Tensor, num_projections: int = 256,
                       generator: torch.Generator | None = None) -> float:
    """Sliced Wasserstein-2 distance between two equal-size point sets (n, d):
    sqrt of the mean over random unit directions w of W2^2(<a, w>, <b, w>),
    where 1D W2 pairs the sorted projections."""
    if a.ndim != 2 or a.shape != b.shape:
        raise ValueError(f"a and b must be (n, d) of the same shape, got {tuple(a.shape)} and {tuple(b.shape)}")
    w = torch.randn(a.shape[1], num_projections, generator=generator, dtype=torch.float64)
    w = w / w.norm(dim=0, keepdim=True)  # (d, P) unit directions
    pa, _ = torch.sort(a.double() @ w, dim=0)  # (n, P)
    pb, _ = torch.sort(b.double() @ w, dim=0)
    return ((pa - pb) ** 2).mean().sqrt().item()


# ----------------------------------------------------------------------------- obstacle toy

START = (0.0, -2.0)  # gripper start (x, y)
GOAL = (0.0, 2.0)    # gripper goal (x, y); the obstacle sits halfway, at y = 0


@dataclass
class ObstacleToy:
    c: int = 8             # waypoints per action chunk (the last one is the goal)
    radius: float = 0.6    # obstacle radius
    shift: float = 0.4     # obstacle x ~ U(-shift, shift): the observation o
    clearance: float = 0.25  # minimum expert clearance beyond the radius
    spread: float = 0.4    # expert clearance varies in [clearance, clearance + spread]
    jitter: float = 0.03   # per-waypoint expert noise (std)


def _bump(toy: ObstacleToy) -> tuple[torch.Tensor, torch.Tensor]:
    """Waypoint heights y_k (c,) from START to GOAL, and a bump b_k = sin(pi s_k) that is 0 at both ends."""
    s = torch.arange(1, toy.c + 1) / toy.c
    return START[1] + s * (GOAL[1] - START[1]), torch.sin(math.pi * s)


def obstacle_demos(n: int, toy: ObstacleToy = ObstacleToy(), generator: torch.Generator | None = None,
                   o: torch.Tensor | None = None):
    """n expert demos: observation o (n, 1), action chunk A (n, c, 2), side (n,) in {-1 left, +1 right}.

    x_k = (o + side * w) b_k + noise: the path bends around the obstacle by w,
    w ~ U(radius + clearance, radius + clearance + spread). o ~ U(-shift, shift) unless given.
    """
    if o is None:
        o = toy.shift * (2 * torch.rand(n, 1, generator=generator) - 1)  # (n, 1)
    elif o.shape != (n, 1):
        raise ValueError(f"o must have shape (n, 1) = ({n}, 1), got {tuple(o.shape)}")
    side = 2 * torch.randint(2, (n,), generator=generator).float() - 1  # (n,)
    w = toy.radius + toy.clearance + toy.spread * torch.rand(n, 1, generator=generator)  # (n, 1)
    y, b = _bump(toy)  # (c,), (c,)
    x = (o + side[:, None] * w) * b + toy.jitter * torch.randn(n, toy.c, generator=generator)  # (n, c)
    A = torch.stack([x, y.expand(n, -1)], dim=-1)  # (n, c, 2)
    return o, A, side


def _segment_distance(p: torch.Tensor, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Distance from points p (n, 2) to segments a -> b (n, 2)."""
    ab, ap = b - a, p - a
    t = ((ap * ab).sum(-1) / (ab * ab).sum(-1).clamp_min(1e-12)).clamp(0, 1)
    return (a + t[:, None] * ab - p).norm(dim=-1)


def obstacle_clearance(o: torch.Tensor, A: torch.Tensor) -> torch.Tensor:
    """Smallest distance (n,) from the obstacle centre (o, 0) to the polyline START -> A_1 -> ... -> A_c."""
    if A.ndim != 3 or A.shape[-1] != 2 or o.shape != (A.shape[0], 1):
        raise ValueError(f"expected o (n, 1) and A (n, c, 2), got {tuple(o.shape)} and {tuple(A.shape)}")
    start = torch.tensor(START, dtype=A.dtype).expand(A.shape[0], 1, 2)
    pts = torch.cat([start, A], dim=1)  # (n, c + 1, 2)
    centre = torch.cat([o, torch.zeros_like(o)], dim=1).to(A.dtype)  # (n, 2)
    d = [_segment_distance(centre, pts[:, k], pts[:, k + 1]) for k in range(A.shape[1])]
    return torch.stack(d, dim=1).min(dim=1).values


def collision_rate(o: torch.Tensor, A: torch.Tensor, toy: ObstacleToy = ObstacleToy()) -> float:
    """Fraction of chunks whose path enters the obstacle."""
    return (obstacle_clearance(o, A) < toy.radius).double().mean().item()


def passing_side(o: torch.Tensor, A: torch.Tensor) -> torch.Tensor:
    """-1 (left) or +1 (right): the side of the waypoint nearest y = 0 relative to the obstacle, (n,)."""
    k = A[0, :, 1].abs().argmin()
    return torch.sign(A[:, k, 0] - o[:, 0])


# ----------------------------------------------------------------------------- models


def mlp(d_in: int, d_out: int, hidden: int, depth: int) -> nn.Sequential:
    """depth hidden layers of width ``hidden`` with SiLU (Swish), then a linear output."""
    layers, d = [], d_in
    for _ in range(depth):
        layers += [nn.Linear(d, hidden), nn.SiLU()]
        d = hidden
    return nn.Sequential(*layers, nn.Linear(d, d_out))


class VelocityMLP(nn.Module):
    """v_theta(x_tau, tau, o): an MLP on [x_tau flattened, sinusoidal(tau), o]."""

    def __init__(self, shape: tuple, cond_dim: int = 0, hidden: int = 128, depth: int = 3, time_dim: int = 16):
        super().__init__()
        self.shape, self.cond_dim, self.time_dim = tuple(shape), cond_dim, time_dim
        self.dim = math.prod(self.shape)  # flattened chunk size
        self.net = mlp(self.dim + time_dim + cond_dim, self.dim, hidden, depth)

    def forward(self, x_tau: torch.Tensor, tau: torch.Tensor, o: torch.Tensor | None = None) -> torch.Tensor:
        B = x_tau.shape[0]
        parts = [x_tau.reshape(B, self.dim), sinusoidal_embedding(tau, self.time_dim)]  # (B, dim), (B, time_dim)
        if self.cond_dim:
            if o is None or o.shape != (B, self.cond_dim):
                got = None if o is None else tuple(o.shape)
                raise ValueError(f"o must have shape (B, cond_dim) = ({B}, {self.cond_dim}), got {got}")
            parts.append(o)
        return self.net(torch.cat(parts, dim=1)).reshape(B, *self.shape)  # (B, *shape)


class RegressorMLP(nn.Module):
    """The MSE baseline: a deterministic chunk A = f(o)."""

    def __init__(self, shape: tuple, cond_dim: int, hidden: int = 128, depth: int = 3):
        super().__init__()
        self.shape = tuple(shape)
        self.net = mlp(cond_dim, math.prod(self.shape), hidden, depth)

    def forward(self, o: torch.Tensor) -> torch.Tensor:
        return self.net(o).reshape(o.shape[0], *self.shape)  # (B, *shape)


# ----------------------------------------------------------------------------- training


@dataclass
class TrainConfig:
    steps: int = 2000       # optimiser steps
    batch: int = 256        # samples per step (drawn with replacement from the data set)
    lr: float = 5e-3        # Adam learning rate, cosine-decayed to 0 (chosen on seeds 0-1: 2e-3 underfits the ring)
    dist: str = "beta"      # flow-matching time sampler: "beta" (pi0) or "uniform"
    seed: int = 0           # seeds the minibatches, eps and tau
    progress: bool = False  # show a progress bar
    threads: int | None = 1  # torch CPU threads while training (tiny MLPs run fastest on one; None: leave as is)


@contextlib.contextmanager
def torch_threads(n: int | None):
    """Run the block with ``n`` torch CPU threads, then restore the previous setting.
    Tiny MLPs spend more time synchronising threads than computing, badly so on a busy machine."""
    before = torch.get_num_threads()
    if n:
        torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def _train(model: nn.Module, loss_fn, n_data: int, cfg: TrainConfig) -> list[float]:
    """Adam + cosine decay; ``loss_fn(idx, generator)`` gives the loss on minibatch ``idx``."""
    from tqdm import tqdm  # plain text bars: no ipywidgets needed in notebooks

    g = torch.Generator().manual_seed(cfg.seed)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=cfg.steps)
    losses = []
    with torch_threads(cfg.threads):
        for _ in tqdm(range(cfg.steps), disable=not cfg.progress, leave=False):
            idx = torch.randint(n_data, (cfg.batch,), generator=g)
            loss = loss_fn(idx, g)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
            losses.append(loss.item())
    return losses


def train_flow(model: VelocityMLP, data: torch.Tensor, cfg: TrainConfig = TrainConfig(),
               cond: torch.Tensor | None = None) -> list[float]:
    """Flow matching on a data set (N, *shape), optionally conditioned on cond (N, cond_dim)."""
    def loss_fn(idx, g):
        o = cond[idx] if cond is not None else None
        return flow_matching_loss(lambda x, tau: model(x, tau, o), data[idx], generator=g, dist=cfg.dist)
    return _train(model, loss_fn, len(data), cfg)


def train_regressor(model: RegressorMLP, cond: torch.Tensor, targets: torch.Tensor,
                    cfg: TrainConfig = TrainConfig()) -> list[float]:
    """Plain MSE regression targets (N, *shape) from cond (N, cond_dim)."""
    return _train(model, lambda idx, g: ((model(cond[idx]) - targets[idx]) ** 2).mean(), len(targets), cfg)


@torch.no_grad()
def sample_flow(model: VelocityMLP, n: int, cond: torch.Tensor | None = None, num_steps: int = 10,
                generator: torch.Generator | None = None, return_path: bool = False, threads: int | None = 1):
    """n samples (n, *shape) by Euler integration from noise (see :func:`minimotovla.flow.euler_sample`)."""
    eps = torch.randn(n, *model.shape, generator=generator)
    with torch_threads(threads):
        return euler_sample(lambda x, tau: model(x, tau, cond), eps, num_steps, return_path=return_path)


# ----------------------------------------------------------------------------- pictures


def plot_velocity_field(ax, model, tau: float, lim: float = 3.0, n: int = 13, title: str = "v") -> None:
    """Quiver plot of a 2D field model(x, tau) (B, 2) on an n x n grid."""
    g = torch.linspace(-lim, lim, n)
    X, Y = torch.meshgrid(g, g, indexing="xy")
    pts = torch.stack([X.reshape(-1), Y.reshape(-1)], dim=1)  # (n*n, 2)
    with torch.no_grad():
        v = model(pts, torch.full((len(pts),), float(tau)))
    ax.quiver(pts[:, 0], pts[:, 1], v[:, 0], v[:, 1], v.norm(dim=1), cmap="viridis", angles="xy", width=0.006)
    ax.set(title=f"{title}(x, tau={tau:.1f})", xlim=(-lim, lim), ylim=(-lim, lim), aspect="equal")


def plot_paths(ax, path: torch.Tensor, n_paths: int = 40, lim: float = 3.0) -> None:
    """Sample paths (S + 1, B, 2) from noise (grey) to samples (red)."""
    p = path[:, :n_paths]
    ax.plot(p[..., 0], p[..., 1], color="0.6", lw=0.7)
    ax.scatter(p[0, :, 0], p[0, :, 1], s=8, c="0.3", label="noise (tau=0)")
    ax.scatter(p[-1, :, 0], p[-1, :, 1], s=8, c="tab:red", label="sample (tau=1)")
    ax.set(title="Euler paths", xlim=(-lim, lim), ylim=(-lim, lim), aspect="equal")
    ax.legend(loc="lower right", fontsize=7)


def plot_obstacle(ax, o: float, chunks: torch.Tensor, toy: ObstacleToy = ObstacleToy(),
                  title: str = "", color: str = "tab:blue") -> None:
    """Paths START -> chunks (k, c, 2) around the obstacle at (o, 0); colliding paths in red."""
    from matplotlib.patches import Circle

    ax.add_patch(Circle((o, 0.0), toy.radius, color="0.75", zorder=0))
    hit = obstacle_clearance(torch.full((len(chunks), 1), float(o)), chunks) < toy.radius
    start = torch.tensor(START).expand(len(chunks), 1, 2)
    for path, bad in zip(torch.cat([start, chunks], dim=1), hit):
        ax.plot(path[:, 0], path[:, 1], "-", color="tab:red" if bad else color, alpha=0.6, lw=1)
    ax.plot(*START, "ks")
    ax.plot(*GOAL, "k*", ms=10)
    ax.set(title=title, xlim=(-2.2, 2.2), ylim=(-2.3, 2.3), aspect="equal")
