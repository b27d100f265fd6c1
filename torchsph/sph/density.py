"""SPH density summation with Akinci boundary contributions."""

from __future__ import annotations

import torch
from torch import nn

from ..spatial.table import NeighborTable
from .context import pair_geometry
from .kernels import density_kernel
from .pairsum import density_sum


class SPHDensity(nn.Module):
    """``rho_i = sum_j m_j W(x_ij) + sum_b Psi_b W(x_ib)``.

    Args:
        support_radius: ``h`` in m.
        dim: 2 or 3.
        kernel: ``"spiky"`` (default) or ``"poly6"``; see
            :data:`torchsph.sph.kernels.DENSITY_KERNELS`.
    """

    def __init__(self, support_radius: float, dim: int, kernel: str = "spiky"):
        super().__init__()
        self.h = float(support_radius)
        self.dim = int(dim)
        self.kernel_name = kernel
        self.kernel = density_kernel(kernel)

    def forward(
        self,
        positions: torch.Tensor,
        masses: torch.Tensor,
        fluid_table: NeighborTable,
        boundary_positions: torch.Tensor | None = None,
        boundary_mass: torch.Tensor | None = None,
        boundary_table: NeighborTable | None = None,
    ) -> torch.Tensor:
        """Densities ``(N,)`` in kg/m^dim at ``positions`` ``(N, dim)``.

        ``masses`` ``(N,)`` kg; the fluid table is fluid-vs-fluid (self included), the
        boundary table fluid-vs-boundary. Padding slots gather zero mass, so they add 0.
        """
        rho = density_sum(pair_geometry(positions, positions, fluid_table, self.h), masses, self.kernel)
        if boundary_table is not None:
            pairs = pair_geometry(positions, boundary_positions, boundary_table, self.h)
            rho = rho + density_sum(pairs, boundary_mass, self.kernel)
        return rho
