"""The prototype particle: a particle inside a perfect lattice neighbourhood.

PCISPH precomputes its pressure-correction factor ``delta`` on such a particle
(Solenthaler & Pajarola 2009), and torchsph also calibrates the particle mass on it so
that a particle in the interior of a freshly sampled block has exactly the rest density.
"""

from __future__ import annotations

import itertools

import torch

from .kernels import density_kernel


def lattice_offsets(spacing: float, radius: float, dim: int) -> torch.Tensor:
    """Offsets of a regular lattice with ``spacing`` strictly within ``radius``.

    Returns ``(M, dim)`` float64, the origin (the particle itself) included.
    """
    n = int(radius / spacing) + 1
    rng = range(-n, n + 1)
    pts = torch.tensor(list(itertools.product(rng, repeat=dim)), dtype=torch.float64) * spacing
    return pts[(pts * pts).sum(-1) < radius * radius]


def lattice_neighbor_count(spacing: float, radius: float, dim: int) -> int:
    """Neighbours (self included) of a lattice particle; used to reject too-small radii."""
    return int(lattice_offsets(spacing, radius, dim).shape[0])


def prototype_mass(spacing: float, radius: float, dim: int, rest_density: float, kernel: str = "spiky") -> float:
    """Mass (kg, or kg/m^2... per unit depth in 2D) giving ``rest_density`` at a lattice
    particle: ``rho0 / sum_j W(x_j)`` with the density kernel ``kernel``."""
    off = lattice_offsets(spacing, radius, dim)
    return float(rest_density / density_kernel(kernel)((off * off).sum(-1), radius, dim).sum())
