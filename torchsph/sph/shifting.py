"""Fickian particle shifting (particle regularisation) for closed, fully periodic boxes.

A Lagrangian particle arrangement is strained by the flow it carries: in the Taylor–Green
vortex the lattice is stretched along the outgoing directions of the hyperbolic points
until pairs come within half a spacing and the PCISPH solve (calibrated on the unstrained
lattice) blows up. Shifting moves each particle a little, every step, down the gradient of
the particle concentration, which keeps the arrangement uniform.

The form is the Fickian shift of Lind et al. (2012) with the diffusion coefficient of
Skillen et al. (2013)::

    grad C_i = sum_j V_j (1 + R (W_ij / W(dx))^n) grad_i W_ij          (1/m)
    dr_i     = -D_i grad C_i,    D_i = A h |u|max dt                    (m; D in m^2)

* ``C`` is the particle concentration, ``V_j = m_j / rho_j`` (m^dim), ``W`` the spiky
  kernel with support ``h`` (:mod:`torchsph.sph.kernels`), ``dx`` the initial spacing;
  ``R = 0.2``, ``n = 4`` is the anti-clumping term of Lind et al. (after Monaghan's
  tensile-instability correction).
* ``A`` (dimensionless) is :attr:`torchsph.simulator.config.SPHConfig.particle_shifting`; ``|u|max``
  is the largest speed among the active particles of the particle's scene (m/s), so the
  shift per step is a fixed fraction of how far the fastest particle is advected and it
  vanishes with the flow. Skillen et al. quote ``A`` of order 1-6 with *their* smoothing
  length (half the support); here ``h`` is the support radius (``2.5 dx`` in 2D).
* Each shift is limited to ``max_shift * dx`` (default 0.2 dx), a safeguard (see
  docs/method_choices.md).

References: S. J. Lind, R. Xu, P. K. Stansby, B. D. Rogers, "Incompressible smoothed
particle hydrodynamics for free-surface flows: a generalised diffusion-based algorithm for
stability and validations for impulsive flows and propagating waves", J. Comput. Phys. 231
(2012) 1499-1523. A. Skillen, S. Lind, P. K. Stansby, B. D. Rogers, "Incompressible smoothed
particle hydrodynamics (SPH) with reduced temporal noise and generalised Fickian smoothing
applied to body-water slam and efficient wave-body interaction", Comput. Methods Appl.
Mech. Engrg. 265 (2013) 163-173.

Not for free surfaces: there the concentration gradient points out of the fluid and the
shift must be restricted to the surface tangent (Lind et al.), which this module does not
do; :class:`torchsph.simulator.config.SPHConfig` keeps it off by default. Velocities are not
re-interpolated to the shifted positions (the first-order Taylor correction of Lind et al.):
the shifts are a few thousandths of a spacing per step (docs/method_choices.md).

Everything is plain, differentiable torch code without host synchronisation. The shift uses
the step's fluid neighbour table (built at the step start) with distances recomputed at
the integrated positions; pairs that entered the support during the step are missed, at
``r`` close to ``h`` where the spiky gradient vanishes quadratically.
"""

from __future__ import annotations

import torch
from torch import nn

from ..spatial.box import PeriodicBox
from ..spatial.pairs import safe_norm
from ..spatial.table import NeighborTable
from ..state import scene_max
from .context import pair_geometry
from .kernels import spiky
from .pairsum import concentration_gradient_sum

#: Lind et al. (2012) anti-clumping term ``1 + R (W_ij / W(dx))^n``.
SHIFT_TENSILE_R = 0.2
SHIFT_TENSILE_N = 4


class ParticleShifting(nn.Module):
    """The Fickian shift ``dr_i = -A h |u|max dt grad C_i`` (module docstring).

    Args:
        coefficient: ``A`` (dimensionless, > 0).
        spacing: initial particle spacing ``dx`` in m.
        support_radius: ``h`` in m.
        dim: 2 or 3.
        dt: time step in s.
        box: periodic box for minimum-image displacements (default: the table's).
        max_shift: cap on ``|dr_i|`` as a fraction of ``dx``.
    """

    def __init__(
        self,
        coefficient: float,
        spacing: float,
        support_radius: float,
        dim: int,
        dt: float,
        box: PeriodicBox | None = None,
        max_shift: float = 0.2,
    ):
        super().__init__()
        self.coefficient = float(coefficient)
        self.spacing = float(spacing)
        self.h = float(support_radius)
        self.dim = int(dim)
        self.dt = float(dt)
        self.box = box
        self.max_shift = float(max_shift)
        self.w_dx = float(spiky(torch.tensor(self.spacing, dtype=torch.float64), self.h, self.dim))

    def concentration_gradient(self, x: torch.Tensor, volumes: torch.Tensor, table: NeighborTable) -> torch.Tensor:
        """``(N, dim)`` ``grad C_i`` in 1/m at positions ``x`` ``(N, dim)`` (m) with particle
        volumes ``volumes`` ``(N,)`` (m^dim), through ``table`` (distances recomputed from ``x``)."""
        pairs = pair_geometry(x, x, table, self.h, self.box)
        return concentration_gradient_sum(pairs, volumes, self.w_dx, SHIFT_TENSILE_R, SHIFT_TENSILE_N)

    def forward(
        self,
        x: torch.Tensor,
        velocities: torch.Tensor,
        volumes: torch.Tensor,
        table: NeighborTable,
        active: torch.Tensor,
        batch: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Shifted positions ``(N, dim)`` in m (not wrapped into a periodic box).

        Args:
            x: ``(N, dim)`` positions after integration (m).
            velocities: ``(N, dim)`` velocities after integration (m/s), for ``|u|max``.
            volumes: ``(N,)`` particle volumes ``m / rho`` (m^dim).
            table: the step's fluid neighbour table (only same-scene, active pairs).
            active: ``(N,)`` bool; inactive particles are not moved.
            batch: optional ``(N,)`` scene ids (``|u|max`` per scene).
        """
        speed = safe_norm(velocities)
        umax = scene_max(speed, active, batch)
        diffusion = self.coefficient * self.h * self.dt * umax  # m^2, (N,) or 0-dim
        if diffusion.dim() == 1:
            diffusion = diffusion[:, None]
        dr = -diffusion * self.concentration_gradient(x, volumes, table)
        cap = self.max_shift * self.spacing
        norm = safe_norm(dr)
        scale = cap / torch.maximum(norm, torch.full_like(norm, cap))
        dr = dr * scale[:, None]
        return torch.where(active[:, None], x + dr, x)
