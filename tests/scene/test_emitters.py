"""Emitters and sinks: preallocated slots, schedules from state.step, exact bookkeeping."""

import json

import pytest
import torch

from torchsph.cli import main
from torchsph.io.checkpoint import load_checkpoint
from torchsph.scene.builtin import dam_break
from torchsph.scene.emitters import NozzleEmitter, SinkBox, nozzle_pattern, preallocate


def test_nozzle_pattern_is_a_disc_lattice():
    assert len(nozzle_pattern((1.0, 0.0, 0.0), 0.04, 0.02)) == 13  # |(i, j)| <= 2 on the unit lattice
    assert len(nozzle_pattern((0.0, -1.0), 0.04, 0.02)) == 5
    assert len(nozzle_pattern((0.0, 0.0, 1.0), 0.0, 0.02)) == 1
    offsets = nozzle_pattern((1.0, 1.0, 0.0), 0.06, 0.02)
    assert torch.allclose(torch.as_tensor(offsets) @ torch.tensor([1.0, 1.0, 0.0], dtype=torch.float64),
                          torch.zeros(len(offsets), dtype=torch.float64), atol=1e-12)  # fmt: skip


def test_emitter_schedule_positions_and_slots():
    scene = dam_break(dim=2, particles=(2, 2), tank=(1.0, 1.0), dtype=torch.float64)
    state, slots = preallocate(scene.state, 20, (0.5, 0.8))
    assert state.num_particles == 24 and int(state.active.sum()) == 4 and slots.tolist() == list(range(4, 24))
    em = NozzleEmitter(slots, (0.5, 0.8), (0.0, -1.0), speed=1.0, radius=0.0, spacing=0.05, dt=0.01, rate=40.0)
    assert em.interval == pytest.approx(0.025)  # one particle per layer, 40 per second
    for step in range(7):
        state = em(state.replace(step=step))
    assert em.emitted(7) == 3 == int(state.active.sum()) - 4  # layers due at t = 0, 0.025, 0.05
    # layer 1 is due at 0.025 s but emitted by the hook at 0.03 s: placed 1 m/s * 0.005 s downstream
    assert torch.allclose(state.positions[4:7, 1], torch.tensor([0.8, 0.795, 0.8], dtype=torch.float64))
    assert torch.all(state.velocities[4:7] == torch.tensor([0.0, -1.0], dtype=torch.float64))
    assert not state.active[7:].any()
    assert em(state.replace(step=5)).positions.equal(state.positions)  # re-applying a step is idempotent
    for step in range(7, 200):
        state = em(state.replace(step=step))
    assert em.emitted(200) == 20 and bool(state.active.all())  # capacity reached, no more
    with pytest.raises(ValueError, match="at least 1 slots"):
        NozzleEmitter(slots[:0], (0.5, 0.8), (0.0, -1.0), 1.0, 0.0, 0.05, 0.01)
    with pytest.raises(ValueError, match="direction must be"):
        NozzleEmitter(slots, (0.5, 0.8), (0.0, 0.0), 1.0, 0.0, 0.05, 0.01)


def test_sink_counts_each_particle_once_even_when_a_step_is_redone():
    scene = dam_break(dim=2, particles=(4, 4), tank=(1.0, 1.0))
    sink = SinkBox((0.0, 0.0), (0.1, 0.1))
    state = scene.state
    inside = int(((state.positions <= 0.1).all(1)).sum())
    assert inside == 4
    after = sink(state)
    sink(state)  # the driver recomputing step 0 from the same state
    assert sink.removed() == 4 and int(after.active.sum()) == 12
    sink(after.replace(step=1))  # nothing left inside
    assert sink.removed() == 4


def test_emitted_equals_active_plus_removed_in_a_run():
    scene = dam_break(dim=2, particles=(2, 2), tank=(0.4, 0.4), spacing=0.02)
    state, slots = preallocate(scene.state, 200, (0.2, 0.25))
    em = NozzleEmitter(slots, (0.2, 0.25), (0.0, -1.0), speed=1.5, radius=0.04, spacing=0.02, dt=scene.config.dt)
    sink = SinkBox((0.1, -0.05), (0.3, 0.08))
    sim = scene.simulator()
    sim.state_hooks = [em, sink]
    state = em(state)  # the first layer before the run, so the run starts with the jet's particles
    state = sim.run(state, 100, check_every=25)
    emitted, removed, active = em.emitted(100), sink.removed(), int(state.active.sum())
    assert emitted > 60 and removed > 10
    assert 4 + emitted == active + removed


def test_stream_scene_resumes_exactly_with_its_emitter(tmp_path):
    args = ["stream", "--dim", "2", "--frame-every", "10", "--quiet", "--no-tensorboard", "--render-every", "0",
            "--frame-format", "npz", "--checkpoint-every", "1"]  # fmt: skip
    assert main(["simulate", *args, "--steps", "30", "--out", str(tmp_path / "full")]) == 0
    assert main(["simulate", *args, "--steps", "10", "--out", str(tmp_path / "part")]) == 0
    assert main(["simulate", *args, "--steps", "30", "--out", str(tmp_path / "part"), "--resume"]) == 0
    full, _ = load_checkpoint(tmp_path / "full" / "checkpoint.pt")
    part, _ = load_checkpoint(tmp_path / "part" / "checkpoint.pt")
    assert torch.equal(full.positions, part.positions) and torch.equal(full.active, part.active)
    summary = json.loads((tmp_path / "full" / "summary.json").read_text())
    assert summary["hooks"][0]["kind"] == "nozzle" and summary["hooks"][0]["emitted"] == 30
    assert [h["active_particles"] for h in summary["history"]] == [10, 20, 30]  # 5 per layer, a layer per 5 steps
