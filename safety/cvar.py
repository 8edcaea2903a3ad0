"""Lower-tail CVaR of scalar random variables: Gaussian (closed form), Gaussian mixture, samples.

Throughout, ``CVaR_beta(H) = E[H | H <= VaR_beta(H)]`` is the mean of the worst ``beta`` fraction
of outcomes (paper eq. 13), so a constraint ``CVaR_beta(H) >= 0`` implies ``P(H >= 0) >= 1 - beta``.
All functions broadcast, keep the input dtype, and are differentiable in every tensor argument.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

_INV_SQRT_2PI = 1.0 / math.sqrt(2.0 * math.pi)


def check_beta(beta: Tensor | float, name: str = "beta") -> None:
    """Raise a ValueError unless every entry of ``beta`` lies in the open interval (0, 1)."""
    b = torch.as_tensor(beta)
    if not bool(((b > 0) & (b < 1)).all()):
        raise ValueError(
            f"{name} must lie in the open interval (0, 1); got values in [{b.min().item():.4g}, {b.max().item():.4g}]"
        )


def _normal_pdf(x: Tensor) -> Tensor:
    return _INV_SQRT_2PI * torch.exp(-0.5 * x.square())


def cvar_coefficient(beta: Tensor) -> Tensor:
    """``c(beta) = phi(Phi^{-1}(beta)) / beta``, so that ``CVaR_beta(N(mu, s^2)) = mu - c(beta) s``.

    Decreasing in beta, ``c -> inf`` as ``beta -> 0`` and ``c -> 0`` as ``beta -> 1``; its derivative
    is ``-(Phi^{-1}(beta) + c(beta)) / beta``.
    """
    beta = torch.as_tensor(beta)
    check_beta(beta)
    return _normal_pdf(torch.special.ndtri(beta)) / beta


def gaussian_cvar(mu: Tensor, sigma: Tensor, beta: Tensor) -> Tensor:
    """Closed-form lower-tail CVaR of ``N(mu, sigma^2)`` (paper eq. 17): ``mu - c(beta) sigma``."""
    beta = torch.as_tensor(beta, dtype=mu.dtype, device=mu.device)
    return mu - cvar_coefficient(beta) * sigma


def mixture_cvar(weights: Tensor, mu: Tensor, sigma: Tensor, beta: Tensor, iterations: int = 64) -> Tensor:
    """Exact lower-tail CVaR of the 1-D Gaussian mixture ``sum_m w_m N(mu_m, sigma_m^2)``.

    Uses the Rockafellar-Uryasev form ``CVaR = max_zeta { zeta - E[(zeta - H)_+] / beta }``, whose
    maximiser is ``VaR_beta``. VaR is found by bisection on the mixture CDF inside the bracket
    ``[min_m q_m, max_m q_m]``, ``q_m = mu_m + sigma_m Phi^{-1}(beta)`` (every component's quantile;
    the mixture CDF is below beta at the smallest and above it at the largest). Because zeta is the
    maximiser, the envelope theorem makes the gradient of CVaR the gradient of the objective at
    fixed zeta, so the search runs without autograd. Components with ``sigma_m = 0`` are atoms.

    Args:
        weights, mu, sigma: ``(..., M)``; weights >= 0 summing to 1, sigma >= 0.
        beta: broadcastable to ``(...)``, in (0, 1).
        iterations: bisection steps; 64 halves the bracket to below float64 resolution.
    Returns:
        ``(...)`` CVaR.
    """
    beta = torch.as_tensor(beta, dtype=mu.dtype, device=mu.device)
    check_beta(beta)
    if (sigma < 0).any():
        raise ValueError("sigma must be >= 0")
    weights, mu, sigma = torch.broadcast_tensors(weights, mu, sigma)
    beta_b = beta.unsqueeze(-1)
    with torch.no_grad():
        q = mu + sigma * torch.special.ndtri(beta_b)
        lo, hi = torch.broadcast_tensors(q.amin(-1), q.amax(-1))
        lo, hi = lo.clone(), hi.clone()
        for _ in range(iterations):
            mid = 0.5 * (lo + hi)
            below = _mixture_cdf(weights, mu, sigma, mid) < beta
            lo = torch.where(below, mid, lo)
            hi = torch.where(below, hi, mid)
        var = 0.5 * (lo + hi)
    return var - _expected_shortfall(weights, mu, sigma, var) / beta


def _mixture_cdf(weights: Tensor, mu: Tensor, sigma: Tensor, x: Tensor) -> Tensor:
    x = x.unsqueeze(-1)
    positive = sigma > 0
    safe_sigma = torch.where(positive, sigma, torch.ones_like(sigma))
    cdf = torch.where(positive, torch.special.ndtr((x - mu) / safe_sigma), (x >= mu).to(mu.dtype))
    return (weights * cdf).sum(-1)


def _expected_shortfall(weights: Tensor, mu: Tensor, sigma: Tensor, zeta: Tensor) -> Tensor:
    """``E[(zeta - H)_+]`` for the mixture: per component ``sigma phi(z) + (zeta - mu) Phi(z)``."""
    gap = zeta.unsqueeze(-1) - mu
    positive = sigma > 0
    # Double `where`: the atom branch must not see a division by zero, even in the backward pass.
    safe_sigma = torch.where(positive, sigma, torch.ones_like(sigma))
    z = gap / safe_sigma
    gaussian = safe_sigma * _normal_pdf(z) + gap * torch.special.ndtr(z)
    return (weights * torch.where(positive, gaussian, gap.clamp_min(0.0))).sum(-1)


def sampled_cvar(samples: Tensor, beta: Tensor | float) -> Tensor:
    """Monte-Carlo lower-tail CVaR from ``N`` samples along the last dimension.

    The CVaR of the empirical distribution: with the ascending order statistics ``x_(j)`` and
    ``k = ceil(beta N)``, ``CVaR = x_(k) - sum_j (x_(k) - x_j)_+ / (beta N)`` -- the mean of the
    ``beta N`` smallest samples, the k-th one counted fractionally. Cost ``O(N log N)`` (a sort).

    Args:
        samples: ``(..., N)``.
        beta: broadcastable to ``(...)``, in (0, 1).
    Returns:
        ``(...)`` CVaR estimate.
    """
    beta = torch.as_tensor(beta, dtype=samples.dtype, device=samples.device)
    check_beta(beta)
    n = samples.shape[-1]
    ordered = samples.sort(dim=-1).values
    k = torch.ceil(beta * n).long().clamp(1, n)
    k = k.expand(ordered.shape[:-1]).unsqueeze(-1)
    var = torch.gather(ordered, -1, k - 1).squeeze(-1)
    return var - (var.unsqueeze(-1) - ordered).clamp_min(0.0).sum(-1) / (beta * n)
