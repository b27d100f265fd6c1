"""Cell order inside Simulator.run (torchsph/simulator/ordering.py)."""

import pytest
import torch

import torchsph
from torchsph.simulator.ordering import CellOrder, cell_order
from torchsph.vorticity import VorticityConfig


def _shuffled_dam_break(vorticity=False):
    sc = torchsph.dam_break(dim=3, particles=(8, 8, 8), spacing=0.05, tank=(0.8, 0.6, 0.6), dtype=torch.float64)
    if vorticity:
        import dataclasses

        sc = dataclasses.replace(sc, config=dataclasses.replace(sc.config, vorticity=VorticityConfig()))
    perm = torch.randperm(sc.state.num_particles, generator=torch.Generator().manual_seed(0))
    return sc, sc.state.take(perm)


def test_take_gathers_every_per_particle_field():
    sc, state = _shuffled_dam_break(vorticity=True)
    sim = sc.simulator()
    state = sim.run(state, 2, check_every=2, sort_every=0)
    assert state.vorticity is not None
    idx = torch.tensor([5, 0, 3])
    part = state.take(idx)
    for name in ("positions", "velocities", "masses", "particle_type", "active"):
        assert torch.equal(getattr(part, name), getattr(state, name)[idx]), name
    assert torch.equal(part.vorticity.particle_vorticity, state.vorticity.particle_vorticity[idx])
    assert part.vorticity.levels is state.vorticity.levels and part.step == state.step


@pytest.mark.parametrize("vorticity", [False, True], ids=["plain", "vorticity"])
def test_run_steps_in_cell_order_and_shows_the_callers_order(vorticity):
    """The step sees the particles sorted by cell (the sort of a sorted state is the identity);
    the callback and the result have the caller's order and agree with a run that never sorts
    (to rounding: the sums add in another order)."""
    sc, state = _shuffled_dam_break(vorticity)
    seen, frames = [], {}
    sorted_sim, plain_sim = sc.simulator(), sc.simulator()
    step = sorted_sim.forward

    def recording_forward(st, *args, **kwargs):
        seen.append(st.positions)
        return step(st, *args, **kwargs)

    sorted_sim.forward = recording_forward
    out = sorted_sim.run(state, 12, check_every=4, sort_every=5,
                         callback=lambda k, st, _: frames.setdefault(("sorted", k), st.positions))  # fmt: skip
    ref = plain_sim.run(state, 12, check_every=4, sort_every=0,
                        callback=lambda k, st, _: frames.setdefault(("plain", k), st.positions))  # fmt: skip
    radius = sorted_sim.fluid_search.radius
    for first_step_of_a_sort in (0, 5, 10):  # sorted before the steps of multiples of 5
        perm = cell_order(state.replace(positions=seen[first_step_of_a_sort]), radius)
        assert torch.equal(perm, torch.arange(len(perm))), first_step_of_a_sort
    assert not torch.allclose(seen[0], state.positions)  # the input was shuffled: the step saw another order
    for k in (4, 8, 12):
        torch.testing.assert_close(frames[("sorted", k)], frames[("plain", k)], rtol=0, atol=1e-9)
    torch.testing.assert_close(out.positions, ref.positions, rtol=0, atol=1e-9)
    torch.testing.assert_close(out.velocities, ref.velocities, rtol=0, atol=1e-7)
    if vorticity:
        torch.testing.assert_close(
            out.vorticity.particle_vorticity, ref.vorticity.particle_vorticity, rtol=0, atol=1e-6
        )


def test_cell_order_of_a_scene_does_not_depend_on_the_others_in_its_batch():
    """Scene 1 alone and scene 1 beside a scene far away get the same relative order; inactive
    particles go last; non-finite positions give no order."""
    g = torch.Generator().manual_seed(1)
    a = torchsph.ParticleState.from_positions(torch.rand(300, 2, generator=g, dtype=torch.float64), 1.0)
    far = torchsph.ParticleState.from_positions(torch.rand(200, 2, generator=g, dtype=torch.float64) * 5 - 7.3, 1.0)
    both = torchsph.ParticleState.from_positions(
        torch.cat([far.positions, a.positions]), 1.0, batch=torch.cat([torch.zeros(200), torch.ones(300)]).long()
    )
    alone = cell_order(a, 0.1)
    batched = cell_order(both, 0.1)
    assert torch.equal(batched[:200].sort().values, torch.arange(200))  # scene 0 first
    assert torch.equal(batched[200:] - 200, alone)
    cells = torch.floor(a.positions[alone] / 0.1)
    keys = cells[:, 1] * 1000 + cells[:, 0]
    assert bool((keys[1:] >= keys[:-1]).all())
    some_inactive = a.replace(active=torch.arange(300) % 3 != 0)
    order = cell_order(some_inactive, 0.1)
    assert bool(some_inactive.active[order][:200].all()) and not bool(some_inactive.active[order][200:].any())
    bad = a.replace(positions=a.positions.clone().index_fill_(0, torch.tensor([4]), float("nan")))
    assert cell_order(bad, 0.1) is None


def test_a_run_split_anywhere_reproduces_the_uninterrupted_one(tmp_path):
    """The returned state carries the internal order; a second run given it (also through a
    checkpoint) continues in that order: split at step 7 of 12 with sorts every 5 steps, the
    result equals the one run bit for bit. A cell_order that is no permutation is ignored."""
    from torchsph.io.checkpoint import load_checkpoint, save_checkpoint

    sc, state = _shuffled_dam_break()
    straight = sc.simulator().run(state, 12, check_every=4, sort_every=5)
    sim = sc.simulator()
    half = sim.run(state, 7, check_every=3, sort_every=5)
    assert half.cell_order is not None and half.step == 7
    torch.testing.assert_close(half.positions[half.cell_order].sum(0), half.positions.sum(0))  # a permutation
    back, _ = load_checkpoint(save_checkpoint(tmp_path / "c.pt", half, sim))
    assert torch.equal(back.cell_order, half.cell_order)
    out = sc.simulator().run(back, 5, check_every=2, sort_every=5)
    assert torch.equal(out.positions, straight.positions) and torch.equal(out.velocities, straight.velocities)
    broken = half.replace(cell_order=torch.zeros_like(half.cell_order))  # not a permutation
    ok = sc.simulator().run(broken, 5, check_every=5, sort_every=5)
    assert bool(torch.isfinite(ok.positions).all()) and ok.positions.shape == half.positions.shape
    torch.testing.assert_close(ok.positions, straight.positions, rtol=0, atol=1e-9)


def test_sort_every_is_validated():
    with pytest.raises(ValueError, match="sort_every must be an integer >= 0"):
        CellOrder(-1, 0.1)
    with pytest.raises(ValueError, match="sort_every"):
        CellOrder(True, 0.1)
