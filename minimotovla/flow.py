"""Flow matching: noisy sample, target velocity, loss, time sampling, Euler sampler.

Convention (the paper's, used everywhere in this project)
---------------------------------------------------------
Time ``tau`` runs from **0 = noise** to **1 = data**. With data ``x`` (a chunk of
any shape, batch first), noise ``eps ~ N(0, I)`` of the same shape and
``sigma_min = 0.001`` (Lipman et al., "Flow Matching for Generative Modeling")::

    noisy sample    x_tau = (1 - (1 - sigma_min) tau) eps + tau x
    target          u     = d x_tau / d tau = x - (1 - sigma_min) eps
    loss            L     = E || v_theta(x_tau, tau, o) - u ||^2
    time sampling   tau   = (1 - sigma_min)(1 - z),   z ~ Beta(1.5, 1)   (pi0)
    inference       x_0 = eps,  x_{tau + dt} = x_tau + dt v_theta(x_tau, tau, o),
                    Euler from tau = 0 to 1 with dt = 0.1 (10 steps)

``z ~ Beta(1.5, 1)`` piles up near 1, so ``tau`` piles up near 0: training
spends more time on the noisy end, where a well-conditioned predictor has the
most to decide (pi0's argument; its density is 0 at tau = 1, and notebook 01
measures that this hurts on an unconditional 2D toy with sharp modes).
Its CDF is ``P(z <= a) = a^1.5``, hence ``P(tau <= t) = 1 - (1 - t / (1 -
sigma_min))^1.5`` on ``[0, 1 - sigma_min]`` (:func:`tau_cdf`).

Mapping to openpi and LeRobot (same method, time reversed)
----------------------------------------------------------
openpi's pi0 and LeRobot's pi0 write time ``t`` with **t = 1 = noise**::

    x_t = t eps + (1 - t) x,   target u_t = eps - x,   integrate t: 1 -> 0, dt = -0.1
    t   = 0.001 + 0.999 z,     z ~ Beta(1.5, 1)

So ``t = 1 - tau`` and their target is ``eps - x = -u`` (their sigma_min is 0;
ours shifts the noise coefficient by 0.001). Their time sampler is exactly
ours: ``1 - tau = 1 - 0.999 (1 - z) = 0.001 + 0.999 z``. A velocity network
trained in one convention serves the other as ``v_ours(x, tau) = -v_theirs(x, 1 - tau)``
(exact for sigma_min = 0; with ours the paths differ by 0.001 of the noise).

Shapes
------
Every function works for any chunk shape with the batch first: point-cloud
chunks ``(B, c, n, 3)``, action chunks ``(B, c, 7)``, 2D toys ``(B, 2)``.
``tau`` has shape ``(B,)`` and is broadcast as ``(B, 1, ..., 1)``. A velocity
callable is ``velocity_fn(x_tau, tau) -> v`` with ``v.shape == x_tau.shape``;
condition it on an observation ``o`` with a closure
(``lambda x, tau: model(x, tau, o)``).
"""
from __future__ import annotations

import math
from collections.abc import Callable

import torch

SIGMA_MIN = 1e-3  # sigma_min of the conditional flow (the paper's 0.001)
TAU_DISTS = ("beta", "uniform")  # time samplers: pi0's Beta(1.5, 1) and the plain uniform one
BETA_ALPHA = 1.5  # z ~ Beta(BETA_ALPHA, 1) (pi0)

VelocityFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


# ----------------------------------------------------------------------------- checks

def _check_tensor(name: str, t: torch.Tensor) -> None:
    """A floating tensor with a batch dimension and no NaN/inf."""
    if not isinstance(t, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
    if not t.is_floating_point():
        raise ValueError(f"{name} must be a floating tensor, got dtype {t.dtype}")
    if t.ndim < 1 or t.shape[0] == 0:
        raise ValueError(f"{name} must have a non-empty batch dimension (B, ...), got shape {tuple(t.shape)}")
    if not torch.isfinite(t).all():
        raise ValueError(f"{name} contains NaN or inf")


def _check_pair(x: torch.Tensor, eps: torch.Tensor) -> None:
    """x and eps: same shape, same dtype, finite."""
    _check_tensor("x", x)
    _check_tensor("eps", eps)
    if x.shape != eps.shape:
        raise ValueError(f"x and eps must have the same shape, got {tuple(x.shape)} and {tuple(eps.shape)}")
    if x.dtype != eps.dtype:
        raise ValueError(f"x and eps must have the same dtype, got {x.dtype} and {eps.dtype}")


def _broadcast_tau(tau, like: torch.Tensor) -> torch.Tensor:
    """tau as a float (any batch) or shape (B,) -> shape (B, 1, ..., 1) matching ``like``."""
    B = like.shape[0]
    tau = torch.as_tensor(tau, dtype=like.dtype, device=like.device)
    if tau.ndim == 0:
        tau = tau.expand(B)
    if tau.shape != (B,):
        raise ValueError(f"tau must be a float or have shape (B,) = ({B},), got shape {tuple(tau.shape)}")
    if not torch.isfinite(tau).all() or (tau < 0).any() or (tau > 1).any():
        raise ValueError("tau must lie in [0, 1] (0 = noise, 1 = data) and be finite")
    return tau.reshape(B, *([1] * (like.ndim - 1)))  # (B, 1, ..., 1)


# ----------------------------------------------------------------------------- the flow

def noisy_sample(x: torch.Tensor, eps: torch.Tensor, tau: float | torch.Tensor) -> torch.Tensor:
    """x_tau = (1 - (1 - sigma_min) tau) eps + tau x.   tau = 0: eps;  tau = 1: x + sigma_min eps."""
    _check_pair(x, eps)
    tau = _broadcast_tau(tau, x)  # (B, 1, ..., 1)
    return (1 - (1 - SIGMA_MIN) * tau) * eps + tau * x


def target_velocity(x: torch.Tensor, eps: torch.Tensor) -> torch.Tensor:
    """u = d x_tau / d tau = x - (1 - sigma_min) eps (the same at every tau)."""
    _check_pair(x, eps)
    return x - (1 - SIGMA_MIN) * eps


def clean_estimate(v: torch.Tensor, x_tau: torch.Tensor, tau: float | torch.Tensor) -> torch.Tensor:
    """x_hat = (1 - (1 - sigma_min) tau) v + (1 - sigma_min) x_tau: the clean sample a velocity implies.

    Solving x_tau and u above for x gives x = (1 - (1 - sigma_min) tau) u + (1 - sigma_min) x_tau exactly.
    A network trained by the squared loss predicts v = E[u | x_tau, o], so at tau = 0 (x_tau = eps,
    which carries nothing about x) x_hat estimates the conditional mean E[x | o]: the model's *expected*
    outcome, a point prediction to set beside deterministic baselines (one sample is one guess)."""
    _check_pair(v, x_tau)
    tau = _broadcast_tau(tau, v)  # (B, 1, ..., 1)
    return (1 - (1 - SIGMA_MIN) * tau) * v + (1 - SIGMA_MIN) * x_tau


def tau_cdf(t: float | torch.Tensor, dist: str = "beta") -> torch.Tensor:
    """Analytic CDF P(tau <= t) of :func:`sample_tau` (for tests and plots).

    tau = (1 - sigma_min)(1 - z):  P(tau <= t) = 1 - (1 - t / (1 - sigma_min))^a,
    with a = 1.5 for z ~ Beta(1.5, 1) and a = 1 for z ~ U(0, 1) (= Beta(1, 1)).
    """
    a = _alpha(dist)
    s = (torch.as_tensor(t, dtype=torch.float64) / (1 - SIGMA_MIN)).clamp(0, 1)
    return 1 - (1 - s) ** a


def _alpha(dist: str) -> float:
    if dist not in TAU_DISTS:
        raise ValueError(f"unknown time distribution {dist!r}; expected one of {', '.join(TAU_DISTS)}")
    return BETA_ALPHA if dist == "beta" else 1.0


def sample_tau(batch: int, generator: torch.Generator | None = None, dist: str = "beta",
               device: torch.device | str | None = None, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """tau = (1 - sigma_min)(1 - z), shape (batch,).

    dist="beta":    z ~ Beta(1.5, 1) (pi0), drawn by inverting its CDF z^1.5: z = U^(1/1.5).
    dist="uniform": z ~ U(0, 1), so tau ~ U(0, 1 - sigma_min).
    """
    a = _alpha(dist)
    if not isinstance(batch, int) or batch <= 0:
        raise ValueError(f"batch must be a positive int, got {batch!r}")
    gen_device = generator.device if generator is not None else device
    U = torch.rand(batch, generator=generator, device=gen_device, dtype=torch.float64)
    z = U ** (1.0 / a)
    return ((1 - SIGMA_MIN) * (1 - z)).to(device=device or U.device, dtype=dtype)


def flow_matching_loss(velocity_fn: VelocityFn, x: torch.Tensor, eps: torch.Tensor | None = None,
                       tau: torch.Tensor | None = None, generator: torch.Generator | None = None,
                       dist: str = "beta", reduction: str = "mean",
                       mask: torch.Tensor | None = None) -> torch.Tensor:
    """L = || v_theta(x_tau, tau) - u ||^2, averaged over the chunk's elements.

    eps and tau are drawn (N(0, I) and :func:`sample_tau`) when not given.
    mask: optional, shape x.shape[:k] (e.g. (B, c, n) valid points for x (B, c, n, 3)); only
    elements where it is true count. reduction="mean": a scalar (mean over every counted
    element of the batch); "none": per-sample means, shape (B,).
    """
    _check_tensor("x", x)
    if reduction not in ("mean", "none"):
        raise ValueError(f"reduction must be 'mean' or 'none', got {reduction!r}")
    if eps is None:
        eps = torch.randn(x.shape, generator=generator, dtype=x.dtype, device=x.device)
    if tau is None:
        tau = sample_tau(x.shape[0], generator, dist, device=x.device, dtype=x.dtype)
    x_tau = noisy_sample(x, eps, tau)
    tau = _broadcast_tau(tau, x).reshape(-1)  # (B,)
    v = velocity_fn(x_tau, tau)
    _check_velocity(v, x_tau, "flow_matching_loss")
    err = (v - target_velocity(x, eps)) ** 2  # (B, ...)
    m = _expand_mask(mask, x).flatten(1)  # (B, D)
    err = err.flatten(1)  # (B, D)
    if reduction == "none":
        return (err * m).sum(1) / m.sum(1)
    return (err * m).sum() / m.sum()


def _expand_mask(mask: torch.Tensor | None, x: torch.Tensor) -> torch.Tensor:
    """A mask of shape x.shape[:k] -> float weights of x's shape (every sample must keep an element)."""
    if mask is None:
        return torch.ones_like(x)
    if not isinstance(mask, torch.Tensor) or mask.shape != x.shape[:mask.ndim] or mask.ndim == 0:
        got = tuple(mask.shape) if isinstance(mask, torch.Tensor) else type(mask).__name__
        raise ValueError(f"mask must have a leading part of x's shape {tuple(x.shape)} (e.g. (B, c, n)), got {got}")
    m = mask.to(x.dtype).reshape(*mask.shape, *([1] * (x.ndim - mask.ndim))).expand_as(x)
    empty = (m.flatten(1).sum(1) == 0).nonzero().flatten().tolist()
    if empty:
        raise ValueError(f"mask selects no element in sample(s) {empty[:10]}")
    return m


def _check_velocity(v, x: torch.Tensor, where: str) -> None:
    if not isinstance(v, torch.Tensor) or v.shape != x.shape:
        got = tuple(v.shape) if isinstance(v, torch.Tensor) else type(v).__name__
        raise ValueError(f"{where}: velocity_fn must return a tensor of shape {tuple(x.shape)}, got {got}")


# ----------------------------------------------------------------------------- sampling

def euler_sample(velocity_fn: VelocityFn, eps: torch.Tensor, num_steps: int = 10,
                 return_path: bool = False) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
    """Integrate dx/dtau = v(x, tau) from tau = 0 (x = eps) to tau = 1 with Euler steps.

        dt = 1 / num_steps,   tau_k = k dt,   x_{k+1} = x_k + dt v(x_k, tau_k)

    ``velocity_fn`` is called exactly ``num_steps`` times (a caller may reuse a
    VLM KV cache across the calls), with tau of shape (B,). Returns x at tau = 1,
    or ``(x, path)`` with ``path`` of shape (num_steps + 1, B, ...) if
    ``return_path``. Runs without autograd's graph only if the caller wraps it
    in ``torch.no_grad()``.
    """
    _check_tensor("eps", eps)
    if isinstance(num_steps, bool) or not isinstance(num_steps, int) or num_steps <= 0:
        raise ValueError(f"num_steps must be a positive int, got {num_steps!r}")
    dt = 1.0 / num_steps
    x, path = eps, [eps]
    for k in range(num_steps):
        tau = torch.full((eps.shape[0],), k * dt, dtype=eps.dtype, device=eps.device)  # (B,)
        v = velocity_fn(x, tau)
        _check_velocity(v, x, f"euler_sample step {k}")
        x = x + dt * v
        if return_path:
            path.append(x)
    if not torch.isfinite(x).all():
        raise ValueError("euler_sample: the velocity field produced NaN or inf")
    return (x, torch.stack(path)) if return_path else x


def sinusoidal_embedding(tau: torch.Tensor, dim: int, max_period: float = 100.0) -> torch.Tensor:
    """Sinusoidal features of tau (B,) -> (B, dim): [sin(tau w_i), cos(tau w_i)],
    with frequencies w_i spaced geometrically from 1 to max_period (the time
    conditioning of the predictor)."""
    if dim <= 0 or dim % 2:
        raise ValueError(f"dim must be a positive even int, got {dim!r}")
    if tau.ndim != 1:
        raise ValueError(f"tau must have shape (B,), got {tuple(tau.shape)}")
    freqs = torch.exp(torch.linspace(0, math.log(max_period), dim // 2, dtype=tau.dtype, device=tau.device))
    angles = tau[:, None] * freqs[None, :]  # (B, dim/2)
    return torch.cat([torch.sin(angles), torch.cos(angles)], dim=-1)  # (B, dim)
