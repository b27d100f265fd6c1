"""Physics validation on small CPU systems."""


import numpy as np
import pytest
import torch

import torchsph
from torchsph.scene.builtin import hydrostatic_column
from torchsph.scene.surge_front import MARTIN_MOYCE_N2_2, displacement_errors, surge_front

COLUMN_HEIGHT = 0.6  # m: the hydrostatic column is nx x 2 nx particles at spacing 0.6 / (2 nx)



def _settled_column(nx: int = 12, boundary_pressure: str = "mirror"):
    """The 2D column of the hydrostatic tests (``nx`` x ``2 nx`` particles, 0.6 m high) after 300
    steps, with 50 more steps measured: ``(scene, per-step density errors, per-step iterations,
    {depth: mean p / (rho0 g depth)})``, the mean over the particles within one spacing of each depth."""
    ny = 2 * nx
    spacing = COLUMN_HEIGHT / ny
    sc = hydrostatic_column(
        dim=2, particles=(nx, ny), spacing=spacing, pressure_tolerance=0.002, viscosity=0.05,
        boundary_pressure=boundary_pressure,
    )  # fmt: skip
    sim = sc.simulator()
    state = sim.run(sc.state, 300, check_every=50)
    ratios, errors, iterations = {}, [], []
    for _ in range(50):
        new, diag = sim(state)
        errors.append(float(diag.density_error_mean))
        iterations.append(int(diag.pressure_iterations))
        depth = COLUMN_HEIGHT - state.positions[:, 1]
        for d0 in (0.2, 0.3, 0.4, 0.5, 0.55, 0.5875):
            sel = (depth - d0).abs() < spacing
            ratios.setdefault(d0, []).append(float(diag.pressure[sel].mean()) / (1000.0 * 9.81 * d0))
        state = new
    return sc, errors, iterations, {d0: float(np.mean(r)) for d0, r in ratios.items()}


_COLUMN = {}


def settled_column(nx: int = 12, boundary_pressure: str = "mirror"):
    key = (nx, boundary_pressure)
    if key not in _COLUMN:
        _COLUMN[key] = _settled_column(nx, boundary_pressure)
    return _COLUMN[key]


def test_hydrostatic_column_pressure_and_density():
    """A 2D column (12 x 24 particles, 0.6 m) settles: every step's mean density error is below
    the solver's own tolerance (eta = 0.2 %, at most 23 of the 50 allowed iterations measured),
    and the pressure is within 5 % of rho g depth from 3 support radii below the surface down to
    the bottom row: measured p / (rho g d) = 0.958, 0.970, 0.978, 1.002 at d = 0.2 ... 0.5 m,
    1.010 at 0.55 m and 1.026 at the bottom row (the default "mirror" wall term: the floor pushes
    back as a fluid neighbour at the same pressure would, so the bottom row needs no extra
    compression; docs/walls.md).

    Tolerance mode: the fixed 3-iteration mode restarts p from zero each step and does not
    converge a deep column's pressure (see README, "Accuracy"). Viscosity 0.05 m^2/s damps the
    start-up sloshing faster (hydrostatics do not depend on it); pressures are averaged over
    50 steps.
    """
    sc, errors, iterations, ratios = settled_column()
    tolerance = sc.config.pressure_tolerance
    assert tolerance == 0.002
    assert max(errors) < tolerance, max(errors)  # converged every step ...
    assert max(iterations) < sc.config.max_pressure_iterations  # ... and not by giving up
    for d0 in (0.2, 0.3, 0.4, 0.5, 0.55, 0.5875):
        assert abs(ratios[d0] - 1.0) < 0.05, (d0, ratios[d0])


@pytest.mark.xfail(
    strict=True,
    reason="measured: with Akinci's single mirrored wall term the bottom row carries 1.56 x rho g H "
    "(the rows 0.05 m up are within 2 %); the default boundary_pressure='mirror' carries it (test above)",
)
def test_akinci_wall_term_and_the_bottom_row():
    *_, ratios = settled_column(boundary_pressure="akinci")
    assert abs(ratios[0.5875] - 1.0) < 0.1, ratios[0.5875]


@pytest.mark.slow
def test_hydrostatic_pressure_converges_with_resolution():
    """The same 0.6 m column at 6 x 12, 12 x 24 and 24 x 48 particles (spacing 50, 25, 12.5 mm):
    the worst error of the mean pressure at depths 0.2-0.5 m against rho g depth. Measured with
    the default "mirror" wall term: 8.4 %, 4.2 %, 1.2 % (at 0.5, 0.2 and 0.5 m): it halves or
    better with each halving of the spacing (with Akinci's term it stalled near 4 %: 10.4, 3.8,
    3.7 %). Tolerances: the finest below 2.5 % and below half the
    middle one's, the middle below 6 %. A pressure force 10 % too strong
    (``PCISPHPressure._pressure_acceleration`` times 1.1, tried) fails them: 6.8 %, 6.8 %, 8.8 %.
    """
    worst = {}
    for nx in (6, 12, 24):
        *_, ratios = settled_column(nx)
        worst[nx] = max(abs(ratios[d0] - 1.0) for d0 in (0.2, 0.3, 0.4, 0.5))
    assert worst[24] < 0.025 and worst[24] < 0.5 * worst[12], worst
    assert worst[12] < 0.06, worst


# Martin & Moyce (1952), n^2 = 2: MARTIN_MOYCE_N2_2 in torchsph/scene/surge_front.py (the data, the
# run and the errors, shared with benchmarks/surge_front.py; docs/surge_front.md).
# Measured with this code (dt 2 ms, the default "mirror" wall term): the relative error of the
# front displacement Z - 1 against the experiment's at the five data points T = 0.83, 1.22, 2.00,
# 2.55, 3.35:
#   a = 0.1 m, dx = a/10: +18.5 %, +14.8 %, +4.1 %, +1.1 %, -1.1 %
#   a = 0.1 m, dx = a/20: +24.2 %, +18.4 %, +5.6 %, +2.8 %, +0.4 %
#   a = 0.2 m, dx = a/10: +27.9 %, +22.1 %, +13.9 %, +11.0 %, +5.7 %
#   a = 0.2 m, dx = a/20: +39.9 %, +32.3 %, +15.9 %, +11.7 %, +8.6 %
# (with Akinci's wall term: +45/+29/+8.5/+4.6/+2.2, +37/+27/+10/+5.9/+2.7, +57/+37/+15/+12/+9.2 and
# +58/+40/+18/+13/+9.4 %). The simulated front leads almost everywhere (instantaneous release; the
# experiment's barrier took time to lift), most at the start. Tolerances: from T = 2 on, -5 % to
# +25 %; before, -5 % to +75 %. A gravity 20 % low fails them (tried with Akinci's term), as does any front that lags
# the experiment. Issue 15 owns closing the gap: tighten these bands when it does; do not loosen
# them without a measurement. The causes, measured at a = 0.25 and 1 m (benchmarks/surge_front.py):
# docs/surge_front.md.
MARTIN_MOYCE_BANDS = [(0.0, 1.5, -0.05, 0.75), (1.5, 4.0, -0.05, 0.25)]  # T from, T to, low, high


@pytest.mark.slow
@pytest.mark.parametrize("a,n", [(0.1, 10), (0.1, 20), (0.2, 10), (0.2, 20)])
def test_dam_break_surge_front_follows_martin_moyce(a, n):
    """2D collapse of an a x 2a column (a = 0.1 and 0.2 m) at dx = a/10 and a/20 against the
    experimental surge front, with the tolerance on the front's displacement Z - 1 (Z starts
    at 1: a tolerance on Z itself accepted anything from -84 % to +84 % of the early displacement).
    """
    sc, state, times, fronts = surge_front(a, n)
    assert state.num_particles == sc.state.num_particles and times[-1] > MARTIN_MOYCE_N2_2[-1][0]
    errors = displacement_errors(times, fronts)
    for (t_exp, _), err in zip(MARTIN_MOYCE_N2_2, errors):
        (low, high), = [(lo, hi) for t0, t1, lo, hi in MARTIN_MOYCE_BANDS if t0 <= t_exp < t1]
        assert low <= err <= high, (t_exp, [round(e, 3) for e in errors])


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


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["mirror", pytest.param("akinci", marks=pytest.mark.xfail(strict=True))])
def test_mirrored_wall_pressure_holds_the_2d_column_at_the_far_wall(mode):
    """The 2D column of docs/walls.md (a = 0.25 m at a/40, dt 2 ms, projection off) through step 180,
    when its front reaches the far wall at about one spacing per step: with Akinci's wall term 11
    particles are beyond the wall particles (strict xfail), with the mirrored one none (measured:
    1 at step 200, against 35)."""
    a, n = 0.25, 40
    sc = torchsph.dam_break(dim=2, particles=(n, 2 * n), spacing=a / n, tank=(4 * a, 2.5 * a), boundary_pressure=mode)
    sim = sc.simulator(enforce_domain=False, track_enstrophy=False)
    state = sim.run(sc.state, 180, check_every=20)
    lo, hi = torch.tensor(sc.domain[0]), torch.tensor(sc.domain[1])
    outside = int((~((state.positions >= lo) & (state.positions <= hi)).all(1)).sum())
    assert outside == 0, outside


@pytest.mark.parametrize(
    "walls",
    [
        {},  # the defaults: "mirror" wall term, 2 wall layers in 3D
        pytest.param({"boundary_pressure": "akinci", "boundary_layers": 1}, marks=pytest.mark.xfail(strict=True)),
        pytest.param({"boundary_layers": 1}, marks=pytest.mark.xfail(strict=True)),
    ],
    ids=["defaults", "akinci-1-layer", "mirror-1-layer"],
)
def test_block_thrown_at_the_lid_stays_in_the_3d_tank(walls):
    """A 6 x 6 x 6 block thrown up at 10 m/s into the lid of a 0.4 x 0.8 x 0.4 m tank, 100 steps with
    the projection off (docs/walls.md, "Two wall layers in 3D"). Measured: 0 particles ever
    outside with the defaults; 33 with Akinci's wall term on one layer (the walls before issue
    15's fix; strict xfail), 7 with the mirrored term on one layer (strict xfail)."""
    sc = torchsph.dam_break(dim=3, particles=(6, 6, 6), spacing=0.05, tank=(0.4, 0.8, 0.4), **walls)
    up = torch.zeros_like(sc.state.velocities)
    up[:, 1] = 10.0
    sim = sc.simulator(enforce_domain=False, track_enstrophy=False)
    outside = []
    sim.run(sc.state.replace(velocities=up), 100, check_every=10,
            callback=lambda step, st, d: outside.append(int(d["particles_outside"].max())))  # fmt: skip
    assert max(outside) == 0, outside


@pytest.mark.slow
def test_reference_3d_dam_break_holds_without_the_projection():
    """The 44,649-particle reference dam break, 1 s (500 steps) at the defaults with the wall
    projection off: no particle outside the tank after any step (measured: 0; with Akinci's
    wall term on one layer 2 are out by step 110, with the mirrored term on one layer the
    first leaves at step 375, when the far-wall impact throws particles at 20-24 m/s), and the
    peak speed below 25 m/s (measured 20.73 m/s at step 325; SPlisHSPlasH's PCISPH on the same
    scene peaks at 23.27 m/s at step 300, docs/walls.md). About 3 minutes on 2 threads."""
    sc = torchsph.dam_break(dim=3)
    assert sc.state.num_particles == 44649
    sim = sc.simulator(enforce_domain=False, track_enstrophy=False)
    outside, peak = [], []

    def record(step, st, d):
        outside.append(int(d["particles_outside"].max()))
        peak.append(float(d["max_speed"].max()))

    sim.run(sc.state, 500, check_every=25, callback=record)
    assert max(outside) == 0, outside
    assert max(peak) < 25.0, max(peak)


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
