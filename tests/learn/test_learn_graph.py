"""Radius graphs of the learned simulator against brute force."""

import pytest
import torch

from torchsph.learn.graph import RadiusGraph, make_box


def _brute(x, batch, radius, lengths=None):
    d = x[:, None, :] - x[None, :, :]
    if lengths is not None:
        for a, length in enumerate(lengths):
            if length > 0:
                d[..., a] -= length * torch.round(d[..., a] / length)
    close = (d.square().sum(-1) < radius * radius) & (batch[:, None] == batch[None, :])
    r, s = torch.nonzero(close, as_tuple=True)  # row = receiver, column = sender
    return sorted(zip(s.tolist(), r.tolist()))


@pytest.mark.parametrize("periodic", [False, True])
def test_graph_matches_brute_force_over_a_batch(periodic):
    g = torch.Generator().manual_seed(1)
    x = torch.rand(300, 2, generator=g, dtype=torch.float64)
    batch = torch.repeat_interleave(torch.arange(3), torch.tensor([100, 120, 80]))
    box = make_box([[0.0, 1.0], [0.0, 1.0]], [True, periodic])
    graph = RadiusGraph(0.12, box, capacity=2, candidate_capacity=4, backend="torch")  # forces growth
    s, r = graph(x, batch)
    assert graph.rebuilds > 0
    assert sorted(zip(s.tolist(), r.tolist())) == _brute(x, batch, 0.12, [1.0, 1.0 if periodic else 0.0])
    # self-edges are included; no edge joins two trajectories
    assert bool((batch[s] == batch[r]).all())
    assert int((s == r).sum()) == 300
    # ordered by receiver
    assert bool((r[1:] >= r[:-1]).all())


def test_graph_3d_open_box():
    g = torch.Generator().manual_seed(2)
    x = torch.rand(200, 3, generator=g, dtype=torch.float32) * torch.tensor([1.0, 0.5, 0.7])
    batch = torch.zeros(200, dtype=torch.int64)
    s, r = RadiusGraph(0.15, backend="torch")(x, batch)
    assert sorted(zip(s.tolist(), r.tolist())) == _brute(x, batch, 0.15)


def test_graph_refuses_non_finite_positions():
    x = torch.zeros(4, 2)
    x[2, 0] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        RadiusGraph(0.1, backend="torch")(x)
