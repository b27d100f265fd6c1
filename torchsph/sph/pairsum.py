"""The pair-sum seam: every SPH sum over a neighbour table in the step goes through here.

Each function below is one sum ``sum_j f(x_ij, ...)`` over the pairs of a
:class:`~torchsph.sph.context.PairGeometry` (queries ``i``, their table's sources ``j``).
What is here is the pure-torch reference: it gathers per-source values into ``(N, K)``
slots and reads the pair geometry (displacements, distances, spiky gradients) that the
:class:`PairGeometry` computes once and shares between the sums of a step. A fused kernel
for a sum replaces its function body here, in one place, for every block that uses it:

* :func:`density_sum` -- ``sum_j m_j W(r_ij)`` (:class:`~torchsph.sph.density.SPHDensity`);
* :func:`viscosity_sum` -- ``sum_j V_j (v_j - v_i) lap W(r_ij)`` (:class:`~torchsph.sph.forces.Viscosity`);
* :func:`pressure_sum` -- ``-sum_j m_j (q_i + q_j) grad W_ij`` (PCISPH, fluid and boundary);
* :func:`concentration_gradient_sum` -- Fickian shifting (:mod:`torchsph.sph.shifting`);
* :func:`gradient_outer_sum`, :func:`gradient_moment_sum`, :func:`weighted_displacement_sum`,
  :func:`kernel_gradient_sum` -- the SPH velocity gradient and curl and the confinement's
  location vectors (:mod:`torchsph.vorticity`).

Units follow the inputs: positions in m, masses in kg, densities in kg/m^dim, ``h`` in m.
Every sum is differentiable with respect to positions and the per-particle values, and
padding slots of the table add exactly zero.
"""

from __future__ import annotations

from collections.abc import Callable

import torch

from .context import PairGeometry
from .kernels import spiky, viscosity_laplacian


def _gather(pairs: PairGeometry, values: torch.Tensor) -> torch.Tensor:
    """Per-source ``values`` ``(Ns, ...)`` in the table's ``(N, K, ...)`` slots (0 on padding)."""
    return pairs.table.gather(values)


def density_sum(pairs: PairGeometry, source_mass: torch.Tensor, kernel: Callable) -> torch.Tensor:
    """``(N,)`` ``sum_j m_j W(r_ij)`` in kg/m^dim.

    Args:
        pairs: the pairs (fluid-fluid with self included, or fluid-boundary).
        source_mass: ``(Ns,)`` source masses in kg (Akinci ``Psi_b`` for boundary sources).
        kernel: the density kernel ``W(r2, h, dim)`` (:func:`torchsph.sph.kernels.density_kernel`).
    """
    return (_gather(pairs, source_mass) * kernel(pairs.r2, pairs.h, pairs.dim)).sum(1)


def viscosity_sum(pairs: PairGeometry, velocity: torch.Tensor, volume: torch.Tensor) -> torch.Tensor:
    """``(N, dim)`` ``sum_j V_j (v_j - v_i) lap W(r_ij)`` in 1/s (times ``nu``: m/s^2).

    Args:
        pairs: fluid-fluid pairs (queries are the sources).
        velocity: ``(N, dim)`` velocities in m/s.
        volume: ``(N,)`` particle volumes ``m / rho`` in m^dim.
    """
    lap = viscosity_laplacian(pairs.r, pairs.h, pairs.dim)
    dv = _gather(pairs, velocity) - velocity[:, None, :]
    return ((_gather(pairs, volume) * lap)[..., None] * dv).sum(1)


def pressure_sum(
    pairs: PairGeometry, q_query: torch.Tensor, source_mass: torch.Tensor, q_source: torch.Tensor | None = None
) -> torch.Tensor:
    """``(N, dim)`` ``-sum_j m_j (q_i + q_j) grad_i W_ij``: the SPH pressure acceleration in m/s^2.

    Args:
        pairs: fluid-fluid or fluid-boundary pairs.
        q_query: ``(N,)`` ``p_i / rho_i^2`` of the queries.
        source_mass: ``(Ns,)`` source masses in kg (``Psi_b`` for a boundary).
        q_source: ``(Ns,)`` ``p_j / rho_j^2`` of the sources; ``None`` for a boundary, whose
            pressure term is the mirrored ``q_i`` alone (Akinci et al. 2012).
    """
    q = q_query[:, None]
    if q_source is not None:
        q = q + _gather(pairs, q_source)
    coeff = _gather(pairs, source_mass) * q
    return -(coeff[..., None] * pairs.grad_w).sum(1)


def concentration_gradient_sum(
    pairs: PairGeometry, volume: torch.Tensor, w_dx: float, tensile_r: float, tensile_n: int
) -> torch.Tensor:
    """``(N, dim)`` ``sum_j V_j (1 + R (W_ij / W(dx))^n) grad_i W_ij`` in 1/m (Lind et al. 2012).

    Args:
        pairs: fluid-fluid pairs, distances at the positions to shift.
        volume: ``(N,)`` volumes in m^dim.
        w_dx: the spiky kernel at the initial spacing, ``W(dx)`` in 1/m^dim.
        tensile_r, tensile_n: the anti-clumping ``R`` and ``n``.
    """
    r = pairs.r
    inside = pairs.table.mask & (r < pairs.h)
    ratio = spiky(r, pairs.h, pairs.dim) / w_dx
    ratio2 = ratio * ratio
    power = ratio2 * ratio2 if tensile_n == 4 else ratio**tensile_n
    weight = _gather(pairs, volume) * (1.0 + tensile_r * power)
    weight = torch.where(inside, weight, torch.zeros_like(weight))
    return (weight[..., None] * pairs.grad_w).sum(1)


def gradient_outer_sum(pairs: PairGeometry, weight: torch.Tensor, values: torch.Tensor) -> torch.Tensor:
    """``(N, dim, c)`` ``sum_j w_j grad_i W_ij (x) (f_j - f_i)``.

    Args:
        weight: ``(Ns,)`` per-source weights (volumes ``V_j`` for an SPH gradient).
        values: ``(N, c)`` the field ``f`` at the particles (queries are the sources).
    """
    wg = _gather(pairs, weight)[..., None] * pairs.grad_w  # (N, K, dim)
    df = _gather(pairs, values) - values[:, None, :]
    return (wg[..., :, None] * df[..., None, :]).sum(1)


def gradient_moment_sum(pairs: PairGeometry, weight: torch.Tensor) -> torch.Tensor:
    """``(N, dim, dim)`` ``sum_j w_j grad_i W_ij (x) (x_j - x_i)`` (minimum images), the gradient moment.

    ``weight``: ``(Ns,)`` per-source weights (volumes: ``c I`` inside a lattice).
    """
    wg = _gather(pairs, weight)[..., None] * pairs.grad_w
    return (wg[..., :, None] * (-pairs.x_ij)[..., None, :]).sum(1)


def weighted_displacement_sum(pairs: PairGeometry, weight: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(sum_j w_j x_ij (N, dim), sum_j w_j (N,))`` with ``x_ij = x_i - x_j`` in m.

    ``weight``: ``(Ns,)`` per-source weights.
    """
    w = _gather(pairs, weight)
    return (w[..., None] * pairs.x_ij).sum(1), w.sum(1)


def kernel_gradient_sum(pairs: PairGeometry, weight: torch.Tensor) -> torch.Tensor:
    """``(N, dim)`` ``sum_j w_j grad_i W_ij``; ``weight``: ``(Ns,)`` per-source weights."""
    return (_gather(pairs, weight)[..., None] * pairs.grad_w).sum(1)
