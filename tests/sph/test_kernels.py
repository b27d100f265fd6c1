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


def _on_axis(r, dim):
    """Displacements ``(n, dim)`` of length ``r`` along the first axis."""
    x = torch.zeros(len(r), dim, dtype=torch.float64)
    x[:, 0] = r
    return x


@pytest.mark.parametrize("dim", [2, 3])
def test_spiky_gradient_first_moment(dim):
    # -int x_a dW/dx_b dV = delta_ab: by symmetry -int r dW/dr dV / dim for a = b, with dW/dr
    # read from the library's spiky_gradient along an axis (x / r = e_0 there).
    def minus_r_dw_dr(r):
        return -r * K.spiky_gradient(_on_axis(r, dim), H, dim)[:, 0]

    assert radial_integral(minus_r_dw_dr, H, dim) / dim == pytest.approx(1.0, rel=1e-6)
    # The off-diagonal moment -int x_0 dW/dx_1 dV vanishes: dW/dx_1 is zero on the x_0 axis
    # and odd in x_1 elsewhere; checked on a ring at 45 degrees.
    r = torch.linspace(0.01, 0.99, 50, dtype=torch.float64) * H
    diag = torch.zeros(50, dim, dtype=torch.float64)
    diag[:, 0] = diag[:, 1] = r / math.sqrt(2)
    g = K.spiky_gradient(diag, H, dim)
    assert torch.allclose(g[:, 0], g[:, 1], rtol=1e-12) and (g[:, 0] < 0).all()  # points back toward j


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
def test_poly6_gradient_matches_the_analytic_gradient_and_finite_differences(dim):
    """The gradient of the library's poly6 (through autograd, as the solver's torch path takes
    it) against the closed form ``grad W = -6 C (h^2 - r^2)^2 x`` with C written out here
    (4 / (pi h^8) in 2D, 315 / (64 pi h^9) in 3D), and against central differences of the
    library's values; points beyond the support have zero gradient."""
    torch.manual_seed(1)
    x = (torch.rand(40, dim, dtype=torch.float64) - 0.5) * 2.4 * H / math.sqrt(dim)
    x.requires_grad_()
    (grad,) = torch.autograd.grad(K.poly6((x * x).sum(-1), H, dim).sum(), x)
    x = x.detach()
    r2 = (x * x).sum(-1)
    inside = r2 < H * H
    assert 5 < int(inside.sum()) < 40  # both sides of the support edge
    c = 4.0 / (math.pi * H**8) if dim == 2 else 315.0 / (64.0 * math.pi * H**9)
    exact = torch.where(inside, -6.0 * c * (H * H - r2) ** 2, torch.zeros_like(r2))[:, None] * x
    assert torch.allclose(grad, exact, rtol=1e-10, atol=1e-12 * float(exact.abs().max()))
    eps = 1e-6 * H
    for a in range(dim):
        e = torch.zeros(dim, dtype=torch.float64)
        e[a] = eps
        fd = (K.poly6(((x + e) ** 2).sum(-1), H, dim) - K.poly6(((x - e) ** 2).sum(-1), H, dim)) / (2 * eps)
        assert torch.allclose(fd, exact[:, a], rtol=1e-5, atol=1e-7 * float(exact.abs().max()))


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
