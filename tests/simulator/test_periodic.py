"""Periodic boxes through the simulator (Taylor–Green vortex) and the static boundary table."""

import math

import pytest
import torch

import torchsph
from torchsph.scene.builtin import make_scene, taylor_green_velocity
from torchsph.simulator.config import SPHConfig
from torchsph.spatial.search import find_neighbors


def kinetic_energy(state) -> float:
    return float(0.5 * (state.masses * (state.velocities**2).sum(1)).sum())


def test_config_periodic_is_validated():
    assert SPHConfig(dim=2, spacing=0.05, periodic=[True, False]).periodic == (True, False)
    with pytest.raises(ValueError, match="periodic"):
        SPHConfig(dim=2, spacing=0.05, periodic=(True,))
    with pytest.raises(ValueError, match="periodic"):
        SPHConfig(dim=2, spacing=0.05, periodic=(1, 0))


def test_simulator_rejects_periodic_without_or_with_too_small_domain():
    cfg = SPHConfig(dim=2, spacing=0.05, periodic=(True, True), gravity=(0.0, 0.0))
    with pytest.raises(ValueError, match="domain"):
        torchsph.Simulator(cfg)
    with pytest.raises(ValueError, match="box: periodic axis 0"):
        torchsph.Simulator(cfg, domain=((0.0, 0.0), (0.3, 1.0)))  # 0.3 m < 3 h = 0.375 m


def test_taylor_green_energy_decay_and_particles_stay_in_the_box():
    """2D Taylor–Green vortex, 40 x 40 particles in [0, 1)^2, U = 1 m/s, nu = 0.01 m^2/s.

    Analytic: amplitude exp(-2 nu k^2 t), energy exp(-4 nu k^2 t), k = 2 pi (m^-1). Measured
    over the first 25 steps (t = 0.05 s, analytic amplitude 0.961): mode amplitude / analytic
    1.0012, E / E_analytic 1.0051. The same run with the viscosity 20 % low gives amplitude
    1.0083 (E 1.0196), 20 % high 0.9940 (E 0.9908). Tolerance 0.5 % on the amplitude: a
    viscosity error of about -15 % or +20 % fails it (the old energy-only test, 2 % at
    t = 0.02 s, needed +-63 %). (The 0.1 s run is checked in the next test.)
    """
    scene = make_scene("taylor_green", particles=40)
    sim = scene.simulator()
    state, e0 = scene.state, kinetic_energy(scene.state)
    seam = 0
    for _ in range(25):
        new, diag = sim(state)
        seam += int(((new.positions - state.positions).abs() > 0.5).any(1).sum())  # wrapped across
        state = new
        assert not bool(diag.neighbor_overflow) and int(diag.particles_outside) == 0
    ratio, amplitude = taylor_green_errors(scene, state, e0)
    assert abs(amplitude - 1) < 0.005, amplitude
    assert abs(ratio - 1) < 0.012, ratio
    assert kinetic_energy(state) < e0
    x = state.positions
    assert bool(((x >= 0) & (x < 1)).all())
    assert seam > 0  # the test exercises the seam


def test_taylor_green_follows_the_analytic_decay_for_0p1_s():
    """40 x 40 TGV over 50 steps (t = 0.1 s) with the scene's ``density_reference="mean"``.

    Measured: E / E_analytic = 1.016 (analytic E/E0 = 0.854), Taylor–Green mode amplitude
    0.921 vs 0.924 analytic. Tolerances 4 % on E and 1.5 % on the amplitude. With the
    free-surface ``density_reference="rest"`` the run kept 13 % of E(0) (ratio 0.16): the
    mean-density offset of the strained particle lattice became a uniform pressure that
    braked the flow (see ``torchsph.scene.builtin.taylor_green``). Without particle shifting (the
    scene's default shifting rearranges the lattice around t = 0.1 s; tested below).
    """
    scene = make_scene("taylor_green", particles=40, particle_shifting=0.0)
    assert scene.config.density_reference == "mean"
    sim = scene.simulator()
    state, e0 = scene.state, kinetic_energy(scene.state)
    for _ in range(50):
        state, diag = sim(state)
    assert not bool(diag.nonfinite) and not bool(diag.neighbor_overflow)
    ratio, amplitude = taylor_green_errors(scene, state, e0)
    assert abs(ratio - 1) < 0.04, ratio
    assert abs(amplitude - 1) < 0.015, amplitude
    p = diag.pressure  # signed, zero mean
    assert float(p.min()) < 0 < float(p.max()) and abs(float(p.mean())) < 1e-3 * float(p.abs().max())


@pytest.mark.slow
def test_taylor_green_converges_with_resolution():
    """20 x 20, 40 x 40 and 80 x 80 particles (float64, no shifting) to t = 0.04 s at the same CFL
    number (dt = 4, 2, 1 ms). Measured: the L2 error of the pressure field against the analytic
    ``p = -rho U^2 / 4 (cos 2kx + cos 2ky) exp(-4 nu k^2 t)`` is 21.4 %, 9.7 %, 6.2 % (5.6 % at
    160 x 160: it levels off), and the Taylor-Green mode amplitude is above the analytic by
    0.244 %, 0.159 %, 0.138 %. Tolerances: each pressure error at most 0.75 x the coarser
    one's, the finest under 8 %; the amplitude error falls at each refinement and stays under
    0.3 %. A pressure force 10 % too strong (``PCISPHPressure._pressure_acceleration`` times
    1.1, tried) fails them: the errors become 11.5 %, 5.0 %, 4.5 %, no longer converging.
    """
    pressure_error, amplitude_error = [], []
    for n in (20, 40, 80):
        scene = make_scene("taylor_green", particles=n, dt=0.08 / n, particle_shifting=0.0, dtype=torch.float64)
        sim = scene.simulator()
        state, e0 = scene.state, kinetic_energy(scene.state)
        for _ in range(round(0.04 / scene.config.dt)):
            before, (state, diag) = state, sim(state)
        _, amplitude = taylor_green_errors(scene, state, e0)
        t, nu, k = before.step * scene.config.dt, scene.config.viscosity, 2 * math.pi  # the pressure's step
        kx = k * before.positions.double()
        analytic = -1000.0 / 4 * (torch.cos(2 * kx[:, 0]) + torch.cos(2 * kx[:, 1])) * math.exp(-4 * nu * k * k * t)
        p = diag.pressure - diag.pressure.mean()
        pressure_error.append(float((p - analytic).norm() / analytic.norm()))
        amplitude_error.append(abs(amplitude - 1))
    assert pressure_error[1] < 0.75 * pressure_error[0] and pressure_error[2] < 0.75 * pressure_error[1], pressure_error
    assert pressure_error[2] < 0.08, pressure_error
    assert amplitude_error[0] > amplitude_error[1] > amplitude_error[2], amplitude_error
    assert amplitude_error[0] < 0.003, amplitude_error


def taylor_green_errors(scene, state, e0: float) -> tuple[float, float]:
    """``(E / E_analytic, mode amplitude / analytic)`` of a Taylor-Green ``state`` at its
    ``state.step`` (box side 1 m, ``k = 2 pi``; ``e0`` the initial kinetic energy)."""
    t, nu, k = state.step * scene.config.dt, scene.config.viscosity, 2 * math.pi
    decay = math.exp(-2 * nu * k * k * t)
    x, v = state.positions.double(), state.velocities.double()
    mode = taylor_green_velocity(x)
    amplitude = float((v * mode).sum() / (mode * mode).sum())
    return kinetic_energy(state) / (e0 * decay * decay), amplitude / decay


def closest_pair(state, length: float = 1.0) -> float:
    """Smallest minimum-image distance between two particles of a periodic square (m)."""
    x = state.positions.double()
    d = x[:, None, :] - x[None, :, :]
    d = d - length * torch.round(d / length)
    r2 = (d * d).sum(-1)
    r2.fill_diagonal_(float("inf"))
    return float(r2.min().sqrt())


def test_taylor_green_with_particle_shifting_stays_uniform_and_accurate_to_0p2_s():
    """The scene's default Fickian shifting (``particle_shifting=1.0``, torchsph.sph.shifting).

    Measured (40 x 40): with shifting, at t = 0.2 s (100 steps) E / E_analytic = 1.047, mode
    amplitude 0.990 of analytic, closest pair 0.84 dx (the run stays stable to t = 1 s,
    E / E_analytic 1.065 there; see ``torchsph.scene.builtin.taylor_green``). Without it the
    closest pair is 0.51 dx at t = 0.2 s and the run blows up at t = 0.22-0.26 s.
    Tolerances: 8 % on E, 3 % on the amplitude, closest pair > 0.7 dx with and < 0.6 dx
    without shifting (both at 100 steps, before the blow-up, to keep the test short).
    """
    scene = make_scene("taylor_green", particles=40)
    assert scene.config.particle_shifting == 1.0
    sim = scene.simulator()
    assert sim.shifting is not None
    dx = scene.config.spacing
    state, e0 = scene.state, kinetic_energy(scene.state)
    steps = 100
    for _ in range(steps):
        state, diag = sim(state)
    assert not bool(diag.nonfinite) and not bool(diag.neighbor_overflow) and int(diag.particles_outside) == 0
    ratio, amplitude = taylor_green_errors(scene, state, e0)
    assert abs(ratio - 1) < 0.08, ratio
    assert abs(amplitude - 1) < 0.03, amplitude
    assert closest_pair(state) > 0.7 * dx
    plain = make_scene("taylor_green", particles=40, particle_shifting=0.0)
    psim = plain.simulator()
    assert psim.shifting is None
    pstate = plain.state
    for _ in range(100):
        pstate, _ = psim(pstate)
    assert closest_pair(pstate) < 0.6 * dx


def test_particle_shifting_leaves_a_uniform_lattice_and_restores_a_displaced_particle():
    from torchsph.state import scene_max

    speed = torch.tensor([1.0, 3.0, 2.0, 5.0, 9.0])
    active = torch.tensor([True, True, True, True, False])
    batch = torch.tensor([0, 0, 1, 1, 1])
    assert torch.equal(scene_max(speed, active, batch), torch.tensor([3.0, 3.0, 5.0, 5.0, 5.0]))
    assert float(scene_max(speed, active, None)) == 5.0
    scene = make_scene("taylor_green", particles=24, dtype=torch.float64)
    sim = scene.simulator()
    st, dx = scene.state, scene.config.spacing
    fluid, _ = sim._tables(st)
    rho = sim.density(st.positions, st.masses, fluid)
    shift = sim.shifting
    moved = shift(st.positions, st.velocities, st.masses / rho, fluid, st.active)
    assert float((moved - st.positions).abs().max()) < 1e-9 * dx  # uniform lattice: grad C = 0
    # One particle displaced by 0.2 dx: the shift moves it back toward its lattice site,
    # and an inactive particle is never moved.
    i = 300
    x = st.positions.clone()
    x[i, 0] += 0.2 * dx
    fluid, _ = sim._tables(st.replace(positions=x))
    moved = shift(x, st.velocities, st.masses / rho, fluid, st.active)
    assert float(moved[i, 0] - x[i, 0]) < -1e-4 * dx
    inactive = st.active.clone()
    inactive[i] = False
    moved = shift(x, st.velocities, st.masses / rho, fluid, inactive)
    assert torch.equal(moved[i], x[i])


def test_particle_shifting_is_off_by_default_and_validated():
    cfg = SPHConfig(dim=2, spacing=0.05)
    assert cfg.particle_shifting == 0.0
    for bad in (-0.1, 1000.0, True, "1"):
        with pytest.raises(ValueError, match="particle_shifting"):
            SPHConfig(dim=2, spacing=0.05, particle_shifting=bad)
    scene = make_scene("dam_break", dim=2)
    assert scene.config.particle_shifting == 0.0
    sim = scene.simulator()
    assert sim.shifting is None
    new, _ = sim(scene.state)
    explicit = make_scene("dam_break", dim=2, particle_shifting=0.0)
    new0, _ = explicit.simulator()(explicit.state)
    assert torch.equal(new.positions, new0.positions) and torch.equal(new.velocities, new0.velocities)
    with pytest.raises(ValueError, match="fully periodic box"):  # no free-surface or wall treatment
        make_scene("dam_break", dim=2, particle_shifting=1.0)
    on, off = (make_scene("taylor_green", particles=24, particle_shifting=a) for a in (1.0, 0.0))
    s_on, _ = on.simulator()(on.state)
    s_off, _ = off.simulator()(off.state)
    assert not torch.equal(s_on.positions, s_off.positions)  # the switch does reach the step


def test_density_reference_is_validated_and_scene_mean_is_per_scene():
    from torchsph.state import scene_mean

    assert SPHConfig(dim=2, spacing=0.05).density_reference == "rest"
    with pytest.raises(ValueError, match="density_reference"):
        SPHConfig(dim=2, spacing=0.05, density_reference="average")
    values = torch.tensor([1.0, 3.0, 10.0, 20.0, 100.0])
    active = torch.tensor([True, True, True, True, False])
    batch = torch.tensor([0, 0, 1, 1, 1])
    assert torch.equal(scene_mean(values, active, batch), torch.tensor([2.0, 2.0, 15.0, 15.0, 15.0]))
    assert float(scene_mean(values, active, None)) == 8.5


def test_periodic_simulator_uses_minimum_images():
    # A uniform periodic lattice: every particle, seam or not, has the same density, and a
    # fluid at rest stays at rest.
    scene = make_scene("taylor_green", particles=24, velocity=0.0)
    sim = scene.simulator()
    fluid, solid = sim._tables(scene.state)
    assert solid is None and int(fluid.count.min()) == int(fluid.count.max())
    rho = sim.density(scene.state.positions, scene.state.masses, fluid)
    assert float(rho.max() - rho.min()) < 1e-3 * float(rho.mean())
    new, diag = sim(scene.state)
    assert float(diag.max_speed) < 1e-3


def test_static_boundary_table_is_built_once_and_matches_the_dynamic_search():
    scene = torchsph.dam_break(dim=2, particles=(10, 12), tank=(1.0, 1.0), spacing=0.05)
    sim = scene.simulator()
    x = scene.state.positions
    _, solid = sim._tables(scene.state)
    first = sim._boundary_cells(False)
    _, solid2 = sim._tables(scene.state)
    assert sim._boundary_cells(False) is first  # hashed once
    h = scene.config.support_radius
    ref = find_neighbors(x, sim.boundary_positions, h, sim.boundary_search.capacity, 4096, backend="torch")
    assert torch.equal(solid.index, ref.index) and torch.equal(solid.count, ref.count)
    assert torch.equal(solid2.index, solid.index)
    with torch.no_grad():
        sim.boundary_positions[:, 0] += 0.01  # the boundary changed in place: rebuilt
    _, solid3 = sim._tables(scene.state)
    assert sim._boundary_cells(False) is not first
    ref = find_neighbors(x, sim.boundary_positions, h, sim.boundary_search.capacity, 4096, backend="torch")
    assert torch.equal(solid3.index, ref.index)
