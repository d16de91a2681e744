"""Flow matching against analytic answers (minimotovla/flow.py)."""
import math

import pytest
import torch

from minimotovla.flow import (
    SIGMA_MIN,
    clean_estimate,
    euler_sample,
    flow_matching_loss,
    noisy_sample,
    sample_tau,
    sinusoidal_embedding,
    target_velocity,
    tau_cdf,
)

SHAPES = [(5, 2), (3, 4, 7), (2, 4, 200, 3)]  # 2D toy, action chunk (B, c, 7), point clouds (B, c, n, 3)


def _pair(shape, seed=0, dtype=torch.float32):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(shape, generator=g, dtype=dtype), torch.randn(shape, generator=g, dtype=dtype)


def _dirac_velocity(x0):
    """Exact marginal velocity when the data is one point x0: the flow is a straight
    line, eps = (x_tau - tau x0) / (1 - (1 - s) tau), v = x0 - (1 - s) eps."""
    def v(x_tau, tau):
        t = tau.reshape(-1, *([1] * (x_tau.ndim - 1)))
        eps = (x_tau - t * x0) / (1 - (1 - SIGMA_MIN) * t)
        return x0 - (1 - SIGMA_MIN) * eps
    return v


# ----------------------------------------------------------------------------- Euler

@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("num_steps", [1, 3, 10])
def test_constant_velocity_integrates_exactly(shape, num_steps):
    eps, c = _pair(shape, dtype=torch.float64)
    x1 = euler_sample(lambda x, tau: c, eps, num_steps=num_steps)
    torch.testing.assert_close(x1, eps + c, rtol=0, atol=1e-12)


def test_time_dependent_velocity_matches_riemann_sum():
    # v = tau: Euler gives the left Riemann sum sum_k k dt * dt = (N - 1) / (2 N), not 1/2.
    eps = torch.zeros(4, 3, dtype=torch.float64)
    for n in (1, 4, 10):
        x1 = euler_sample(lambda x, tau: tau[:, None].expand_as(x), eps, num_steps=n)
        torch.testing.assert_close(x1, torch.full_like(eps, (n - 1) / (2 * n)))


@pytest.mark.parametrize("num_steps", [1, 10])
def test_euler_follows_the_straight_path_of_a_single_data_point(num_steps):
    x0, eps = _pair((3, 4, 7), seed=1, dtype=torch.float64)
    x1 = euler_sample(_dirac_velocity(x0), eps, num_steps=num_steps)
    torch.testing.assert_close(x1, noisy_sample(x0, eps, 1.0))  # = x0 + sigma_min eps


def test_velocity_called_exactly_num_steps_times_with_increasing_tau():
    calls = []
    eps = torch.randn(6, 2)
    euler_sample(lambda x, tau: calls.append(tau.clone()) or torch.zeros_like(x), eps, num_steps=7)
    assert len(calls) == 7
    assert all(t.shape == (6,) and t.dtype == eps.dtype for t in calls)
    torch.testing.assert_close(torch.stack([t[0] for t in calls]), torch.arange(7) / 7.0)


def test_return_path_shape_and_endpoints():
    eps, c = _pair((5, 4, 7))
    x1, path = euler_sample(lambda x, tau: c, eps, num_steps=4, return_path=True)
    assert path.shape == (5, 5, 4, 7)
    torch.testing.assert_close(path[0], eps)
    torch.testing.assert_close(path[-1], x1)


# ----------------------------------------------------------------------------- noisy sample, target, loss

@pytest.mark.parametrize("shape", SHAPES)
def test_tau_endpoints(shape):
    x, eps = _pair(shape)
    torch.testing.assert_close(noisy_sample(x, eps, 0.0), eps)
    torch.testing.assert_close(noisy_sample(x, eps, torch.ones(shape[0])), x + SIGMA_MIN * eps)


def test_target_is_the_time_derivative_of_the_noisy_sample():
    x, eps = _pair((3, 4, 7), dtype=torch.float64)
    tau, h = torch.tensor([0.2, 0.5, 0.9], dtype=torch.float64), 1e-6
    finite_diff = (noisy_sample(x, eps, tau + h) - noisy_sample(x, eps, tau - h)) / (2 * h)
    torch.testing.assert_close(finite_diff, target_velocity(x, eps))


def test_clean_estimate_inverts_the_noisy_sample_and_its_velocity():
    x, eps = _pair((3, 4, 200, 3), dtype=torch.float64)
    tau = torch.tensor([0.0, 0.4, 0.95], dtype=torch.float64)
    x_tau, u = noisy_sample(x, eps, tau), target_velocity(x, eps)
    torch.testing.assert_close(clean_estimate(u, x_tau, tau), x)          # the true velocity gives x back exactly
    # at tau = 0 the mean of the target u over the noise is E[x] (u = x - (1 - sigma_min) eps, E eps = 0):
    # a velocity equal to that mean gives x_hat = E[x] + (1 - sigma_min) eps, whose noise average is E[x]
    eps_many = torch.randn(20000, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    mean_x = torch.tensor([0.3, -1.0, 2.0], dtype=torch.float64)
    x_hat = clean_estimate(mean_x.expand(20000, 3), eps_many, 0.0)
    torch.testing.assert_close(x_hat.mean(0), mean_x, atol=0.03, rtol=0)


def test_per_sample_tau_broadcasts():
    x, eps = _pair((3, 4, 200, 3))
    tau = torch.tensor([0.0, 0.5, 1.0])
    out = noisy_sample(x, eps, tau)
    for b in range(3):
        torch.testing.assert_close(out[b], noisy_sample(x[b:b + 1], eps[b:b + 1], float(tau[b]))[0])


@pytest.mark.parametrize("shape", SHAPES)
def test_loss_zero_for_exact_conditional_velocity_positive_otherwise(shape):
    x, eps = _pair(shape, seed=2)
    u = target_velocity(x, eps)
    exact = flow_matching_loss(lambda x_tau, tau: u, x, eps=eps)
    assert exact.item() == pytest.approx(0.0, abs=1e-12)
    wrong = flow_matching_loss(lambda x_tau, tau: u + 0.1, x, eps=eps)
    assert wrong.item() == pytest.approx(0.01, rel=1e-4)
    assert flow_matching_loss(lambda x_tau, tau: torch.zeros_like(x_tau), x, eps=eps).item() > 0.1


def test_loss_zero_for_the_marginal_field_of_one_data_point():
    # The callable only sees (x_tau, tau): it must recover u from them.
    x0, eps = _pair((8, 4, 7), seed=3, dtype=torch.float64)
    g = torch.Generator().manual_seed(0)
    loss = flow_matching_loss(_dirac_velocity(x0), x0, eps=eps, generator=g, reduction="none")
    assert loss.shape == (8,)
    assert loss.max().item() < 1e-20


def test_masked_loss_counts_only_valid_elements():
    x, eps = _pair((2, 4, 5, 3), seed=4, dtype=torch.float64)   # (B, c, n, 3) point-cloud chunks
    u = target_velocity(x, eps)
    valid = torch.ones(2, 4, 5, dtype=torch.bool)
    valid[0, :, 3:] = False                                     # points 3, 4 of sample 0 are lost
    garbage = u.clone()
    garbage[0, :, 3:] += 100.0                                  # wrong only where invalid
    assert flow_matching_loss(lambda a, t: garbage, x, eps=eps, mask=valid).item() == pytest.approx(0.0, abs=1e-20)
    off = u + 0.5 * (torch.arange(2, dtype=torch.float64)[:, None, None, None] + 1)   # error 0.5 / 1.0 per sample
    per = flow_matching_loss(lambda a, t: off, x, eps=eps, mask=valid, reduction="none")
    torch.testing.assert_close(per, torch.tensor([0.25, 1.0], dtype=torch.float64))
    n0, n1 = 4 * 3 * 3, 4 * 5 * 3                               # counted elements per sample
    mean = flow_matching_loss(lambda a, t: off, x, eps=eps, mask=valid)
    assert mean.item() == pytest.approx((0.25 * n0 + 1.0 * n1) / (n0 + n1))
    with pytest.raises(ValueError, match="mask must have a leading part"):
        flow_matching_loss(lambda a, t: u, x, eps=eps, mask=valid[:, :, :2])
    with pytest.raises(ValueError, match=r"mask selects no element in sample\(s\) \[1\]"):
        flow_matching_loss(lambda a, t: u, x, eps=eps, mask=torch.tensor([True, False]))


def test_loss_draws_eps_and_tau_reproducibly():
    x = torch.randn(16, 2)
    f = lambda x_tau, tau: x_tau * tau[:, None]  # noqa: E731
    a = flow_matching_loss(f, x, generator=torch.Generator().manual_seed(5))
    b = flow_matching_loss(f, x, generator=torch.Generator().manual_seed(5))
    c = flow_matching_loss(f, x, generator=torch.Generator().manual_seed(6))
    assert a.item() == b.item() and a.item() != c.item()


def test_loss_backpropagates():
    # v = w * x_tau, L = mean((w x_tau - u)^2): dL/dw_d = 2 / (B D) sum_b (w_d x_tau - u)[b, d] x_tau[b, d]
    x, eps = _pair((32, 2), seed=5, dtype=torch.float64)
    tau = torch.linspace(0.05, 0.95, 32, dtype=torch.float64)
    w = torch.tensor([0.3, -0.7], dtype=torch.float64, requires_grad=True)
    flow_matching_loss(lambda x_tau, t: x_tau * w, x, eps=eps, tau=tau).backward()
    x_tau, u = noisy_sample(x, eps, tau), target_velocity(x, eps)
    expected = 2 / x.numel() * ((w.detach() * x_tau - u) * x_tau).sum(0)
    torch.testing.assert_close(w.grad, expected)


# ----------------------------------------------------------------------------- time sampler

def _ks_statistic(samples, cdf):
    s, _ = torch.sort(samples.double())
    n = s.numel()
    F = cdf(s)
    upper = torch.arange(1, n + 1, dtype=torch.float64) / n - F
    lower = F - torch.arange(0, n, dtype=torch.float64) / n
    return max(upper.max().item(), lower.max().item())


@pytest.mark.parametrize("dist", ["beta", "uniform"])
def test_time_sampler_matches_its_distribution_ks(dist):
    n = 20000
    tau = sample_tau(n, torch.Generator().manual_seed(1234), dist=dist)
    assert tau.shape == (n,) and tau.dtype == torch.float32
    assert tau.min() >= 0 and tau.max() <= 1 - SIGMA_MIN + 1e-7
    d = _ks_statistic(tau, lambda t: tau_cdf(t, dist))
    critical = 1.63 / math.sqrt(n)  # Kolmogorov critical value at alpha = 0.01
    assert d < critical, f"KS statistic {d:.4f} >= {critical:.4f}"


def test_ks_test_rejects_the_other_distribution():
    # The test above can fail: the uniform sampler is far from the Beta CDF.
    n = 20000
    tau = sample_tau(n, torch.Generator().manual_seed(1234), dist="uniform")
    assert _ks_statistic(tau, lambda t: tau_cdf(t, "beta")) > 1.63 / math.sqrt(n)


def test_beta_time_sampler_moments():
    # z ~ Beta(1.5, 1): E z = 1.5 / 2.5 = 0.6, so E tau = (1 - s) * 0.4.
    tau = sample_tau(200000, torch.Generator().manual_seed(7), dtype=torch.float64)
    assert tau.mean().item() == pytest.approx((1 - SIGMA_MIN) * 0.4, abs=3e-3)
    assert sample_tau(3, dtype=torch.float64).dtype == torch.float64


# ----------------------------------------------------------------------------- dtypes and errors

@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_dtype_is_preserved(dtype):
    x, eps = _pair((4, 4, 7), dtype=dtype)
    assert noisy_sample(x, eps, 0.3).dtype == dtype
    assert target_velocity(x, eps).dtype == dtype
    assert flow_matching_loss(lambda a, t: a, x, eps=eps).dtype == dtype
    seen = []
    out = euler_sample(lambda a, t: seen.append(t.dtype) or a, eps, num_steps=2)
    assert out.dtype == dtype and seen == [dtype, dtype]


def test_clear_errors():
    x, eps = _pair((4, 3))
    with pytest.raises(ValueError, match="same shape"):
        noisy_sample(x, eps[:, :2], 0.5)
    with pytest.raises(ValueError, match="same dtype"):
        target_velocity(x, eps.double())
    with pytest.raises(ValueError, match="floating"):
        target_velocity(x.long(), eps.long())
    bad = x.clone()
    bad[1, 2] = float("nan")
    with pytest.raises(ValueError, match="x contains NaN"):
        noisy_sample(bad, eps, 0.5)
    with pytest.raises(ValueError, match="eps contains NaN"):
        euler_sample(lambda a, t: a, bad)
    with pytest.raises(ValueError, match=r"tau must .* shape \(B,\)"):
        noisy_sample(x, eps, torch.zeros(3))
    with pytest.raises(ValueError, match=r"tau must lie in \[0, 1\]"):
        noisy_sample(x, eps, 1.5)
    for n in (0, -1, 2.0, True):
        with pytest.raises(ValueError, match="num_steps must be a positive int"):
            euler_sample(lambda a, t: a, eps, num_steps=n)
    with pytest.raises(ValueError, match="velocity_fn must return a tensor of shape"):
        euler_sample(lambda a, t: a[:, :1], eps)
    with pytest.raises(ValueError, match="velocity_fn must return a tensor of shape"):
        flow_matching_loss(lambda a, t: a.sum(), x)
    with pytest.raises(ValueError, match="produced NaN"):
        euler_sample(lambda a, t: a * float("nan"), eps)
    with pytest.raises(ValueError, match="unknown time distribution"):
        sample_tau(4, dist="gauss")
    with pytest.raises(ValueError, match="batch must be a positive int"):
        sample_tau(0)
    with pytest.raises(ValueError, match="reduction"):
        flow_matching_loss(lambda a, t: a, x, reduction="sum")


def test_sinusoidal_embedding():
    tau = torch.tensor([0.0, 0.5, 1.0])
    e = sinusoidal_embedding(tau, 8)
    assert e.shape == (3, 8)
    torch.testing.assert_close(e[0], torch.tensor([0.0] * 4 + [1.0] * 4))
    torch.testing.assert_close(e[:, :4] ** 2 + e[:, 4:] ** 2, torch.ones(3, 4))
    assert not torch.allclose(e[1], e[2])
    with pytest.raises(ValueError, match="even"):
        sinusoidal_embedding(tau, 7)
