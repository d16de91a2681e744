"""Toy distributions, metrics and the obstacle comparison (minimotovla/toys.py)."""
import math

import pytest
import torch

from minimotovla.flow import SIGMA_MIN, euler_sample, noisy_sample, target_velocity
from minimotovla.toys import (
    START,
    ObstacleToy,
    RegressorMLP,
    RingToy,
    TrainConfig,
    VelocityMLP,
    collision_rate,
    exact_ring_velocity,
    mode_stats,
    obstacle_clearance,
    obstacle_demos,
    passing_side,
    ring_centers,
    sample_flow,
    sample_ring,
    sliced_wasserstein,
    torch_threads,
    train_flow,
    train_regressor,
)


@pytest.fixture(autouse=True)
def _one_thread():
    """Tiny tensors: one torch thread is faster, and much faster on a busy machine."""
    with torch_threads(1):
        yield


def _g(seed=0):
    return torch.Generator().manual_seed(seed)


def test_ring_samples_sit_on_their_modes():
    toy = RingToy()
    x = sample_ring(20000, toy, _g())
    assert x.shape == (20000, 2)
    assert x.norm(dim=1).mean().item() == pytest.approx(toy.radius, abs=0.02)
    stats = mode_stats(x, toy)
    # P(|N(0, s^2 I_2)| < 3 s) = 1 - exp(-9 / 2) = 0.9889 (Rayleigh CDF)
    assert stats["near"] == pytest.approx(1 - math.exp(-4.5), abs=0.005)
    assert stats["modes"] == toy.modes
    one_mode = ring_centers(toy)[:1] + 0.01 * torch.randn(500, 2, generator=_g(1))
    assert mode_stats(one_mode, toy) == {"near": 1.0, "modes": 1}


@pytest.mark.parametrize("tau", [0.1, 0.5, 0.9])
def test_exact_ring_velocity_is_the_conditional_mean_of_u(tau):
    # E[u | x_tau] is the only field whose residual u - v(x_tau) is orthogonal to every function
    # of x_tau; test against 1, the coordinates and a bump, by Monte Carlo (error ~ 3 / sqrt(n)).
    n, g = 100_000, _g(4)
    x = sample_ring(n, generator=g).double()
    eps = torch.randn(n, 2, generator=g, dtype=torch.float64)
    x_tau, u = noisy_sample(x, eps, tau), target_velocity(x, eps)
    r = u - exact_ring_velocity(x_tau, torch.full((n,), tau, dtype=torch.float64))
    for f in (torch.ones(n), x_tau[:, 0], x_tau[:, 1], torch.exp(-((x_tau - 0.4) ** 2).sum(1))):
        assert (r * f[:, None]).mean(0).abs().max() < 4 * (r * f[:, None]).std(0).max() / n ** 0.5
    wrong = u - 1.1 * exact_ring_velocity(x_tau, torch.full((n,), tau, dtype=torch.float64))
    assert (wrong * x_tau).mean(0).abs().max() > 10 * (wrong * x_tau).std(0).max() / n ** 0.5


def test_euler_on_the_exact_ring_field_samples_the_ring():
    toy = RingToy()
    eps = torch.randn(2000, 2, generator=_g(5), dtype=torch.float64)
    x = euler_sample(lambda x, tau: exact_ring_velocity(x, tau, toy), eps, num_steps=50)
    assert mode_stats(x, toy)["near"] > 0.97
    assert exact_ring_velocity(eps, torch.zeros(2000, dtype=torch.float64)).sub(-(1 - SIGMA_MIN) * eps).abs().max() < 1e-6


def test_sliced_wasserstein_of_a_shift():
    # Sorting pairs a_i with a_i + d, so each 1D W2^2 is <d, w>^2; its mean over unit w in 2D is |d|^2 / 2.
    a = sample_ring(1000, generator=_g())
    d = torch.tensor([0.3, -0.4])
    assert sliced_wasserstein(a, a.clone(), generator=_g(1)) == 0.0
    sw = sliced_wasserstein(a, a + d, num_projections=500, generator=_g(1))
    assert sw == pytest.approx(0.5 / math.sqrt(2), rel=0.05)
    far = sliced_wasserstein(a, sample_ring(1000, RingToy(radius=1.0), _g(2)), generator=_g(1))
    near = sliced_wasserstein(a, sample_ring(1000, generator=_g(2)), generator=_g(1))
    assert near < 0.2 < 0.5 < far
    with pytest.raises(ValueError, match="same shape"):
        sliced_wasserstein(a, a[:10])


def test_obstacle_demos_are_bimodal_and_collision_free():
    toy = ObstacleToy()
    o, A, side = obstacle_demos(4000, toy, _g())
    assert o.shape == (4000, 1) and A.shape == (4000, toy.c, 2) and side.shape == (4000,)
    assert o.abs().max() <= toy.shift
    torch.testing.assert_close(A[:, -1, 1], torch.full((4000,), 2.0))  # ends at the goal height
    assert collision_rate(o, A, toy) == 0.0
    assert (side > 0).float().mean().item() == pytest.approx(0.5, abs=0.03)
    torch.testing.assert_close(passing_side(o, A), side)
    # The average of the two modes (what MSE regression learns) goes straight through the obstacle.
    mean_path = 0.5 * (A[side > 0][:500] + A[side < 0][:500])
    assert collision_rate(o[side > 0][:500], mean_path, toy) > 0.95


def test_clearance_matches_dense_sampling_of_the_polyline():
    o, A, _ = obstacle_demos(50, ObstacleToy(), _g(3))
    pts = torch.cat([torch.tensor(START).expand(50, 1, 2), A], dim=1)  # (50, c + 1, 2)
    s = torch.linspace(0, 1, 2001)[None, None, :, None]
    dense = pts[:, :-1, None] + s * (pts[:, 1:, None] - pts[:, :-1, None])  # (50, c, 2001, 2)
    centre = torch.stack([o[:, 0], torch.zeros(50)], dim=1)[:, None, None]
    brute = (dense - centre).norm(dim=-1).flatten(1).min(dim=1).values
    torch.testing.assert_close(obstacle_clearance(o, A), brute, atol=2e-3, rtol=0)
    with pytest.raises(ValueError, match="expected o"):
        obstacle_clearance(o[:, 0], A)


def test_models_shapes_and_errors():
    v = VelocityMLP((4, 2), cond_dim=1, hidden=16, depth=1)
    x, tau, o = torch.randn(3, 4, 2), torch.rand(3), torch.randn(3, 1)
    assert v(x, tau, o).shape == (3, 4, 2)
    with pytest.raises(ValueError, match="o must have shape"):
        v(x, tau)
    assert RegressorMLP((4, 2), cond_dim=1, hidden=16)(o).shape == (3, 4, 2)


def test_flow_policy_avoids_the_obstacle_where_regression_cannot():
    toy = ObstacleToy()
    o, A, _ = obstacle_demos(1000, toy, _g(0))
    cfg = TrainConfig(steps=500, batch=128, seed=0)  # seeds 1-4 give flow collision rates 0.33-0.39
    torch.manual_seed(0)
    flow, reg = VelocityMLP((toy.c, 2), cond_dim=1, hidden=64), RegressorMLP((toy.c, 2), cond_dim=1, hidden=64)
    losses = train_flow(flow, A, cfg, cond=o)
    assert sum(losses[-50:]) < sum(losses[:50])
    train_regressor(reg, o, A, cfg)
    oe, _, _ = obstacle_demos(300, toy, _g(100))
    A_flow = sample_flow(flow, 300, cond=oe, generator=_g(101))
    with torch.no_grad():
        A_reg = reg(oe)
    assert collision_rate(oe, A_reg, toy) > 0.9
    assert collision_rate(oe, A_flow, toy) < 0.5
    right = (passing_side(oe, A_flow) > 0).float().mean().item()
    assert 0.25 < right < 0.75  # both modes are sampled
