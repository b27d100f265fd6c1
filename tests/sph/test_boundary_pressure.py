"""The walls' defaults: ``SPHConfig.boundary_pressure`` (the wall term of the PCISPH pressure
acceleration) and the number of box-wall layers (issue 15, docs/walls.md)."""

import dataclasses

import pytest
import torch

import torchsph
from torchsph.simulator.config import SPHConfig


def compressed_scene():
    sc = torchsph.dam_break(dim=2, particles=(5, 6), spacing=0.05, tank=(0.4, 0.5), dtype=torch.float64)
    g = torch.Generator().manual_seed(0)
    x = sc.state.positions
    x = 0.93 * x + 0.004 * (torch.rand(x.shape, generator=g, dtype=x.dtype) - 0.5) + 0.01
    return sc, sc.state.replace(positions=x)


def test_defaults_are_the_mirrored_term_and_walls_that_fill_the_support_at_the_wall_face():
    from torchsph.sph.boundary import layers_to_fill_support

    assert SPHConfig(dim=3, spacing=0.05).boundary_pressure == "mirror"
    # layer k sits (k + 0.5) spacings behind the wall face and matters while inside h
    assert layers_to_fill_support(0.05, 0.1) == 2  # 3D default h = 2 spacings
    assert layers_to_fill_support(0.02, 0.05) == 2  # 2D default h = 2.5 spacings
    assert layers_to_fill_support(0.05, 0.15) == 3 and layers_to_fill_support(0.05, 0.06) == 1
    sc = torchsph.dam_break(dim=3, particles=(4, 4, 4), spacing=0.05, tank=(0.3, 0.3, 0.3))
    assert sc.boundary.num_particles == 10**3 - 6**3  # a 6^3 interior in two layers


def test_unknown_boundary_pressure_is_refused():
    with pytest.raises(ValueError, match="boundary_pressure"):
        SPHConfig(dim=2, spacing=0.05, boundary_pressure="adami")


@pytest.mark.parametrize("backend", ["torch", "auto"])
def test_mirror_doubles_the_wall_term_and_only_it(monkeypatch, backend):
    """For one pressure field, ``"mirror"`` gives the fluid-fluid term unchanged and twice Akinci's wall term."""
    monkeypatch.setenv("TORCHSPH_NEIGHBOR_BACKEND", backend)
    sc, state = compressed_scene()
    accelerations = {}
    for mode in ("akinci", "mirror"):
        sim = torchsph.Simulator(sc.config.replace(boundary_pressure=mode), sc.boundary, sc.domain)
        sim.fit_capacities(state)
        ctx = sim.step_context(state)
        pressure = 1000.0 * (1.0 + torch.arange(state.num_particles, dtype=state.positions.dtype))
        inv = 1.0 / ctx.density.clamp(min=ctx.rest_density) ** 2
        full = sim.pressure._pressure_acceleration(ctx, pressure, inv)
        fluid_only = sim.pressure._pressure_acceleration(dataclasses.replace(ctx, boundary_pairs=None), pressure, inv)
        accelerations[mode] = (fluid_only, full - fluid_only)
    (fluid_a, wall_a), (fluid_m, wall_m) = accelerations["akinci"], accelerations["mirror"]
    assert float(wall_a.abs().max()) > 0  # the walls take part
    torch.testing.assert_close(fluid_m, fluid_a)
    torch.testing.assert_close(wall_m, 2.0 * wall_a)


def test_mirror_keeps_the_densities():
    """The factor is on the pressure force only: a step's densities do not depend on it."""
    sc, state = compressed_scene()
    densities = []
    for mode in ("akinci", "mirror"):
        sim = torchsph.Simulator(sc.config.replace(boundary_pressure=mode), sc.boundary, sc.domain)
        sim.fit_capacities(state)
        densities.append(sim.step_context(state).density)
    torch.testing.assert_close(densities[0], densities[1])
