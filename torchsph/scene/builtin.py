"""Built-in scenes. Each returns a :class:`Scene` ready for :class:`~torchsph.Simulator`.

The reference dam break (``dam_break``) matches a common SPlisHSPlasH setup: tank
interior 4.0 x 3.0 x 1.8 m (y up), a block of 33 x 41 x 33 = 44,649 particles at spacing
0.05 m (particle radius 0.025 m) in the corner at the origin, support radius 0.1 m,
rest density 1000 kg/m^3, viscosity 0.01, gravity 9.81 m/s^2, dt 0.002 s.
"""

from __future__ import annotations

import dataclasses
import math

import torch

from ..errors import check_particles, check_positive
from ..simulator.config import SPHConfig
from ..state import BoundaryParticles
from .assemble import Scene, assemble

__all__ = ["SCENES", "Scene", "dam_break", "fluid_block", "hydrostatic_column", "make_scene", "pour", "stream",
           "taylor_green", "taylor_green_velocity"]  # fmt: skip


def fluid_block(lo, counts, spacing: float, dtype=torch.float32, device=None) -> torch.Tensor:
    """``prod(counts)`` lattice points ``lo + (i + 1/2) * spacing`` -- shape ``(N, dim)``.

    Half a spacing from ``lo``: the block's particle volumes fill ``[lo, lo + counts *
    spacing]`` exactly, and a block placed at a wall continues the wall's lattice
    (:func:`torchsph.sph.boundary.box_wall_points`).
    """
    if any(int(c) < 1 for c in counts):
        raise ValueError(f"particle counts (--particles, fluid block sizes) must all be >= 1, got {tuple(counts)}")
    check_particles(
        math.prod(int(c) for c in counts), len(counts), f"a fluid block of {'x'.join(str(int(c)) for c in counts)}",
        "use fewer particles (--particles, fluid_blocks) or a larger spacing",
    )  # fmt: skip
    axes = [float(lo[a]) + (torch.arange(int(c), dtype=torch.float64) + 0.5) * spacing for a, c in enumerate(counts)]
    grid = torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).reshape(-1, len(counts))
    return grid.to(dtype=dtype, device=device)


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
            support of a particle at the wall face (2 at the default h of 2 spacings in 3D
            and 2.5 in 2D).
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
    return assemble("dam_break", config, block, tank, dtype=dtype, device=device, boundary_layers=boundary_layers)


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
    return assemble(
        "hydrostatic_column", config, block, tuple(tank), dtype=dtype, device=device, boundary_layers=boundary_layers
    )


SCENES = {"dam_break": dam_break, "hydrostatic_column": hydrostatic_column}


def make_scene(name: str, **kwargs) -> Scene:
    """Build a built-in scene by name (see :data:`SCENES`)."""
    if name not in SCENES:
        raise ValueError(f"scene must be one of {sorted(SCENES)}, got {name!r}")
    return SCENES[name](**kwargs)


# ---------------------------------------------------------------- obstacle and emitter scenes (issue 5)


def _obstacle(config, obstacle, size: float, centre, device) -> BoundaryParticles:
    """Boundary particles of ``obstacle`` (mesh, path or ``None``: procedural) fitted to ``size`` m at ``centre``.

    In 2D the obstacle is a circle of diameter ``size`` (meshes are 3D only).
    """
    from .obstacles import circle_boundary, default_obstacle, fit_mesh, obstacle_boundary

    h, rho0 = config.support_radius, config.rest_density
    if config.dim == 2:
        if obstacle is not None:
            raise ValueError("obstacle meshes need dim=3 (2D scenes use a circle)")
        return circle_boundary(centre, 0.5 * size, config.spacing, h, rho0, kernel=config.density_kernel)
    mesh = fit_mesh(default_obstacle() if obstacle is None else obstacle, size, centre)
    return obstacle_boundary(mesh, config.spacing, h, rho0, kernel=config.density_kernel)


def pour(
    dim: int = 3,
    particles=None,
    spacing: float = 0.02,
    tank=None,
    obstacle=None,
    obstacle_size: float = 0.24,
    dtype=torch.float32,
    device="cpu",
    boundary_layers: int | None = None,
    **config_overrides,
) -> Scene:
    """Water poured onto an obstacle: a column falls onto a mesh resting on the tank floor.

    Args:
        particles: column counts per axis, default ``(12, 20, 12)`` (3D) / ``(12, 20)`` (2D).
        tank: tank interior in m, default ``(0.6, 0.9, 0.6)`` / ``(0.6, 0.9)``.
        obstacle: a :class:`trimesh.Trimesh` or mesh file path (3D); ``None`` gives
            :func:`torchsph.scene.obstacles.default_obstacle` (a circle in 2D).
        obstacle_size: the obstacle's largest extent in m; it sits centred on the floor.
    """
    check_positive("spacing", spacing)
    particles = tuple(particles or ((12, 20, 12) if dim == 3 else (12, 20)))
    tank = tuple(tank or ((0.6, 0.9, 0.6) if dim == 3 else (0.6, 0.9)))
    if len(particles) != dim or len(tank) != dim:
        raise ValueError(f"particles and tank must have {dim} entries, got {particles} and {tank}")
    config = SPHConfig(dim=dim, spacing=spacing, **config_overrides)
    centre = [0.5 * t for t in tank]
    centre[1] = 0.5 * obstacle_size + spacing
    solid = _obstacle(config, obstacle, obstacle_size, centre, device)
    lo = [0.5 * (t - c * spacing) for t, c in zip(tank, particles)]
    lo[1] = obstacle_size + 3 * spacing
    if lo[1] + particles[1] * spacing > tank[1]:
        raise ValueError(f"particles[1]={particles[1]} do not fit above the obstacle in a tank {tank[1]} m high")
    block = fluid_block(lo, particles, spacing, dtype=torch.float64)
    return assemble(
        "pour", config, block, tank, dtype=dtype, device=device, boundary_layers=boundary_layers, obstacles=[solid]
    )


def stream(
    dim: int = 3,
    particles=None,
    spacing: float = 0.02,
    tank=None,
    obstacle=None,
    obstacle_size: float = 0.2,
    speed: float = 2.0,
    nozzle_radius: float = 0.04,
    emit_time: float = 0.6,
    dtype=torch.float32,
    device="cpu",
    boundary_layers: int | None = None,
    **config_overrides,
) -> Scene:
    """A horizontal water jet from a nozzle hitting an obstacle (emitter-fed, no initial fluid).

    Args:
        particles: not used (the emitter makes the fluid); must be ``None``.
        tank: tank interior in m, default ``(1.0, 0.6, 0.5)`` / ``(1.0, 0.6)``.
        obstacle, obstacle_size: as in :func:`pour`; centred 0.6 of the way along x, on the floor.
        speed: jet speed in m/s; nozzle_radius: in m; emit_time: seconds of emission (sets
            the preallocated particle count, ``rate * emit_time``).
    """
    from .emitters import NozzleEmitter, nozzle_pattern, preallocate

    if particles is not None:
        raise ValueError("stream has no fluid block (particles must be None); the nozzle makes the fluid")
    check_positive("spacing", spacing)
    check_positive("emit_time", emit_time)
    tank = tuple(tank or ((1.0, 0.6, 0.5) if dim == 3 else (1.0, 0.6)))
    if len(tank) != dim:
        raise ValueError(f"tank must have {dim} entries, got {tank}")
    config = SPHConfig(dim=dim, spacing=spacing, **config_overrides)
    centre = [0.5 * t for t in tank]
    centre[0] = 0.6 * tank[0]
    centre[1] = 0.5 * obstacle_size + spacing
    solid = _obstacle(config, obstacle, obstacle_size, centre, device)
    nozzle = [0.5 * t for t in tank]
    nozzle[0] = 2 * spacing
    nozzle[1] = obstacle_size + nozzle_radius + 2 * spacing
    direction = [1.0] + [0.0] * (dim - 1)
    per_layer = len(nozzle_pattern(direction, nozzle_radius, spacing))
    capacity = per_layer * max(1, math.ceil(emit_time * speed / spacing))
    none = torch.zeros(0, dim, dtype=torch.float64)
    scene = assemble("stream", config, none, tank, dtype=dtype, device=device, boundary_layers=boundary_layers,
                     obstacles=[solid])  # fmt: skip
    state, slots = preallocate(scene.state, capacity, nozzle, mass=config.particle_mass())
    emitter = NozzleEmitter(slots, nozzle, direction, speed, nozzle_radius, spacing, config.dt, end_time=emit_time)
    # emit the first layer now (idempotent: the hook at step 0 rewrites the same slots), so
    # the run starts with active particles to size its neighbour tables on
    return dataclasses.replace(scene, state=emitter(state), hooks=[emitter])


SCENES.update(pour=pour, stream=stream)


def taylor_green_velocity(positions: torch.Tensor, amplitude: float = 1.0, phase=(0.0, 0.0), length: float = 1.0):
    """2D Taylor–Green velocity ``(N, 2)`` in m/s at ``positions`` ``(N, 2)`` (m):
    ``u = -U cos(k (x - x0)) sin(k (y - y0))``, ``v = U sin(k (x - x0)) cos(k (y - y0))``,
    ``k = 2 pi / length``, ``U = amplitude`` (m/s), ``(x0, y0) = phase`` (m). With
    ``amplitude=1`` it is the vortex's mode shape, onto which a velocity field projects."""
    k = 2.0 * math.pi / length
    x = k * (positions[:, 0] - phase[0])
    y = k * (positions[:, 1] - phase[1])
    return amplitude * torch.stack([-torch.cos(x) * torch.sin(y), torch.sin(x) * torch.cos(y)], 1)


def taylor_green(
    dim: int = 2,
    particles=40,
    length: float = 1.0,
    velocity: float = 1.0,
    viscosity: float = 0.01,
    spacing: float | None = None,
    dtype=torch.float32,
    device="cpu",
    **config_overrides,
) -> Scene:
    """2D Taylor–Green vortex in a doubly periodic square (no walls, no gravity).

    ``particles`` x ``particles`` lattice points fill ``[0, length)^2`` (spacing
    ``length / particles``); with ``k = 2 pi / length`` the initial velocity is
    ``u = -U cos(k x) sin(k y)``, ``v = U sin(k x) cos(k y)`` (as in LagrangeBench's TGV2D,
    ``Re = U length / nu``). The Navier–Stokes solution decays as ``exp(-2 nu k^2 t)``, so
    the kinetic energy decays as ``E(t) = E(0) exp(-4 nu k^2 t)``.

    The scene sets ``density_reference="mean"`` (:class:`SPHConfig`): in the closed periodic
    box the PCISPH density error is measured against the mean density, so the pressure is
    signed with zero mean, as the analytic ``p = -rho U^2/4 (cos 2kx + cos 2ky)`` is.

    The scene also turns on Fickian particle shifting (``particle_shifting=1.0``,
    :mod:`torchsph.sph.shifting`; ``particle_shifting=0.0`` gives the plain Lagrangian run,
    which strains the lattice until the solve blows up near t = 0.22-0.26 s). Why both
    settings are needed, and how close to the analytic decay the run stays, is measured in
    ``docs/taylor_green.md`` (``python examples/taylor_green.py`` prints the table).

    Args:
        dim: must be 2 (the scene is 2D; the CLI needs ``--dim 2``).
        particles: lattice points per axis, an int or two equal ints (the periodic axes
            need ``length >= 3 h``); ignored when ``spacing`` is given.
        length: box side in m.
        spacing: particle spacing in m; ``length / spacing`` is rounded to whole particles.
        velocity: ``U`` in m/s.
        viscosity: kinematic viscosity ``nu`` in m^2/s.
        config_overrides: any other :class:`SPHConfig` field (dt, ``particle_shifting``,
            default 1.0 here, ...).
    """
    if dim != 2:
        raise ValueError(f"taylor_green is a 2D scene: dim must be 2, got {dim!r}")
    check_positive("length", length)
    if spacing is not None:
        check_positive("spacing", spacing)
        particles = max(1, round(length / spacing))
    counts = {int(particles)} if isinstance(particles, (int, float)) else {int(c) for c in particles}
    if len(counts) != 1 or min(counts) < 1:
        raise ValueError(f"particles must be one count >= 1 (or two equal counts), got {particles!r}")
    particles = counts.pop()
    spacing = length / particles
    config_overrides.setdefault("gravity", (0.0, 0.0))
    config_overrides.setdefault("density_reference", "mean")
    config_overrides.setdefault("particle_shifting", 1.0)
    config = SPHConfig(dim=2, spacing=spacing, viscosity=viscosity, periodic=(True, True), **config_overrides)
    x = fluid_block((0.0, 0.0), (int(particles),) * 2, spacing, dtype=torch.float64)
    v = taylor_green_velocity(x, velocity, length=length)
    return assemble("taylor_green", config, x, (float(length),) * 2, velocities=v, dtype=dtype, device=device)


SCENES.update(taylor_green=taylor_green)
