"""The pair-sum seam: every SPH sum over a neighbour table in the step goes through here.

Each function below is one sum ``sum_j f(x_ij, ...)`` over the pairs of a
:class:`~torchsph.sph.context.PairGeometry` (queries ``i``, their table's sources ``j``).
Two implementations sit behind each function. The fused custom ops of
:mod:`torchsph.ops.pairs` (C++ / CUDA loops over each row's neighbours, kernel values in
registers, nothing stored per pair, analytic backward) run wherever
:mod:`torchsph.ops.backends` says the compiled kernels are available for the tensors' device
(``TORCHSPH_NEIGHBOR_BACKEND=auto|compiled``) and the call fits them (see :func:`fused_available`);
they never touch the per-pair tensors of :class:`PairGeometry`, so a fused step never builds
them. Otherwise the pure-torch reference below runs: it gathers per-source values into
``(N, K)`` slots and reads the pair geometry (displacements, distances, spiky gradients)
that the :class:`PairGeometry` computes once and shares between the sums of a step. The
reference is the oracle of the fused ops' tests and the fallback
(``TORCHSPH_NEIGHBOR_BACKEND=torch``). Fused: every sum below over fluid pairs (queries =
sources) and the density and pressure sums over boundary pairs; the gradient moment (used
only by the corrected velocity gradient) runs the reference.

* :func:`density_sum` -- ``sum_j m_j W(r_ij)`` (:class:`~torchsph.sph.density.SPHDensity`);
* :func:`viscosity_sum` -- ``sum_j V_j (v_j - v_i) lap W(r_ij)`` (:class:`~torchsph.sph.forces.Viscosity`);
* :func:`pressure_sum` -- ``-sum_j m_j (q_i + q_j) grad W_ij`` (PCISPH, fluid and boundary);
* :func:`concentration_gradient_sum` -- Fickian shifting (:mod:`torchsph.sph.shifting`);
* :func:`gradient_outer_sum`, :func:`gradient_moment_sum`, :func:`weighted_displacement_sum`,
  :func:`kernel_gradient_sum` -- the SPH velocity gradient and curl and the confinement's
  location vectors (:mod:`torchsph.vorticity`).

On CUDA the fused sums run by default only once they have passed their self-check against the
reference on that GPU (:mod:`torchsph.sph.pair_check`, through
:func:`torchsph.ops.backends.kernels_checked`); :func:`implementation` pins one side for a block
of code (the check itself, tests, comparisons).

Units follow the inputs: positions in m, masses in kg, densities in kg/m^dim, ``h`` in m.
Every sum is differentiable with respect to positions and the per-particle values, and
padding slots of the table add exactly zero.
"""

from __future__ import annotations

from collections.abc import Callable

import torch

from ..ops import backends
from ..ops import pairs as fused
from .context import PairGeometry
from .kernels import (
    poly6,
    poly6_constant,
    spiky,
    spiky_constant,
    spiky_from_squared,
    viscosity_laplacian,
    viscosity_laplacian_constant,
)

#: The family name of the fused pair sums in :func:`torchsph.ops.backends.fused_allowed`.
CHECK_FAMILY = "pair_sum"


def implementation(which: str):
    """Context manager: within it run the ``"reference"`` sums everywhere, or the ``"fused"`` ops
    wherever they fit without waiting for their self-check (:func:`torchsph.ops.backends.implementation`)."""
    return backends.implementation(CHECK_FAMILY, which)


def _gather(pairs: PairGeometry, values: torch.Tensor) -> torch.Tensor:
    """Per-source ``values`` ``(Ns, ...)`` in the table's ``(N, K, ...)`` slots (0 on padding)."""
    return pairs.table.gather(values)


def fused_available(pairs: PairGeometry, *values: torch.Tensor | None) -> bool:
    """True when the fused ops can run these pairs with these per-particle ``values``.

    Needs float32 or float64 positions of dim 2 or 3, every tensor (sources, values, table)
    on the positions' device with their dtype (int32 table), and compiled kernels for that
    device (:func:`torchsph.ops.backends.resolve_backend`; ``TORCHSPH_NEIGHBOR_BACKEND=torch``
    turns them off) that have passed their self-check there (CUDA; :func:`implementation`
    overrides both the check and this choice).
    """
    x = pairs.x_query
    if x.dim() != 2 or x.shape[1] not in (2, 3) or x.dtype not in (torch.float32, torch.float64):
        return False
    table = pairs.table
    if table.index.dtype != torch.int32 or table.index.device != x.device or table.count.device != x.device:
        return False
    for t in (pairs.x_source, *values):
        if t is not None and (t.dtype != x.dtype or t.device != x.device):
            return False
    return backends.fused_allowed(CHECK_FAMILY, x.device)


def _is_fluid(pairs: PairGeometry) -> bool:
    """Queries are the sources (the fused fluid ops rely on the table's symmetry: their backward,
    and their CPU forward, which takes each pair once)."""
    return pairs.x_query is pairs.x_source and pairs.table.num_sources == pairs.x_query.shape[0]


def _static_sources(*tensors: torch.Tensor) -> bool:
    """No gradient is asked of these source tensors (the fused boundary ops give none)."""
    return not (torch.is_grad_enabled() and any(t.requires_grad for t in tensors))


def _periods(pairs: PairGeometry) -> list[float]:
    """The ``dim`` periods of the pairs' box (the table's box by default; 0 = open axis)."""
    box = pairs.box if pairs.box is not None else pairs.table.box
    if box is None:
        return [0.0] * pairs.dim
    if box.dim != pairs.dim:
        raise ValueError(f"box has {box.dim} axes but the points have dim {pairs.dim}")
    return [float(v) for v in box.lengths]


def _density_kernel_code(kernel: Callable, h: float, dim: int) -> tuple[int, float] | None:
    if kernel is spiky_from_squared:
        return fused.DENSITY_KERNEL_CODES["spiky"], spiky_constant(h, dim)
    if kernel is poly6:
        return fused.DENSITY_KERNEL_CODES["poly6"], poly6_constant(h, dim)
    return None


def density_sum(pairs: PairGeometry, source_mass: torch.Tensor, kernel: Callable) -> torch.Tensor:
    """``(N,)`` ``sum_j m_j W(r_ij)`` in kg/m^dim.

    Args:
        pairs: the pairs (fluid-fluid with self included, or fluid-boundary).
        source_mass: ``(Ns,)`` source masses in kg (Akinci ``Psi_b`` for boundary sources).
        kernel: the density kernel ``W(r2, h, dim)`` (:func:`torchsph.sph.kernels.density_kernel`).

    Fused for the spiky and poly6 kernels; for boundary sources only when neither their
    positions nor their masses require grad.
    """
    code = _density_kernel_code(kernel, pairs.h, pairs.dim)
    if code is not None and fused_available(pairs, source_mass):
        t = pairs.table
        if _is_fluid(pairs):
            return fused.density_fluid(pairs.x_query, t.index, t.count, source_mass, pairs.h, *code, _periods(pairs))
        if _static_sources(pairs.x_source, source_mass):
            return fused.density_boundary(
                pairs.x_query, pairs.x_source, t.index, t.count, source_mass, pairs.h, *code, _periods(pairs)
            )
    return (_gather(pairs, source_mass) * kernel(pairs.r2, pairs.h, pairs.dim)).sum(1)


def viscosity_sum(pairs: PairGeometry, velocity: torch.Tensor, volume: torch.Tensor) -> torch.Tensor:
    """``(N, dim)`` ``sum_j V_j (v_j - v_i) lap W(r_ij)`` in 1/s (times ``nu``: m/s^2).

    Args:
        pairs: fluid-fluid pairs (queries are the sources).
        velocity: ``(N, dim)`` velocities in m/s.
        volume: ``(N,)`` particle volumes ``m / rho`` in m^dim.
    """
    if _is_fluid(pairs) and fused_available(pairs, velocity, volume):
        t = pairs.table
        c = viscosity_laplacian_constant(pairs.h, pairs.dim)
        return fused.viscosity(pairs.x_query, t.index, t.count, velocity, volume, pairs.h, c, _periods(pairs))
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

    Fused for fluid pairs with ``q_source is q_query``, and for ``q_source=None`` when the
    sources' positions and masses do not require grad.
    """
    if fused_available(pairs, q_query, source_mass):
        t = pairs.table
        c = spiky_constant(pairs.h, pairs.dim)
        if q_source is not None and q_source is q_query and _is_fluid(pairs):
            return fused.pressure_fluid(
                pairs.x_query, t.index, t.count, source_mass, q_query, pairs.h, c, _periods(pairs)
            )
        if q_source is None and _static_sources(pairs.x_source, source_mass):
            return fused.pressure_boundary(
                pairs.x_query, pairs.x_source, t.index, t.count, source_mass, q_query, pairs.h, c, _periods(pairs)
            )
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
    if _is_fluid(pairs) and tensile_n >= 0 and fused_available(pairs, volume):
        t = pairs.table
        c = spiky_constant(pairs.h, pairs.dim)
        return fused.concentration_gradient(
            pairs.x_query, t.index, t.count, volume, pairs.h, c, float(w_dx), float(tensile_r), int(tensile_n),
            _periods(pairs),
        )  # fmt: skip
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

    Fused (``torchsph::field_gradient``) for fluid pairs and a field of ``c = dim`` components.
    """
    if _is_fluid(pairs) and values.dim() == 2 and values.shape[1] == pairs.dim and fused_available(
        pairs, weight, values
    ):
        t = pairs.table
        c = spiky_constant(pairs.h, pairs.dim)
        return fused.field_gradient(pairs.x_query, t.index, t.count, weight, values, pairs.h, c, _periods(pairs))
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

    ``weight``: ``(Ns,)`` per-source weights. Fused (``torchsph::weighted_displacement``) for
    fluid pairs.
    """
    if _is_fluid(pairs) and fused_available(pairs, weight):
        t = pairs.table
        both = fused.weighted_displacement(pairs.x_query, t.index, t.count, weight, _periods(pairs))
        return both[:, :-1], both[:, -1]
    w = _gather(pairs, weight)
    return (w[..., None] * pairs.x_ij).sum(1), w.sum(1)


def kernel_gradient_sum(pairs: PairGeometry, weight: torch.Tensor) -> torch.Tensor:
    """``(N, dim)`` ``sum_j w_j grad_i W_ij``; ``weight``: ``(Ns,)`` per-source weights.

    Fused for fluid pairs, as ``torchsph::concentration_gradient`` without the anti-clumping
    term (``R = 0``, ``n = 0``: the weight is ``w_j`` alone).
    """
    if _is_fluid(pairs) and fused_available(pairs, weight):
        return concentration_gradient_sum(pairs, weight, 1.0, 0.0, 0)
    return (_gather(pairs, weight)[..., None] * pairs.grad_w).sum(1)
