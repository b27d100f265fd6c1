"""Built-in scenes. Each returns a :class:`Scene` ready for :class:`~torchsph.Simulator`.

The reference dam break (``dam_break``) matches a common SPlisHSPlasH setup: tank
interior 4.0 x 3.0 x 1.8 m (y up), a block of 33 x 41 x 33 = 44,649 particles at spacing
0.05 m (particle radius 0.025 m) in the corner at the origin, support radius 0.1 m,
rest density 1000 kg/m^3, viscosity 0.01, gravity 9.81 m/s^2, dt 0.002 s.
"""

from __future__ import annotations

import dataclasses

import torch

from .boundary import boundary_particles, box_wall_points, layers_to_fill_support
from .config import SPHConfig
from .errors import check_positive
from .prototype import prototype_mass
from .simulator import Simulator
from .state import BoundaryParticles, ParticleState


@dataclasses.dataclass
class Scene:
    """A configured scene: solver settings, initial state, boundary and domain box.

    ``domain`` is the box bounded by the centres of the innermost wall particles (the
    tank interior grown by half a spacing): a fluid particle whose centre leaves it has
    passed through the wall and counts in ``particles_outside``.
    """

    name: str
    config: SPHConfig
    state: ParticleState
    boundary: BoundaryParticles | None
    domain: tuple[tuple[float, ...], tuple[float, ...]]

    def simulator(self, **kwargs) -> Simulator:
        sim = Simulator(self.config, self.boundary, self.domain, **kwargs)
        return sim.to(self.state.positions.device)


def fluid_block(lo, counts, spacing: float, dtype=torch.float32, device=None) -> torch.Tensor:
    """``prod(counts)`` lattice points ``lo + (i + 1/2) * spacing`` -- shape ``(N, dim)``.

    Half a spacing from ``lo``: the block's particle volumes fill ``[lo, lo + counts *
    spacing]`` exactly, and a block placed at a wall continues the wall's lattice
    (:func:`torchsph.boundary.box_wall_points`).
    """
    if any(int(c) < 1 for c in counts):
        raise ValueError(f"particle counts must all be >= 1, got {tuple(counts)}")
    axes = [float(lo[a]) + (torch.arange(int(c), dtype=torch.float64) + 0.5) * spacing for a, c in enumerate(counts)]
    grid = torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).reshape(-1, len(counts))
    return grid.to(dtype=dtype, device=device)


def _scene(name, config, fluid_positions, tank, dtype, device, boundary_layers):
    lo = tuple(0.0 for _ in tank)
    hi = tuple(float(v) for v in tank)
    if boundary_layers is None:
        boundary_layers = layers_to_fill_support(config.spacing, config.support_radius)
    walls = box_wall_points(lo, hi, config.spacing, layers=boundary_layers, dtype=torch.float64)
    mass = prototype_mass(config.spacing, config.support_radius, config.dim, config.rest_density, config.density_kernel)
    boundary = boundary_particles(
        walls, config.support_radius, config.rest_density, volume=mass / config.rest_density
    ).to(device=device, dtype=dtype)
    state = ParticleState.from_positions(fluid_positions.to(dtype=dtype, device=device), mass)
    half = 0.5 * config.spacing
    domain = (tuple(v - half for v in lo), tuple(v + half for v in hi))
    return Scene(name=name, config=config, state=state, boundary=boundary, domain=domain)


def dam_break(
    dim: int = 3,
    particles=None,
    spacing: float = 0.05,
    tank=None,
    dtype=torch.float32,
    device="cpu",
    boundary_layers: int | None = None,
    **config_overrides,
) -> Scene:
    """The reference dam break (defaults above); ``dim=2`` gives its x-y slice.

    Args:
        dim: 2 or 3.
        particles: particle counts per axis; default ``(33, 41, 33)`` (3D) / ``(33, 41)`` (2D).
        spacing: particle spacing in m.
        tank: tank interior size per axis in m; default ``(4.0, 3.0, 1.8)`` / ``(4.0, 3.0)``.
        boundary_layers: layers of wall particles; default: enough to fill the kernel
            support (1 in 3D at h = 2 spacing, 2 in 2D at h = 2.5 spacing).
        config_overrides: any :class:`SPHConfig` field (dt, viscosity, ...).
    """
    check_positive("spacing", spacing)
    particles = tuple(particles or ((33, 41, 33) if dim == 3 else (33, 41)))
    tank = tuple(tank or ((4.0, 3.0, 1.8) if dim == 3 else (4.0, 3.0)))
    if len(particles) != dim or len(tank) != dim:
        raise ValueError(f"particles and tank must have {dim} entries, got {particles} and {tank}")
    for a in range(dim):
        if particles[a] * spacing > tank[a]:
            raise ValueError(
                f"particles[{a}]={particles[a]} at spacing {spacing} m need {particles[a] * spacing:g} m "
                f"but the tank is {tank[a]} m"
            )
    config = SPHConfig(dim=dim, spacing=spacing, **config_overrides)
    block = fluid_block((0.0,) * dim, particles, spacing, dtype=torch.float64)
    return _scene("dam_break", config, block, tank, dtype, device, boundary_layers)


def hydrostatic_column(
    dim: int = 2,
    particles=None,
    spacing: float = 0.02,
    dtype=torch.float32,
    device="cpu",
    boundary_layers: int | None = None,
    **config_overrides,
) -> Scene:
    """A water column filling a narrow tank from wall to wall (for hydrostatic checks).

    Args:
        particles: counts per axis, default ``(20, 40)`` (2D) / ``(8, 20, 8)`` (3D); the tank
            is exactly as wide as the column and twice as high.
    """
    particles = tuple(particles or ((20, 40) if dim == 2 else (8, 20, 8)))
    if len(particles) != dim:
        raise ValueError(f"particles must have {dim} entries, got {particles}")
    config = SPHConfig(dim=dim, spacing=spacing, **config_overrides)
    tank = [c * spacing for c in particles]
    tank[1] *= 2.0
    block = fluid_block((0.0,) * dim, particles, spacing, dtype=torch.float64)
    return _scene("hydrostatic_column", config, block, tuple(tank), dtype, device, boundary_layers)


SCENES = {"dam_break": dam_break, "hydrostatic_column": hydrostatic_column}


def make_scene(name: str, **kwargs) -> Scene:
    """Build a built-in scene by name (see :data:`SCENES`)."""
    if name not in SCENES:
        raise ValueError(f"scene must be one of {sorted(SCENES)}, got {name!r}")
    return SCENES[name](**kwargs)
