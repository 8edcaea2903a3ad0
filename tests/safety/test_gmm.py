import math

import pytest
import torch

from marl_crowd.safety.gmm import GaussianMixture, constant_velocity_gmm

F64 = torch.float64


def test_constant_velocity_modes_hand_checked():
    v = torch.tensor([[[1.0, 0.0], [0.3, -1.2]]], dtype=F64)
    gmm = constant_velocity_gmm(v)
    a = math.atan(0.3)
    # v = (1, 0): the lateral modes are (cos a, +-sin a) = (1, +-0.3) / sqrt(1.09).
    expected = (
        torch.tensor([[1.0, 0.0], [1.0, 0.3], [1.0, -0.3]], dtype=F64)
        / torch.tensor([1.0, math.sqrt(1.09), math.sqrt(1.09)], dtype=F64)[:, None]
    )
    torch.testing.assert_close(gmm.means[0, 0], expected)
    means = gmm.means[0, 1]
    torch.testing.assert_close(means[0], v[0, 1])
    torch.testing.assert_close(means.norm(dim=-1), v[0, 1].norm().expand(3))  # speed kept
    cross = v[0, 1, 0] * means[:, 1] - v[0, 1, 1] * means[:, 0]
    dot = (v[0, 1] * means).sum(-1)
    torch.testing.assert_close(torch.atan2(cross, dot), torch.tensor([0.0, a, -a], dtype=F64))
    torch.testing.assert_close(gmm.weights, torch.tensor([0.6, 0.2, 0.2], dtype=F64).expand(1, 2, 3))
    torch.testing.assert_close(gmm.stds, torch.tensor([0.1, 0.2, 0.2], dtype=F64).expand(1, 2, 3))
    assert gmm.means.dtype == F64


def test_constant_velocity_keeps_float32():
    gmm = constant_velocity_gmm(torch.zeros(4, 3, 2))
    assert gmm.means.dtype == gmm.weights.dtype == gmm.stds.dtype == torch.float32
    assert gmm.means.shape == (4, 3, 3, 2)


def test_sample_matches_weights_and_means():
    # At 5 m/s the three modes are >= 7 std apart, so each sample's nearest mean is its mode.
    v = torch.tensor([[[5.0, 0.0]]], dtype=F64)
    gmm = constant_velocity_gmm(v)
    n = 200_000
    z = gmm.sample(n, torch.Generator().manual_seed(0))
    assert z.shape == (1, 1, n, 2)
    mode = (z[0, 0, :, None] - gmm.means[0, 0]).norm(dim=-1).argmin(-1)
    freq = torch.bincount(mode, minlength=3).to(F64) / n
    w = gmm.weights[0, 0]
    se = (w * (1 - w) / n).sqrt()
    assert ((freq - w).abs() <= 4 * se).all(), freq
    for m in range(3):
        zm = z[0, 0, mode == m]
        std = gmm.stds[0, 0, m]
        torch.testing.assert_close(zm.mean(0), gmm.means[0, 0, m], atol=4 * std.item() / math.sqrt(len(zm)), rtol=0)
        torch.testing.assert_close(zm.std(0), std.expand(2), atol=0.01, rtol=0)
    torch.testing.assert_close(gmm.sample(n, torch.Generator().manual_seed(0)), z)  # a seed fixes the draw


def _random_psd(*shape, generator):
    a = torch.randn(*shape, 2, 2, generator=generator, dtype=F64)
    return 0.1 * a @ a.transpose(-1, -2)


def test_full_covariance_sampling_and_scale():
    gen = torch.Generator().manual_seed(1)
    cov = _random_psd(2, 3, 2, generator=gen)
    cov[0, 0, 1] = torch.tensor([[0.04, 0.02], [0.02, 0.01]], dtype=F64)  # singular
    cov[1, 2, 0] = 0.0  # degenerate
    gmm = GaussianMixture(
        weights=torch.tensor([0.3, 0.7], dtype=F64).expand(2, 3, 2),
        means=torch.randn(2, 3, 2, 2, generator=gen, dtype=F64),
        covariances=cov,
    )
    s = gmm.scale_matrix()
    torch.testing.assert_close(s @ s.transpose(-1, -2), cov)
    n = 100_000
    z = gmm.sample_components(n, gen)
    assert z.shape == (2, 3, 2, n, 2)
    centred = z - z.mean(-2, keepdim=True)
    sample_cov = centred.transpose(-1, -2) @ centred / (n - 1)
    torch.testing.assert_close(sample_cov, cov, atol=0.01, rtol=0)
    torch.testing.assert_close(z.mean(-2), gmm.means, atol=0.01, rtol=0)
    d = torch.randn(2, 3, 2, generator=gen, dtype=F64)
    proj = (z * d[:, :, None, None]).sum(-1)
    torch.testing.assert_close(proj.std(-1), gmm.projected_std(d), atol=0.01, rtol=0.02)
    mixed = gmm.sample(n, gen)
    torch.testing.assert_close(mixed.mean(-2), gmm.mean(), atol=0.02, rtol=0)


def test_projected_std_isotropic_equals_full():
    gen = torch.Generator().manual_seed(2)
    stds = torch.rand(3, 4, 3, generator=gen, dtype=F64)
    means = torch.randn(3, 4, 3, 2, generator=gen, dtype=F64)
    w = torch.full((3, 4, 3), 1 / 3, dtype=F64)
    iso = GaussianMixture(w, means, stds=stds)
    full = GaussianMixture(w, means, covariances=stds[..., None, None] ** 2 * torch.eye(2, dtype=F64))
    d = torch.randn(3, 4, 2, generator=gen, dtype=F64)
    d[0, 0] = 0.0
    torch.testing.assert_close(iso.projected_std(d), full.projected_std(d))
    torch.testing.assert_close(iso.projected_std(d), stds * d.norm(dim=-1, keepdim=True))
    torch.testing.assert_close(iso.scale_matrix(), full.scale_matrix())
    # Finite gradient at d = 0.
    d.requires_grad_(True)
    iso.projected_std(d).sum().backward()
    assert torch.isfinite(d.grad).all()


def _gmm(**overrides):
    fields = {"weights": torch.full((1, 2, 2), 0.5), "means": torch.zeros(1, 2, 2, 2), "stds": torch.ones(1, 2, 2)}
    fields.update(overrides)
    return GaussianMixture(**fields)


@pytest.mark.parametrize(
    "overrides, match",
    [
        ({"weights": torch.tensor([[[1.5, -0.5], [0.5, 0.5]]])}, "weights must be finite and >= 0"),
        ({"weights": torch.full((1, 2, 2), 0.4)}, "weights must sum to 1"),
        ({"weights": torch.full((2, 2), 0.5)}, r"weights must be a floating tensor of shape \(B, K, M\)"),
        ({"means": torch.zeros(1, 2, 2, 3)}, "means must have shape"),
        ({"means": torch.full((1, 2, 2, 2), float("nan"))}, "means must be finite"),
        ({"stds": -torch.ones(1, 2, 2)}, "stds must be finite and >= 0"),
        ({"stds": torch.ones(1, 2)}, "stds must have shape"),
        ({"stds": None}, "exactly one of covariances"),
        ({"covariances": torch.eye(2).expand(1, 2, 2, 2, 2)}, "exactly one of covariances"),
    ],
)
def test_validation_errors(overrides, match):
    with pytest.raises(ValueError, match=match):
        _gmm(**overrides)


@pytest.mark.parametrize(
    "cov, match",
    [
        (torch.tensor([[1.0, 2.0], [2.0, 1.0]]), "positive semidefinite"),
        (torch.tensor([[-1.0, 0.0], [0.0, 1.0]]), "positive semidefinite"),
        (torch.tensor([[1.0, 0.5], [0.0, 1.0]]), "symmetric"),
    ],
)
def test_covariance_validation(cov, match):
    with pytest.raises(ValueError, match=match):
        _gmm(stds=None, covariances=cov.expand(1, 2, 2, 2, 2))


def test_constant_velocity_argument_errors():
    with pytest.raises(ValueError, match=r"velocity must have shape \(B, K, 2\)"):
        constant_velocity_gmm(torch.zeros(3, 2))
    with pytest.raises(ValueError, match="need 3 entries"):
        constant_velocity_gmm(torch.zeros(1, 1, 2), weights=(0.5, 0.5))
