"""What one step knows after its neighbour search: shared by all force blocks."""

from __future__ import annotations

import dataclasses

import torch

from .neighbors import NeighborTable
from .pairs import PairGeometry
from .state import ParticleState


@dataclasses.dataclass(frozen=True)
class StepContext:
    """Inputs every force block receives.

    Attributes:
        state: the particle state at the start of the step.
        fluid_pairs: fluid-vs-fluid :class:`PairGeometry` at the step's positions.
        boundary_pairs: fluid-vs-boundary geometry, or ``None`` without boundary.
        boundary_positions: ``(B, dim)`` or ``None``.
        boundary_mass: ``(B,)`` Akinci ``Psi_b`` (kg) or ``None``.
        density: ``(N,)`` densities at the step's positions (kg/m^dim); inactive
            particles carry the rest density so that divisions stay finite.
        rest_density: ``rho0``.
        dt: time step in s.
    """

    state: ParticleState
    fluid_pairs: PairGeometry
    boundary_pairs: PairGeometry | None
    boundary_positions: torch.Tensor | None
    boundary_mass: torch.Tensor | None
    density: torch.Tensor
    rest_density: float
    dt: float

    @property
    def fluid_table(self) -> NeighborTable:
        return self.fluid_pairs.table

    @property
    def boundary_table(self) -> NeighborTable | None:
        return None if self.boundary_pairs is None else self.boundary_pairs.table
