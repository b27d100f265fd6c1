"""The checkpoint API itself: device mapping, capacity restore, format version, batched states."""

import pytest
import torch

import torchsph
from torchsph.io.checkpoint import FORMAT_VERSION, capacities, load_checkpoint, save_checkpoint
from torchsph.vorticity import VorticityConfig


def _vorticity_run(steps=3):
    sc = torchsph.dam_break(
        dim=2, particles=(6, 8), spacing=0.05, tank=(0.8, 0.6), dtype=torch.float64, vorticity=VorticityConfig(levels=2)
    )
    sim = sc.simulator()
    state = sc.state
    for _ in range(steps):
        state, _ = sim(state)
    return sc, sim, state


def test_load_checkpoint_maps_every_tensor_to_the_device_it_is_given(tmp_path):
    """``device=`` reaches the particle tensors and the carried vorticity state (``"meta"``
    stands in for a second device: it needs none)."""
    _, sim, state = _vorticity_run()
    path = save_checkpoint(tmp_path / "c.pt", state, sim)
    back, _ = load_checkpoint(path, device="meta")
    assert back.positions.device.type == "meta" and back.batch is None
    assert back.vorticity.particle_vorticity.device.type == "meta"
    assert all(lv.vorticity.device.type == "meta" for lv in back.vorticity.levels)
    cpu, _ = load_checkpoint(path, device="cpu")
    assert torch.equal(cpu.positions, state.positions) and cpu.step == state.step == 3
    for a, b in zip(cpu.vorticity.levels, state.vorticity.levels):
        assert torch.equal(a.vorticity, b.vorticity) and a.sampled == b.sampled


def test_load_checkpoint_grows_the_simulators_capacities_and_never_shrinks_them(tmp_path):
    sc, sim, state = _vorticity_run()
    sim.fluid_search.capacity, sim.boundary_search.candidate_capacity = 97, 3001
    sim.vorticity.capacities = [55, None]
    path = save_checkpoint(tmp_path / "c.pt", state, sim)
    fresh = sc.simulator()
    fresh.fit_capacities(sc.state)
    assert fresh.fluid_search.capacity < 97
    load_checkpoint(path, sim=fresh)
    assert (fresh.fluid_search.capacity, fresh.boundary_search.candidate_capacity) == (97, 3001)
    assert fresh.vorticity.capacities[0] == 55
    saved = capacities(sim)
    bigger = sc.simulator()
    bigger.fluid_search.capacity = 500
    load_checkpoint(path, sim=bigger)
    assert bigger.fluid_search.capacity == 500  # never shrunk
    untouched = sc.simulator()
    before = capacities(untouched)
    load_checkpoint(path)  # no sim: nothing changes anywhere
    assert capacities(untouched) == before and saved["fluid_capacity"] == 97


def test_a_checkpoint_of_another_format_version_is_refused(tmp_path):
    _, sim, state = _vorticity_run(1)
    path = save_checkpoint(tmp_path / "c.pt", state, sim)
    data = torch.load(path, weights_only=True)
    assert data["format_version"] == FORMAT_VERSION
    for version in (FORMAT_VERSION + 1, None, "1"):
        data["format_version"] = version
        torch.save(data, path)
        with pytest.raises(ValueError, match=f"not a torchsph checkpoint of format version {FORMAT_VERSION}"):
            load_checkpoint(path)
    torch.save([1, 2], path)
    with pytest.raises(ValueError, match="format version"):
        load_checkpoint(path)


def test_a_batched_state_round_trips_and_resumes_like_the_uninterrupted_run(tmp_path):
    """Two scenes in one batch (with vorticity): the batch index and the per-scene carried
    state survive the file, and 6 + 6 steps through a checkpoint equal 12 steps straight."""
    a = torchsph.dam_break(
        dim=2, particles=(6, 8), spacing=0.05, tank=(0.8, 0.6), dtype=torch.float64, vorticity=VorticityConfig()
    )
    n, nb, st, b = a.state.num_particles, a.boundary.num_particles, a.state, a.boundary

    def twice(t):
        return torch.cat([t, t])

    def ids(k):
        return torch.cat([torch.zeros(k, dtype=torch.int64), torch.ones(k, dtype=torch.int64)])

    g = torch.Generator().manual_seed(2)
    both = torchsph.ParticleState(
        positions=twice(st.positions),
        velocities=torch.cat([st.velocities, 0.2 * torch.rand(st.velocities.shape, generator=g, dtype=torch.float64)]),
        masses=twice(st.masses),
        particle_type=twice(st.particle_type),
        active=twice(st.active),
        batch=ids(n),
    )
    boundary = torchsph.BoundaryParticles(positions=twice(b.positions), mass=twice(b.mass), batch=ids(nb))
    straight = torchsph.Simulator(a.config, boundary, a.domain).run(both, 12)
    sim = torchsph.Simulator(a.config, boundary, a.domain)
    half = sim.run(both, 6)
    path = save_checkpoint(tmp_path / "c.pt", half, sim, extra={"note": "half"})
    resumed_sim = torchsph.Simulator(a.config, boundary, a.domain)
    back, extra = load_checkpoint(path, sim=resumed_sim)
    assert extra == {"note": "half"} and torch.equal(back.batch, both.batch) and back.vorticity.num_scenes == 2
    out = resumed_sim.run(back, 6)
    assert out.step == 12
    assert torch.equal(out.positions, straight.positions) and torch.equal(out.velocities, straight.velocities)
    assert not torch.equal(out.positions[:n], out.positions[n:])  # the two scenes differ
