"""The one run loop: per-frame totals, checkpoint and resume, divergence as a status."""

import torch

import torchsph
from torchsph.run import RunRecord, frame_record, load_run_checkpoint, run


def _small():
    scene = torchsph.dam_break(dim=2, particles=(6, 8))
    return scene, scene.simulator()


def test_frame_record_sums_counts_maximises_peaks_and_keeps_the_last_value():
    scene, _ = _small()
    state = scene.state.replace(step=30)
    stacked = {
        "wall_corrections": torch.tensor([1, 2, 0]),
        "max_speed": torch.tensor([1.0, 3.0, 2.0]),
        "density_error_max": torch.tensor([0.05, 0.01, 0.02]),
        "density_error_mean": torch.tensor([0.1, 0.2, 0.3]),
        "deformable_cells": torch.tensor([[1, 2], [3, 4], [5, 6]]),
    }
    entry = frame_record(stacked, state, dt=0.002)
    assert entry["wall_corrections"] == 3 and entry["max_speed"] == 3.0
    assert abs(entry["density_error_max"] - 0.05) < 1e-7
    assert abs(entry["density_error_mean"] - 0.3) < 1e-7 and entry["deformable_cells"] == [5, 6]
    assert entry["step"] == 30 and abs(entry["time"] - 0.06) < 1e-12 and entry["active_particles"] == 48
    record = RunRecord()
    record.add(entry)
    record.add(dict(entry, wall_corrections=2, max_speed=5.0))
    assert record.totals == {"wall_corrections": 5, "max_speed": 5.0}


def test_resume_from_a_run_checkpoint_equals_the_uninterrupted_run(tmp_path):
    scene, sim = _small()
    whole = run(sim, scene.state, 20, frame_every=5)
    assert whole.status == "ok" and whole.steps == 20 and [h["step"] for h in whole.record.history] == [5, 10, 15, 20]

    scene, sim = _small()
    path = tmp_path / "ckpt.pt"
    first = run(sim, scene.state, 10, frame_every=5, checkpoint=path, checkpoint_every=1, checkpoint_extra={"k": 1})
    scene, sim = _small()
    state, record, extra = load_run_checkpoint(path, sim)
    assert state.step == 10 and extra["k"] == 1 and record.history == first.record.history
    rest = run(sim, state, 10, frame_every=5, record=record)
    assert torch.equal(rest.state.positions, whole.state.positions)
    assert torch.equal(rest.state.velocities, whole.state.velocities)
    assert rest.record.history == whole.record.history and rest.record.totals == whole.record.totals


def test_divergence_is_a_status_with_the_last_good_state():
    scene = torchsph.dam_break(dim=2, particles=(6, 8), divergence_density_error=1e-9)
    sim = scene.simulator()
    seen = []
    result = run(sim, scene.state, 20, frame_every=5, on_frame=[seen.append])
    assert result.status == "diverged" and result.exception is not None and "density_error_max" in result.error
    assert result.state.step == scene.state.step and not seen and result.record.history == []


def test_a_run_that_needed_wall_projections_or_lost_its_fluid_is_degraded():
    from torchsph.scene.emitters import SinkBox

    scene, sim = _small()
    calm = run(sim, scene.state, 10, frame_every=5)
    assert calm.status == "ok" and calm.findings == []
    # thrown at the floor at 10 m/s against Akinci's softer wall term (the default "mirror"
    # holds this): some particles pass the wall layers and are projected back
    scene = torchsph.dam_break(dim=2, particles=(6, 8), boundary_pressure="akinci")
    sim = scene.simulator()
    falling = scene.state.replace(velocities=torch.tensor([0.0, -10.0]).expand_as(scene.state.velocities).clone())
    hit = run(sim, falling, 20, frame_every=5)
    assert hit.status == "degraded" and hit.record.totals["wall_corrections"] > 0
    assert any("projections back into the domain" in f and "step 5" in f for f in hit.findings)
    assert any("maximum density error" in f for f in hit.findings)
    scene, sim = _small()
    sim.state_hooks = [SinkBox((-1.0, -1.0), (5.0, 5.0))]  # a sink over the whole tank
    drained = run(sim, scene.state, 10, frame_every=5)
    assert drained.status == "degraded"
    assert drained.findings == ["no active fluid particle left at step 10 (sinks removed it all)"]
