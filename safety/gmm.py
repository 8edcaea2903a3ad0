"""Batched Gaussian mixtures of obstacle velocities and the paper's constant-velocity predictor.

A mixture holds, for every world ``b`` and obstacle ``k``, ``M`` Gaussian modes of the obstacle's
velocity ``z`` (m/s). Covariances are either full ``(B, K, M, 2, 2)`` (m/s)^2 or isotropic standard
deviations ``(B, K, M)`` m/s; the isotropic form is the fast path of the barrier rows.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor


@dataclass(frozen=True)
class GaussianMixture:
    """``z ~ sum_m w_m N(mu_m, Sigma_m)`` per world and obstacle.

    Attributes:
        weights: ``(B, K, M)`` mode probabilities, >= 0, summing to 1 over ``M``.
        means: ``(B, K, M, 2)`` m/s mode means.
        covariances: ``(B, K, M, 2, 2)`` (m/s)^2 symmetric positive-semidefinite, or None.
        stds: ``(B, K, M)`` m/s isotropic standard deviations (``Sigma = std^2 I``), or None.
            Exactly one of ``covariances`` and ``stds`` is given.
    """

    weights: Tensor
    means: Tensor
    covariances: Tensor | None = None
    stds: Tensor | None = None

    def __post_init__(self) -> None:
        _validate(self)

    @property
    def num_modes(self) -> int:
        return self.weights.shape[-1]

    def mean(self) -> Tensor:
        """Mixture mean ``sum_m w_m mu_m``, ``(B, K, 2)`` m/s."""
        return (self.weights.unsqueeze(-1) * self.means).sum(-2)

    def projected_std(self, direction: Tensor) -> Tensor:
        """Standard deviation of ``direction^T z`` under each mode: ``||Sigma_m^{1/2} d||``.

        Args:
            direction: ``(B, K, 2)`` vector ``d`` (any unit).
        Returns:
            ``(B, K, M)`` in units of ``d`` times m/s.
        """
        d = direction.unsqueeze(-2)  # (B, K, 1, 2)
        if self.stds is not None:
            var = self.stds.square() * d.square().sum(-1)
        else:
            var = torch.einsum(
                "bkmi,bkmij,bkmj->bkm", d.expand_as(self.means), self.covariances, d.expand_as(self.means)
            )
        # sqrt has an infinite derivative at 0 (d = 0 or a zero covariance); the double `where`
        # keeps the backward pass finite there.
        positive = var > 0
        return torch.where(positive, torch.where(positive, var, torch.ones_like(var)).sqrt(), torch.zeros_like(var))

    def scale_matrix(self) -> Tensor:
        """A matrix square root ``S`` with ``S S^T = Sigma`` per mode, ``(B, K, M, 2, 2)`` m/s."""
        if self.stds is not None:
            eye = torch.eye(2, dtype=self.stds.dtype, device=self.stds.device)
            return self.stds[..., None, None] * eye
        # Closed-form symmetric square root of a 2x2 PSD matrix:
        # sqrt(S) = (S + s I) / t with s = sqrt(det S), t = sqrt(tr S + 2 s); S = 0 gives 0.
        cov = self.covariances
        assert cov is not None  # __post_init__ holds exactly one of stds and covariances
        det = (cov[..., 0, 0] * cov[..., 1, 1] - cov[..., 0, 1] * cov[..., 1, 0]).clamp_min(0.0)
        s = det.sqrt()
        t = (cov[..., 0, 0] + cov[..., 1, 1] + 2.0 * s).clamp_min(0.0).sqrt()
        eye = torch.eye(2, dtype=cov.dtype, device=cov.device)
        safe_t = torch.where(t > 0, t, torch.ones_like(t))
        return torch.where(
            (t > 0)[..., None, None], (cov + s[..., None, None] * eye) / safe_t[..., None, None], 0.0 * cov
        )

    def sample(self, n: int, generator: torch.Generator | None = None) -> Tensor:
        """Draw ``n`` velocities per world and obstacle from the mixture, ``(B, K, n, 2)`` m/s."""
        B, K, M = self.weights.shape
        mode = torch.multinomial(self.weights.reshape(B * K, M), n, replacement=True, generator=generator)
        mode = mode.reshape(B, K, n)
        mean = torch.gather(self.means, 2, mode[..., None].expand(B, K, n, 2))
        eps = torch.randn(B, K, n, 2, generator=generator, dtype=self.means.dtype, device=self.means.device)
        if self.stds is not None:
            return mean + torch.gather(self.stds, 2, mode).unsqueeze(-1) * eps
        scale = torch.gather(self.scale_matrix(), 2, mode[..., None, None].expand(B, K, n, 2, 2))
        return mean + torch.einsum("bknij,bknj->bkni", scale, eps)

    def sample_components(self, n: int, generator: torch.Generator | None = None) -> Tensor:
        """Draw ``n`` velocities from every mode separately, ``(B, K, M, n, 2)`` m/s."""
        B, K, M = self.weights.shape
        eps = torch.randn(B, K, M, n, 2, generator=generator, dtype=self.means.dtype, device=self.means.device)
        if self.stds is not None:
            return self.means.unsqueeze(-2) + self.stds[..., None, None] * eps
        return self.means.unsqueeze(-2) + torch.einsum("bkmij,bkmnj->bkmni", self.scale_matrix(), eps)


def _validate(gmm: GaussianMixture) -> None:
    w, mu = gmm.weights, gmm.means
    if not (torch.is_tensor(w) and w.dim() == 3 and w.is_floating_point()):
        raise ValueError(f"GaussianMixture.weights must be a floating tensor of shape (B, K, M); got {_describe(w)}")
    if not (torch.is_tensor(mu) and mu.shape == w.shape + (2,) and mu.dtype == w.dtype):
        raise ValueError(
            f"GaussianMixture.means must have shape {tuple(w.shape) + (2,)} and dtype {w.dtype}; got {_describe(mu)}"
        )
    if (gmm.covariances is None) == (gmm.stds is None):
        raise ValueError("GaussianMixture needs exactly one of covariances (B, K, M, 2, 2) and stds (B, K, M)")
    tol = 1e3 * torch.finfo(w.dtype).eps
    if not bool(torch.isfinite(w).all() and (w >= 0).all()):
        raise ValueError("GaussianMixture.weights must be finite and >= 0")
    if not bool(((w.sum(-1) - 1.0).abs() <= tol).all()):
        raise ValueError(f"GaussianMixture.weights must sum to 1 over the modes (tolerance {tol:.1e})")
    if not bool(torch.isfinite(mu).all()):
        raise ValueError("GaussianMixture.means must be finite")
    if gmm.stds is not None:
        std = gmm.stds
        if not (torch.is_tensor(std) and std.shape == w.shape and std.dtype == w.dtype):
            raise ValueError(
                f"GaussianMixture.stds must have shape {tuple(w.shape)} and dtype {w.dtype}; got {_describe(std)}"
            )
        if not bool(torch.isfinite(std).all() and (std >= 0).all()):
            raise ValueError("GaussianMixture.stds must be finite and >= 0")
        return
    cov = gmm.covariances
    if not (torch.is_tensor(cov) and cov.shape == w.shape + (2, 2) and cov.dtype == w.dtype):
        raise ValueError(
            f"GaussianMixture.covariances must have shape {tuple(w.shape) + (2, 2)} and dtype {w.dtype}; "
            f"got {_describe(cov)}"
        )
    if not bool(torch.isfinite(cov).all()):
        raise ValueError("GaussianMixture.covariances must be finite")
    scale = 1.0 + cov.abs().amax(dim=(-1, -2))
    a, b, c, d = cov[..., 0, 0], cov[..., 0, 1], cov[..., 1, 0], cov[..., 1, 1]
    if not bool(((b - c).abs() <= tol * scale).all()):
        raise ValueError("GaussianMixture.covariances must be symmetric")
    # A symmetric 2x2 matrix is PSD iff both diagonal entries and the determinant are >= 0.
    psd = (a >= -tol * scale) & (d >= -tol * scale) & (a * d - b * c >= -tol * scale.square())
    if not bool(psd.all()):
        raise ValueError("GaussianMixture.covariances must be positive semidefinite")


def _describe(x: object) -> str:
    if torch.is_tensor(x):
        return f"tensor of shape {tuple(x.shape)} and dtype {x.dtype}"
    return type(x).__name__


#: The paper's pedestrian-motion GMM (§V-A): forward, left and right modes. The single source of
#: these values: the world's motion noise and every safety oracle default to them.
PAPER_GMM_WEIGHTS: tuple[float, float, float] = (0.6, 0.2, 0.2)
#: Isotropic standard deviation of each mode, m/s.
PAPER_GMM_STDS: tuple[float, float, float] = (0.1, 0.2, 0.2)
#: Tangent of the lateral modes' rotation from the nominal direction.
PAPER_GMM_LATERAL_RATIO: float = 0.3


def constant_velocity_gmm(
    velocity: Tensor,
    weights: Sequence[float] = PAPER_GMM_WEIGHTS,
    stds: Sequence[float] = PAPER_GMM_STDS,
    lateral_ratio: float = PAPER_GMM_LATERAL_RATIO,
) -> GaussianMixture:
    """The paper's oracle: a forward mode and two lateral-deviation modes around ``velocity``.

    Mode 0 is the current velocity; modes 1 and 2 are the velocity rotated by ``+atan(lateral_ratio)``
    (to the left) and ``-atan(lateral_ratio)`` (to the right), speed kept. All modes are isotropic.

    Args:
        velocity: ``(B, K, 2)`` m/s current (nominal) obstacle velocity.
        weights: the 3 mode weights (forward, left, right).
        stds: the 3 isotropic standard deviations, m/s.
        lateral_ratio: tangent of the lateral modes' rotation angle.
    Returns:
        A mixture with ``M = 3`` and ``stds`` of shape ``(B, K, 3)``.
    """
    if velocity.dim() != 3 or velocity.shape[-1] != 2:
        raise ValueError(f"velocity must have shape (B, K, 2); got {tuple(velocity.shape)}")
    if len(weights) != 3 or len(stds) != 3:
        raise ValueError(f"weights and stds need 3 entries (forward, left, right); got {len(weights)} and {len(stds)}")
    angle = math.atan(lateral_ratio)
    cos, sin = math.cos(angle), math.sin(angle)
    vx, vy = velocity.unbind(-1)
    left = torch.stack((cos * vx - sin * vy, sin * vx + cos * vy), dim=-1)
    right = torch.stack((cos * vx + sin * vy, -sin * vx + cos * vy), dim=-1)
    B, K, _ = velocity.shape
    return GaussianMixture(
        weights=torch.tensor(weights, dtype=velocity.dtype, device=velocity.device).expand(B, K, 3),
        means=torch.stack((velocity, left, right), dim=-2),
        stds=torch.tensor(stds, dtype=velocity.dtype, device=velocity.device).expand(B, K, 3),
    )
