import math

import numpy as np
import pytest
import torch
from scipy import integrate, optimize, stats

from marl_crowd.safety.cvar import cvar_coefficient, gaussian_cvar, mixture_cvar, sampled_cvar

F64 = torch.float64


def _cvar_standard_error(x: torch.Tensor, beta: float) -> float:
    """Asymptotic standard error of the empirical lower-tail CVaR of the samples x."""
    n = x.numel()
    tail = x.sort().values[: int(beta * n)]
    var, cvar = tail[-1], tail.mean()
    return math.sqrt((tail.var() + (1 - beta) * (var - cvar) ** 2).item() / (beta * n))


@pytest.mark.parametrize("beta", [0.01, 0.1, 0.5, 0.9])
def test_gaussian_cvar_matches_monte_carlo(beta):
    mu, sigma = 0.3, 1.7
    x = mu + sigma * torch.randn(1_000_000, generator=torch.Generator().manual_seed(0), dtype=F64)
    closed = gaussian_cvar(torch.tensor(mu, dtype=F64), torch.tensor(sigma, dtype=F64), torch.tensor(beta, dtype=F64))
    estimate = sampled_cvar(x, beta)
    assert abs(closed - estimate) <= 4 * _cvar_standard_error(x, beta)


def test_cvar_coefficient_values_and_dtype():
    beta = torch.tensor([0.05, 0.5, 0.95])
    c = cvar_coefficient(beta)
    assert c.dtype == torch.float32
    expected = stats.norm.pdf(stats.norm.ppf(beta.numpy())) / beta.numpy()
    np.testing.assert_allclose(c.numpy(), expected, rtol=1e-5)
    assert (c.diff() < 0).all()  # less risk tolerance, larger back-off


def test_cvar_coefficient_gradient():
    beta = torch.tensor([1e-4, 0.01, 0.2, 0.5, 0.99], dtype=F64, requires_grad=True)
    assert torch.autograd.gradcheck(cvar_coefficient, (beta,))
    (grad,) = torch.autograd.grad(cvar_coefficient(beta).sum(), beta)
    b = beta.detach()
    c = cvar_coefficient(b)
    torch.testing.assert_close(grad, -(torch.special.ndtri(b) + c) / b)
    eps = 1e-7
    fd = (cvar_coefficient(b + eps) - cvar_coefficient(b - eps)) / (2 * eps)
    torch.testing.assert_close(grad, fd, rtol=1e-5, atol=0)


def _quantile_integral_cvar(w, mu, sigma, beta):
    """CVaR_beta = (1/beta) int_0^beta VaR_t dt with VaR_t from the mixture CDF by root finding.

    Substituting t = beta u^2 tames the logarithmic singularity of VaR_t at t = 0.
    """

    def var(t):
        f = lambda x: float(np.sum(w * stats.norm.cdf(x, mu, sigma))) - t
        return optimize.brentq(f, (mu - 40 * sigma).min(), (mu + 40 * sigma).max(), xtol=1e-14)

    value, _ = integrate.quad(lambda u: var(beta * u * u) * 2 * u, 0, 1, limit=200, epsabs=1e-11, epsrel=1e-11)
    return value


@pytest.mark.parametrize("seed", range(4))
def test_mixture_cvar_matches_quantile_integral(seed):
    rng = np.random.default_rng(seed)
    m = 3 + seed
    w = rng.dirichlet(np.ones(m))
    mu = rng.normal(0, 2, m)
    sigma = rng.uniform(0.1, 1.5, m)
    betas = np.array([0.02, 0.1, 0.3, 0.7])
    got = mixture_cvar(
        torch.tensor(w).expand(4, m),
        torch.tensor(mu).expand(4, m),
        torch.tensor(sigma).expand(4, m),
        torch.tensor(betas),
    )
    expected = [_quantile_integral_cvar(w, mu, sigma, b) for b in betas]
    np.testing.assert_allclose(got.numpy(), expected, rtol=0, atol=1e-7)


def test_mixture_cvar_special_cases():
    mu = torch.tensor([[0.3, 0.3], [0.0, 1.0]], dtype=F64)
    sigma = torch.tensor([[1.7, 1.7], [0.0, 0.0]], dtype=F64)
    w = torch.tensor([[0.4, 0.6], [0.5, 0.5]], dtype=F64)
    # Two identical components are one Gaussian; two atoms are a discrete distribution.
    got = mixture_cvar(w, mu, sigma, torch.tensor([0.2, 0.75], dtype=F64))
    torch.testing.assert_close(got[0], gaussian_cvar(mu[0, 0], sigma[0, 0], torch.tensor(0.2, dtype=F64)))
    torch.testing.assert_close(got[1], torch.tensor(1 / 3, dtype=F64))  # (0.5 * 0 + 0.25 * 1) / 0.75
    torch.testing.assert_close(
        mixture_cvar(w[1], mu[1], sigma[1], torch.tensor(0.25, dtype=F64)), torch.tensor(0.0, dtype=F64)
    )


def test_mixture_cvar_gradient():
    w = torch.tensor([0.6, 0.2, 0.2], dtype=F64)
    mu = torch.tensor([0.5, -1.0, 2.0], dtype=F64, requires_grad=True)
    sigma = torch.tensor([0.4, 0.8, 0.3], dtype=F64, requires_grad=True)
    beta = torch.tensor(0.15, dtype=F64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda m, s, b: mixture_cvar(w, m, s, b), (mu, sigma, beta))


def test_sampled_cvar_exact_small_case():
    x = torch.arange(1.0, 11.0)[torch.randperm(10, generator=torch.Generator().manual_seed(0))]
    torch.testing.assert_close(sampled_cvar(x, 0.3), torch.tensor(2.0))  # mean of 1, 2, 3
    torch.testing.assert_close(sampled_cvar(x, 0.25), torch.tensor(1.8))  # (1 + 2 + 0.5 * 3) / 2.5
    batch = torch.stack((x, x + 1))
    torch.testing.assert_close(sampled_cvar(batch, torch.tensor([0.3, 0.25])), torch.tensor([2.0, 2.8]))


def test_sampled_cvar_converges_to_closed_form():
    beta = torch.tensor(0.1, dtype=F64)
    closed = gaussian_cvar(torch.tensor(1.0, dtype=F64), torch.tensor(2.0, dtype=F64), beta)
    gen = torch.Generator().manual_seed(3)
    errors = []
    for n in (100, 10_000, 1_000_000):
        # 20 repetitions per n: the root-mean-square error should fall like 1 / sqrt(n).
        x = 1.0 + 2.0 * torch.randn(20, n, generator=gen, dtype=F64)
        errors.append((sampled_cvar(x, beta) - closed).square().mean().sqrt().item())
    assert errors[0] > 3 * errors[1] > 9 * errors[2]
    assert errors[2] < 0.01


@pytest.mark.parametrize("beta", [0.0, 1.0, -0.1, 1.5, float("nan")])
def test_beta_validation(beta):
    with pytest.raises(ValueError, match=r"beta must lie in the open interval \(0, 1\)"):
        cvar_coefficient(torch.tensor(beta))
    with pytest.raises(ValueError, match="open interval"):
        sampled_cvar(torch.randn(10), beta)
    with pytest.raises(ValueError, match="open interval"):
        mixture_cvar(torch.ones(2) / 2, torch.zeros(2), torch.ones(2), torch.tensor(beta))


def test_mixture_cvar_rejects_negative_sigma():
    with pytest.raises(ValueError, match="sigma must be >= 0"):
        mixture_cvar(torch.ones(2) / 2, torch.zeros(2), torch.tensor([1.0, -1.0]), torch.tensor(0.1))
