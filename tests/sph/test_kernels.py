"""Kernels: normalisation, moment conditions and gradients, by numerical quadrature."""

import math

import pytest
import torch

from torchsph.sph import kernels as K

H = 0.37  # an awkward support radius on purpose


def radial_integral(f, h, dim, n=200001):
    """Integral of a radial function over the ball of radius h (trapezoid in r, float64)."""
    r = torch.linspace(0.0, h, n, dtype=torch.float64)
    shell = 2 * math.pi * r if dim == 2 else 4 * math.pi * r * r
    return torch.trapezoid(f(r) * shell, r).item()


@pytest.mark.parametrize("dim", [2, 3])
def test_poly6_integrates_to_one(dim):
    assert radial_integral(lambda r: K.poly6(r * r, H, dim), H, dim) == pytest.approx(1.0, rel=1e-6)


@pytest.mark.parametrize("dim", [2, 3])
def test_spiky_integrates_to_one(dim):
    assert radial_integral(lambda r: K.spiky(r, H, dim), H, dim) == pytest.approx(1.0, rel=1e-6)


def test_viscosity_kernel_integrates_to_one_3d():
    # The 1/r term is integrable in 3D; avoid r = 0 exactly.
    val = radial_integral(lambda r: K.viscosity_kernel(r.clamp(min=1e-12), H, 3), H, 3)
    assert val == pytest.approx(1.0, rel=1e-4)


@pytest.mark.parametrize("dim", [2, 3])
def test_viscosity_laplacian_second_moment(dim):
    # A consistent Laplacian reproduces lap |x|^2 = 2 dim: int |x|^2 lapW dV = 2 dim.
    assert radial_integral(lambda r: r * r * K.viscosity_laplacian(r, H, dim), H, dim) == pytest.approx(
        2 * dim, rel=1e-6
    )


def test_viscosity_laplacian_matches_laplacian_of_kernel_3d():
    r = torch.linspace(0.2 * H, 0.9 * H, 7, dtype=torch.float64)
    eps = 1e-4 * H
    f = lambda s: K.viscosity_kernel(s, H, 3)  # noqa: E731
    lap_fd = (f(r + eps) - 2 * f(r) + f(r - eps)) / eps**2 + 2 / r * (f(r + eps) - f(r - eps)) / (2 * eps)
    assert torch.allclose(K.viscosity_laplacian(r, H, 3), lap_fd, rtol=1e-5)


@pytest.mark.parametrize("dim", [2, 3])
def test_spiky_gradient_first_moment(dim):
    # -int x_a dW/dx_b dV = delta_ab; by symmetry it is -int r dW/dr dV / dim for a = b.
    c = K.spiky_constant(H, dim)
    val = radial_integral(lambda r: -r * (-3 * c * (H - r) ** 2), H, dim) / dim
    assert val == pytest.approx(1.0, rel=1e-6)


@pytest.mark.parametrize("dim", [2, 3])
def test_spiky_gradient_matches_finite_differences(dim):
    torch.manual_seed(0)
    x = (torch.rand(20, dim, dtype=torch.float64) - 0.5) * 1.6 * H / math.sqrt(dim)
    x = x[K.safe_norm(x) > 1e-3]
    g = K.spiky_gradient(x, H, dim)
    eps = 1e-6
    for a in range(dim):
        e = torch.zeros(dim, dtype=torch.float64)
        e[a] = eps
        fd = (K.spiky(K.safe_norm(x + e), H, dim) - K.spiky(K.safe_norm(x - e), H, dim)) / (2 * eps)
        assert torch.allclose(g[:, a], fd, rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("dim", [2, 3])
def test_poly6_gradient_matches_finite_differences(dim):
    torch.manual_seed(1)
    x = ((torch.rand(10, dim, dtype=torch.float64) - 0.5) * H).requires_grad_()
    torch.autograd.gradcheck(lambda y: K.poly6((y * y).sum(-1), H, dim), (x,))


def test_safe_gradients_at_zero_distance():
    x = torch.zeros(1, 3, dtype=torch.float64, requires_grad=True)
    g = K.spiky_gradient(x, H, 3)
    assert torch.equal(g, torch.zeros_like(g))
    g.sum().backward()
    assert torch.isfinite(x.grad).all()


def test_kernels_vanish_outside_support():
    r = torch.tensor([H, 1.5 * H], dtype=torch.float64)
    for dim in (2, 3):
        assert torch.all(K.poly6(r * r, H, dim) == 0)
        assert torch.all(K.spiky(r, H, dim) == 0)
        assert torch.all(K.viscosity_laplacian(r, H, dim) == 0)


def test_bad_dim_is_rejected():
    with pytest.raises(ValueError, match="dim must be 2 or 3"):
        K.poly6(torch.zeros(1), H, 4)
