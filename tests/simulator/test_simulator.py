"""Simulator: differentiability, synchronisation-free step, devices, dtypes, diagnostics."""

import pytest
import torch
from sync_detector import SyncDetector
from torch.func import functional_call

import torchsph
from torchsph.scene.builtin import hydrostatic_column


def jittered_scene(dtype=torch.float64, seed=0):
    sc = torchsph.dam_break(dim=2, particles=(5, 6), spacing=0.05, tank=(0.4, 0.5), dtype=dtype)
    g = torch.Generator().manual_seed(seed)
    x = sc.state.positions
    # Compress a little (so pressures are active) and jitter (so nothing is symmetric).
    x = 0.93 * x + 0.004 * (torch.rand(x.shape, generator=g, dtype=dtype) - 0.5) + 0.01
    v = 0.3 * (torch.rand(x.shape, generator=g, dtype=dtype) - 0.5)
    return sc, sc.state.replace(positions=x, velocities=v)


def test_gradcheck_full_step_positions_velocities_viscosity():
    sc, state = jittered_scene()
    assert state.num_particles == 30
    sim = sc.simulator()
    sim.fit_capacities(state)
    _, diag = sim(state)
    assert float(diag.pressure.max()) > 0  # the pressure solve takes part

    def step(x, v, nu):
        st = state.replace(positions=x, velocities=v)
        new, _ = functional_call(sim, {"forces.1.nu": nu}, (st,))
        return new.positions, new.velocities

    x = state.positions.clone().requires_grad_()
    v = state.velocities.clone().requires_grad_()
    nu = torch.tensor(0.05, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(step, (x, v, nu), eps=1e-6, atol=1e-5, rtol=1e-4)


@pytest.mark.parametrize("dim", [2, 3])
def test_fixed_iteration_step_has_no_host_synchronisation(dim):
    sc = torchsph.dam_break(dim=dim, particles=(4,) * dim, spacing=0.05, tank=(0.4,) * dim)
    sim = sc.simulator()
    sim.fit_capacities(sc.state)
    with SyncDetector() as det:
        sim(sc.state)
    assert det.syncs == []


def test_tolerance_mode_synchronises_and_converges():
    sc = hydrostatic_column(dim=2, particles=(8, 16), spacing=0.025, pressure_tolerance=0.001)
    sim = sc.simulator()
    state = sim.run(sc.state, 20, check_every=10)
    with SyncDetector() as det:
        _, diag = sim(state)
    assert det.syncs  # documented: one check per convergence test
    it = int(diag.pressure_iterations)
    # Measured: 4 iterations to a mean density error of 0.00098. The solve must stop because
    # it converged, not because it gave up at the cap.
    assert 3 <= it < sc.config.max_pressure_iterations
    assert float(diag.density_error_mean) < 0.001


def test_float32_and_float64_agree():
    runs = {}
    for dtype in (torch.float32, torch.float64):
        sc = torchsph.dam_break(dim=2, particles=(8, 10), spacing=0.05, tank=(1.0, 1.0), dtype=dtype)
        runs[dtype] = sc.simulator().run(sc.state, 20, check_every=10).positions.double()
    assert torch.allclose(runs[torch.float32], runs[torch.float64], atol=1e-4)


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a second device: compares a CPU run with a CUDA run")
def test_cpu_and_cuda_agree():
    """A CPU run against the same run on CUDA (no CPU-against-CPU parameter: it compared a run
    with itself)."""
    device = "cuda"
    sc = torchsph.dam_break(dim=3, particles=(5, 6, 5), spacing=0.05, tank=(0.6, 0.5, 0.4), dtype=torch.float64)
    ref = sc.simulator().run(sc.state, 10)
    sc_dev = torchsph.dam_break(
        dim=3, particles=(5, 6, 5), spacing=0.05, tank=(0.6, 0.5, 0.4), dtype=torch.float64, device=device
    )
    out = sc_dev.simulator().run(sc_dev.state, 10)
    assert out.positions.device.type == torch.device(device).type
    assert torch.allclose(out.positions.cpu(), ref.positions, atol=1e-9)


def test_batched_scenes_step_independently():
    a = torchsph.dam_break(dim=2, particles=(6, 8), spacing=0.05, tank=(0.8, 0.6), dtype=torch.float64)
    alone = a.simulator().run(a.state, 15)
    # Two copies of the scene in one batch, second shifted far away in space is not
    # needed: the batch index alone must keep them apart.
    n, nb = a.state.num_particles, a.boundary.num_particles
    st = a.state
    batch = torch.cat([torch.zeros(n, dtype=torch.int64), torch.ones(n, dtype=torch.int64)])
    both = torchsph.ParticleState(
        positions=torch.cat([st.positions, st.positions]),
        velocities=torch.cat([st.velocities, st.velocities]),
        masses=torch.cat([st.masses, st.masses]),
        particle_type=torch.cat([st.particle_type, st.particle_type]),
        active=torch.cat([st.active, st.active]),
        batch=batch,
    )
    b = a.boundary
    boundary = torchsph.BoundaryParticles(
        positions=torch.cat([b.positions, b.positions]),
        mass=torch.cat([b.mass, b.mass]),
        batch=torch.cat([torch.zeros(nb, dtype=torch.int64), torch.ones(nb, dtype=torch.int64)]),
    )
    sim = torchsph.Simulator(a.config, boundary, a.domain)
    out = sim.run(both, 15)
    assert torch.allclose(out.positions[:n], alone.positions, atol=1e-10)
    assert torch.allclose(out.positions[n:], alone.positions, atol=1e-10)


def test_inactive_particles_are_frozen_and_ignored():
    sc = torchsph.dam_break(dim=2, particles=(6, 8), spacing=0.05, tank=(0.8, 0.6), dtype=torch.float64)
    ref = sc.simulator().run(sc.state, 10)
    st = sc.state
    parked = torch.full((5, 2), 0.7, dtype=torch.float64)  # inside the tank, but inactive
    ext = torchsph.ParticleState(
        positions=torch.cat([st.positions, parked]),
        velocities=torch.cat([st.velocities, torch.zeros(5, 2, dtype=torch.float64)]),
        masses=torch.cat([st.masses, st.masses[:5]]),
        particle_type=torch.cat([st.particle_type, st.particle_type[:5]]),
        active=torch.cat([st.active, torch.zeros(5, dtype=torch.bool)]),
    )
    out = sc.simulator().run(ext, 10)
    assert torch.allclose(out.positions[: st.num_particles], ref.positions, atol=1e-10)
    assert torch.equal(out.positions[st.num_particles :], parked)


def test_neighbour_overflow_is_recovered_by_run():
    sc = torchsph.dam_break(dim=2, particles=(6, 8), spacing=0.05, tank=(0.8, 0.6), dtype=torch.float64)
    ref = sc.simulator().run(sc.state, 10)
    sim = sc.simulator()
    sim.fit_capacities(sc.state)
    sim.fluid_search.capacity = 4  # far too small: the driver must grow it, not truncate
    out = sim.run(sc.state, 10, check_every=5)
    assert sim.fluid_search.capacity > 4
    assert torch.allclose(out.positions, ref.positions, atol=1e-12)


def test_fit_capacities_sizes_the_tables_both_ways():
    """By default the tables get 1.5 x what the state needs, below the default 64 slots
    (measured: 48 slots for 27 fluid neighbours, 32 for 19 boundary ones), and the steps give
    what the larger tables give; ``shrink=False`` only grows them."""
    sc = torchsph.dam_break(dim=3, particles=(6, 6, 6), spacing=0.05, tank=(0.6, 0.6, 0.6), dtype=torch.float64)
    big, small = sc.simulator(), sc.simulator()
    big.fit_capacities(sc.state, shrink=False)
    small.fit_capacities(sc.state)
    fluid, solid = small._tables(sc.state)
    for search, table in ((small.fluid_search, fluid), (small.boundary_search, solid)):
        need = int(table.max_count())
        assert need < search.capacity <= 1.5 * need + 8 and search.capacity < 64
    assert big.fluid_search.capacity == big.boundary_search.capacity == 64
    a = b = sc.state
    for _ in range(5):
        (a, _), (b, db) = big(a), small(b)
        assert not bool(db.neighbor_overflow)
    torch.testing.assert_close(b.positions, a.positions, rtol=0, atol=1e-12)
    caps = (small.fluid_search.capacity, small.boundary_search.capacity)
    big.fit_capacities(b, shrink=False)
    small.fit_capacities(b, shrink=False)
    assert big.fluid_search.capacity == big.boundary_search.capacity == 64
    assert small.fluid_search.capacity >= caps[0] and small.boundary_search.capacity >= caps[1]


def test_fitted_capacity_rounds_to_eight_and_skips_multiples_of_64():
    from torchsph.spatial.search import fitted_capacity

    assert [fitted_capacity(n) for n in (1, 21, 26, 27, 42, 84)] == [8, 32, 40, 48, 72, 136]
    assert all(fitted_capacity(n) % 64 and fitted_capacity(n) % 8 == 0 for n in range(1, 200))
    assert all(fitted_capacity(n) > 1.5 * n for n in range(1, 200))


def test_run_shrinks_a_table_twice_too_large():
    """``run`` refits a table that has at least twice the slots its steps need, and keeps one that
    is only somewhat too large; the results equal those of the larger table."""
    sc = torchsph.dam_break(dim=2, particles=(8, 8), spacing=0.05, tank=(0.8, 0.6), dtype=torch.float64)
    ref, sim = sc.simulator(), sc.simulator()
    ref.fit_capacities(sc.state, shrink=False)
    expected = ref.run(sc.state, 6, check_every=3)
    sim.fit_capacities(sc.state)
    fitted = sim.fluid_search.capacity
    sim.fluid_search.capacity = 4 * fitted
    sim.fit_capacities = lambda *a, **k: None  # run() must do the shrinking itself
    out = sim.run(sc.state, 6, check_every=3)
    assert sim.fluid_search.capacity == fitted
    torch.testing.assert_close(out.positions, expected.positions, rtol=0, atol=1e-12)
    sim.fluid_search.capacity = fitted + 8
    sim.run(sc.state, 3, check_every=3)
    assert sim.fluid_search.capacity == fitted + 8


def test_diagnostics_are_tensors_and_bench_fields():
    sc = torchsph.dam_break(dim=2, particles=(6, 8), spacing=0.05, tank=(0.8, 0.6))
    sim = sc.simulator()
    sim.fit_capacities(sc.state)
    _, diag = sim(sc.state)
    d = diag.to_dict()
    for key in ("density_error_mean", "pressure_iterations", "cfl", "max_speed", "particles_outside"):
        assert isinstance(getattr(diag, key), torch.Tensor)
        assert key in d
    assert d["pressure_iterations"] == 3
    assert d["cfl"] == pytest.approx(d["max_speed"] * sc.config.dt / sc.config.support_radius)


def test_sync_detector_catches_item():
    with SyncDetector() as det:
        torch.ones(3).sum().item()
        bool(torch.ones(()) > 0)
    assert len(det.syncs) == 2


def test_domain_projection_catches_a_particle_crossing_the_wall():
    sc = torchsph.dam_break(dim=2, particles=(4, 4), spacing=0.05, tank=(0.6, 0.6), dtype=torch.float64)
    x = sc.state.positions.clone()
    v = sc.state.velocities.clone()
    x[0] = torch.tensor([0.3, 0.3], dtype=torch.float64)
    v[0] = torch.tensor([-400.0, 3.0], dtype=torch.float64)  # leaves through x = 0 in one step
    sim = sc.simulator()
    sim.fit_capacities(sc.state)
    new, diag = sim(sc.state.replace(positions=x, velocities=v))
    lo = sc.domain[0][0]
    assert float(new.positions[0, 0]) == pytest.approx(lo)
    assert float(new.velocities[0, 0]) == 0.0 and float(new.velocities[0, 1]) != 0.0
    assert int(diag.wall_corrections) == 1 and int(diag.particles_outside) == 0
    off = torchsph.Simulator(sc.config, sc.boundary, sc.domain, enforce_domain=False)
    off.fit_capacities(sc.state)
    _, diag_off = off(sc.state.replace(positions=x, velocities=v))
    assert int(diag_off.particles_outside) == 1 and int(diag_off.wall_corrections) == 0
