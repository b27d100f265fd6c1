"""Datasets and the public API as a trainer uses them: worker processes over .h5 files,
window-length validation, neighbour overflow as an exception, emitter windows, momentum."""

import math

import numpy as np
import pytest
import torch

import torchsph
from torchsph.data import WindowDataset, formats
from torchsph.errors import NeighborOverflow
from torchsph.scene.builtin import dam_break, make_scene
from torchsph.scene.emitters import NozzleEmitter, preallocate


@pytest.fixture()
def h5_folder(tmp_path):
    rng = np.random.default_rng(1)
    trajs = [rng.random((10, n, 2)).astype(np.float32) for n in (5, 7, 4)]
    padded = [formats.pad_trajectory(p, np.arange(p.shape[1]) % 3, 7, [0.0, 0.0]) for p in trajs]
    formats.write_lagrangebench(tmp_path / "train.h5", padded)
    return tmp_path, padded


def test_dataloader_with_two_workers_over_h5_gives_every_window_once(h5_folder):
    """Two worker processes each reopen the .h5 file (the dataset pickles without its handle):
    the batches hold exactly the windows the dataset gives in this process."""
    path, padded = h5_folder
    ds = WindowDataset(path / "train.h5", input_length=4)
    assert len(ds) == 3 * (10 - 4)
    loader = torch.utils.data.DataLoader(ds, batch_size=4, num_workers=2, shuffle=False)
    seen = [(int(t), int(s)) for b in loader for t, s in zip(b["trajectory"], b["time"])]
    assert seen == [ds.locate(k) for k in range(len(ds))]
    batches = list(loader)
    k = 0
    for b in batches:
        for row in range(len(b["trajectory"])):
            i, t = ds.locate(k)
            np.testing.assert_array_equal(b["positions"][row].numpy(), padded[i][0][t : t + 4])
            np.testing.assert_array_equal(b["target"][row].numpy(), padded[i][0][t + 4])
            k += 1
    assert k == len(ds)


def test_input_length_is_validated(h5_folder):
    path, _ = h5_folder
    for bad in (1, 0, -3):
        with pytest.raises(ValueError, match="input_length must be >= 2"):
            WindowDataset(path / "train.h5", input_length=bad)
    assert len(WindowDataset(path / "train.h5", input_length=9)) == 3  # one window per 10-frame trajectory
    longest = WindowDataset(path / "train.h5", input_length=10)
    assert len(longest) == 0  # no frame left for the target
    with pytest.raises(IndexError):
        longest[0]


def test_neighbor_overflow_is_raised_by_the_public_api():
    """A non-finite position makes the search overflow without a size that would fix it:
    ``fit_capacities`` raises :class:`NeighborOverflow` instead of looping or truncating
    (``run`` refuses such a state earlier, in ``validate_state``)."""
    sc = dam_break(dim=2, particles=(4, 4), spacing=0.05, tank=(0.4, 0.4), dtype=torch.float64)
    x = sc.state.positions.clone()
    x[0, 0] = float("nan")
    bad = sc.state.replace(positions=x)
    with pytest.raises(NeighborOverflow, match="non-finite positions"):
        sc.simulator().fit_capacities(bad)
    assert issubclass(NeighborOverflow, RuntimeError) and torchsph.errors.NeighborOverflow is NeighborOverflow


def test_emitter_emits_only_between_its_start_and_end_times():
    """Layers at t_k = start + k / rate (one particle per layer), none before ``start_time`` and
    none from ``end_time`` on. (It found a layer due exactly at ``end_time`` emitted: the
    1e-9 rounding allowance on the layer count outweighed the 1e-12 s taken off ``end_time``;
    fixed in ``NozzleEmitter.layers_due``.)"""
    scene = dam_break(dim=2, particles=(2, 2), tank=(1.0, 1.0), dtype=torch.float64)
    state, slots = preallocate(scene.state, 30, (0.5, 0.8))
    dt = 0.01
    em = NozzleEmitter(
        slots, (0.5, 0.8), (0.0, -1.0), speed=1.0, radius=0.0, spacing=0.05, dt=dt, rate=40.0,
        start_time=0.1, end_time=0.2,
    )  # fmt: skip
    counts = []
    for step in range(40):
        state = em(state.replace(step=step))
        counts.append(int(state.active.sum()) - 4)
    t = [step * dt for step in range(40)]
    assert all(c == 0 for c, time in zip(counts, t) if time < 0.1 - 1e-9)
    # layers at 0.1, 0.125, 0.15, 0.175: four, the 0.2 layer is excluded
    assert all(c == 4 for c, time in zip(counts, t) if time >= 0.2 - 1e-9)
    assert counts[10] == 1 and counts[13] == 2 and counts[15] == 3 and counts[18] == 4
    assert em.emitted(40) == 4 and not bool(state.active[8:].any())
    with pytest.raises(ValueError, match="end_time must exceed start_time"):
        NozzleEmitter(slots, (0.5, 0.8), (0.0, -1.0), 1.0, 0.0, 0.05, dt, start_time=0.2, end_time=0.2)


def test_momentum_is_conserved_in_a_periodic_box():
    """A periodic box without gravity or walls and a perturbed Taylor-Green field: the pair
    pressure force is antisymmetric, so total momentum stays at its start value (float64; with
    viscosity 0 measured to round-off). The Müller viscosity weighs (v_j - v_i) with V_j, which
    is not antisymmetric where densities differ: with the scene's viscosity the drift over 20
    steps is measured at 4e-6 of sum m |v|, bounded here by 2e-5."""
    def drift(viscosity):
        sc = make_scene("taylor_green", particles=20, dtype=torch.float64, viscosity=viscosity)
        g = torch.Generator().manual_seed(0)
        v = sc.state.velocities + 0.3 * torch.randn(sc.state.velocities.shape, generator=g, dtype=torch.float64)
        st = sc.state.replace(velocities=v)
        p0 = (st.masses[:, None] * st.velocities).sum(0)
        out = sc.simulator().run(st, 20)
        p1 = (out.masses[:, None] * out.velocities).sum(0)
        scale = float((st.masses[:, None] * st.velocities.abs()).sum())
        assert not torch.equal(out.velocities, st.velocities)
        return float((p1 - p0).abs().max()) / scale

    assert drift(0.0) < 1e-12
    assert drift(0.01) < 2e-5
    assert math.isfinite(drift(0.01))
