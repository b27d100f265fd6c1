"""SPH smoothing kernels of Müller, Charypar and Gross (2003), for dim 2 and 3.

All kernels have compact support radius ``h`` (metres): they vanish for ``r >= h``.

* :func:`poly6` -- values (field interpolation), ``W = C (h^2 - r^2)^3``.
* :func:`spiky` -- values, ``W = C_s (h - r)^3``; torchsph's default *density* kernel
  (see :data:`DENSITY_KERNELS` for why).
* :func:`spiky_gradient` -- gradients (pressure), ``grad W = -3 C_s (h - r)^2 x/r``.
* :func:`viscosity_laplacian` -- Laplacian of the viscosity kernel, ``C_v (h - r)``.

Normalisations (``C``) are chosen so that the value kernels integrate to one over the
support in the given dimension and the Laplacian reproduces ``lap |x|^2 = 2 dim``
(its second moment); ``tests/test_kernels.py`` checks both numerically.

Every function accepts squared distances or displacement vectors of any leading shape
and returns tensors of the same leading shape; gradients are safe at ``r = 0``
(the spiky gradient is defined as zero there, which is also its symmetric limit).
"""

from __future__ import annotations

import math

import torch

from ..spatial.pairs import safe_norm

__all__ = [
    "DENSITY_KERNELS",
    "density_kernel",
    "poly6",
    "poly6_constant",
    "safe_norm",
    "spiky",
    "spiky_constant",
    "spiky_from_squared",
    "spiky_gradient",
    "viscosity_kernel",
    "viscosity_laplacian",
    "viscosity_laplacian_constant",
]

_SUPPORTED_DIMS = (2, 3)


def _check_dim(dim: int) -> None:
    if dim not in _SUPPORTED_DIMS:
        raise ValueError(f"dim must be 2 or 3, got {dim!r}")


def poly6_constant(h: float, dim: int) -> float:
    """Normalisation of the poly6 kernel (units 1/m^dim divided by h^6)."""
    _check_dim(dim)
    return 315.0 / (64.0 * math.pi * h**9) if dim == 3 else 4.0 / (math.pi * h**8)


def spiky_constant(h: float, dim: int) -> float:
    """Normalisation ``C_s`` of the spiky kernel ``W = C_s (h - r)^3``."""
    _check_dim(dim)
    return 15.0 / (math.pi * h**6) if dim == 3 else 10.0 / (math.pi * h**5)


def viscosity_laplacian_constant(h: float, dim: int) -> float:
    """Normalisation ``C_v`` of the viscosity-kernel Laplacian ``C_v (h - r)``."""
    _check_dim(dim)
    return 45.0 / (math.pi * h**6) if dim == 3 else 40.0 / (math.pi * h**5)


def poly6(r2: torch.Tensor, h: float, dim: int) -> torch.Tensor:
    """Poly6 kernel value from squared distance.

    Args:
        r2: squared distances ``|x_ij|^2`` in m^2, any shape.
        h: support radius in m.
        dim: 2 or 3.

    Returns:
        ``W`` in 1/m^dim, same shape as ``r2``; zero for ``r2 >= h^2``.
    """
    diff = (h * h - r2).clamp(min=0.0)
    return poly6_constant(h, dim) * diff * diff * diff


def spiky(r: torch.Tensor, h: float, dim: int) -> torch.Tensor:
    """Spiky kernel value ``C_s (h - r)^3`` (1/m^dim) from distances ``r`` in m."""
    diff = (h - r).clamp(min=0.0)
    return spiky_constant(h, dim) * diff * diff * diff


def spiky_gradient(x_ij: torch.Tensor, h: float, dim: int, r: torch.Tensor | None = None) -> torch.Tensor:
    """Gradient of the spiky kernel with respect to ``x_i``.

    Args:
        x_ij: displacements ``x_i - x_j`` in m, shape ``(..., dim)``.
        h: support radius in m.
        dim: 2 or 3 (must equal ``x_ij.shape[-1]``).
        r: optional precomputed ``safe_norm(x_ij)``, shape ``(...)``.

    Returns:
        ``grad_i W(x_ij)`` in 1/m^(dim+1), shape ``(..., dim)``; zero at ``r = 0`` and
        for ``r >= h``. It points from ``j`` towards ``i`` times a negative factor, i.e.
        toward ``j`` (the kernel decreases with distance).
    """
    if r is None:
        r = safe_norm(x_ij)
    diff = (h - r).clamp(min=0.0)
    inv_r = torch.where(r > 0, 1.0 / torch.where(r > 0, r, torch.ones_like(r)), torch.zeros_like(r))
    scale = -3.0 * spiky_constant(h, dim) * diff * diff * inv_r
    return scale.unsqueeze(-1) * x_ij


def viscosity_kernel(r: torch.Tensor, h: float, dim: int) -> torch.Tensor:
    """The (3D) viscosity kernel value of Müller et al. 2003, for reference and tests.

    ``W = 15/(2 pi h^3) (-r^3/(2h^3) + r^2/h^2 + h/(2r) - 1)`` for ``0 < r < h``. Only
    its Laplacian is used by the solver; the 2D Laplacian normalisation is derived from
    the moment condition instead (the 3D value kernel has no exact 2D counterpart).
    """
    if dim != 3:
        raise ValueError("viscosity_kernel value is defined for dim=3 only; use viscosity_laplacian")
    q = r / h
    w = -0.5 * q**3 + q**2 + 0.5 / q - 1.0
    return torch.where(r < h, 15.0 / (2.0 * math.pi * h**3) * w, torch.zeros_like(r))


def viscosity_laplacian(r: torch.Tensor, h: float, dim: int) -> torch.Tensor:
    """Laplacian of the viscosity kernel, ``C_v (h - r)`` for ``r < h`` (1/m^(dim+2))."""
    return viscosity_laplacian_constant(h, dim) * (h - r).clamp(min=0.0)


def spiky_from_squared(r2: torch.Tensor, h: float, dim: int) -> torch.Tensor:
    """Spiky kernel value from squared distances (finite gradient at ``r2 = 0``)."""
    pos = r2 > 0
    r = torch.where(pos, torch.where(pos, r2, torch.ones_like(r2)).sqrt(), torch.zeros_like(r2))
    return spiky(r, h, dim)


#: Kernels usable for the density summation, as functions of squared distance.
#:
#: PCISPH corrects densities with pressure forces along the *spiky* gradient. When the
#: density is summed with the same kernel, the correction moves particles along the
#: gradient of the constraint it enforces and the solve is energy-stable; with poly6
#: densities (the paper's literal choice, Müller et al. 2003) the hydrostatic column
#: gains energy as the solve gets stiffer (more iterations or smaller dt); the figures are
#: in docs/method_choices.md.
DENSITY_KERNELS = {"spiky": spiky_from_squared, "poly6": poly6}


def density_kernel(name: str):
    """The density kernel ``f(r2, h, dim)`` named ``name`` (``"spiky"`` or ``"poly6"``)."""
    if name not in DENSITY_KERNELS:
        raise ValueError(f"density_kernel must be one of {sorted(DENSITY_KERNELS)}, got {name!r}")
    return DENSITY_KERNELS[name]
