"""Physics validation on small CPU systems."""

import math

import numpy as np
import pytest
import torch

import torchsph
from torchsph.scene.builtin import hydrostatic_column


def test_hydrostatic_column_pressure_and_density():
    """A 2D column settles: mean density error < 1 %, pressure within 5 % of rho g depth.

    Tolerance mode (eta = 0.2 %): the fixed 3-iteration mode restarts p from zero each
    step and does not converge a deep column's pressure (see README, "Accuracy").
    Viscosity 0.05 m^2/s damps the start-up sloshing faster (hydrostatics do not depend
    on it); pressures are averaged over 50 steps. Depths from 0.2 m (3 support radii
    below the surface) to 0.5 m (0.1 m above the floor).
    """
    spacing, nx, ny = 0.025, 12, 24
    sc = hydrostatic_column(dim=2, particles=(nx, ny), spacing=spacing, pressure_tolerance=0.002, viscosity=0.05)
    sim = sc.simulator()
    state = sim.run(sc.state, 300, check_every=50)
    height = ny * spacing
    ratios = {}
    errors = []
    for _ in range(50):
        new, diag = sim(state)
        errors.append(float(diag.density_error_mean))
        depth = height - state.positions[:, 1]
        for d0 in (0.2, 0.3, 0.4, 0.5):
            sel = (depth - d0).abs() < spacing
            ratios.setdefault(d0, []).append(float(diag.pressure[sel].mean()) / (1000.0 * 9.81 * d0))
        state = new
    assert np.mean(errors) < 0.01
    for d0, r in ratios.items():
        assert abs(np.mean(r) - 1.0) < 0.05, (d0, np.mean(r))


# Martin & Moyce (1952), Phil. Trans. R. Soc. Lond. A 244:312-324, Fig. 3, column of
# height 2a (n^2 = 2), a = 2.25 in: dimensionless surge front Z = x/a against
# T = t sqrt(2 g / a). Values as tabulated from the figure in PySPH's validation data.
MARTIN_MOYCE_N2_2 = [(0.832, 1.217), (1.219, 1.474), (1.997, 2.292), (2.547, 2.995), (3.345, 4.134)]


@pytest.mark.slow
def test_dam_break_surge_front_follows_martin_moyce():
    """2D collapse of a 0.2 x 0.4 m column against the experimental surge front.

    Tolerance 15 % of Z: the experiment's barrier took a finite time to lift, so its
    early front lags every instantaneous-release simulation (SPH and MPS comparisons,
    e.g. Koshizuka & Oka 1996, show 5-15 % early leads); our front leads by about 10 %
    early and converges to the data by T = 3.3.
    """
    a, s = 0.2, 0.01
    n = round(a / s)
    sc = torchsph.dam_break(dim=2, particles=(n, 2 * n), spacing=s, tank=(6 * a, 3 * a))
    sim = sc.simulator()
    times, fronts = [], []

    def record(step, st, diag):
        times.append(step * sc.config.dt * math.sqrt(2 * 9.81 / a))
        fronts.append((float(st.positions[:, 0].max()) + s / 2) / a)

    state = sim.run(sc.state, 160, check_every=5, callback=record)
    assert state.num_particles == sc.state.num_particles
    for t_exp, z_exp in MARTIN_MOYCE_N2_2:
        z = float(np.interp(t_exp, times, fronts))
        assert abs(z - z_exp) <= 0.15 * z_exp, (t_exp, z, z_exp)


@pytest.mark.slow
def test_dam_break_conserves_particles_and_stays_in_tank():
    sc = torchsph.dam_break(dim=2, particles=(20, 30), spacing=0.02, tank=(1.2, 0.8))
    sim = sc.simulator()
    outside, corrections = [], []

    def record(step, st, d):
        outside.append(int(d["particles_outside"].max()))
        corrections.append(int(d["wall_corrections"].sum()))

    state = sim.run(sc.state, 400, check_every=20, callback=record)
    assert state.num_particles == 600 and bool(state.active.all())
    assert max(outside) == 0
    assert sum(corrections) == 0  # the Akinci walls alone held: the projection never acted
    # No centre ever crosses the innermost wall particles (half a spacing outside the
    # tank interior); measured penetration beyond the wall plane is about 0.2 spacing.
    lo, hi = torch.tensor(sc.domain[0]), torch.tensor(sc.domain[1])
    assert bool(((state.positions >= lo) & (state.positions <= hi)).all())


def test_small_3d_dam_break_runs_and_stays_in_tank():
    sc = torchsph.dam_break(dim=3, particles=(6, 8, 6), spacing=0.05, tank=(0.8, 0.6, 0.4))
    sim = sc.simulator()
    state = sim.run(sc.state, 60, check_every=20)
    _, diag = sim(state)
    assert int(diag.particles_outside) == 0
    assert float(diag.max_speed) < 5.0
    assert float(diag.density_error_mean) < 0.05


def test_density_kernel_energy_stability():
    """Spiky densities keep a stiff PCISPH solve energy-stable; poly6 densities do not.

    This is the measurement behind the default ``density_kernel="spiky"``.
    """
    energies = {}
    for kernel in ("spiky", "poly6"):
        sc = hydrostatic_column(
            dim=2, particles=(10, 20), spacing=0.02, density_kernel=kernel, pressure_iterations=10, dt=0.001
        )
        sim = sc.simulator()
        state = sim.run(sc.state, 250, check_every=50)
        _, diag = sim(state)
        energies[kernel] = float(diag.kinetic_energy)
    assert energies["spiky"] < 0.2 * energies["poly6"], energies
