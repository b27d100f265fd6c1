"""Neighbour tables against brute force on random and adversarial inputs."""

import pytest
import torch

from torchsph.neighbors import NeighborSearch, find_neighbors, neighbors_brute_force


def table_lists(table):
    rows = []
    for idx, n in zip(table.index.cpu(), table.count.cpu()):
        rows.append(idx[: int(n)].tolist())
        assert torch.all(idx[int(n) :] == table.num_sources)  # sentinel padding
    return rows


def check(query, source, radius, capacity=128, cand=1024, **kw):
    t = find_neighbors(query, source, radius, capacity, cand, **kw)
    assert not bool(t.overflow)
    got = table_lists(t)
    want = neighbors_brute_force(query, source, radius, **kw)
    assert got == want
    for row in got:
        assert row == sorted(row)
    return t


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_random_clouds_match_brute_force(dim, seed, device):
    g = torch.Generator().manual_seed(seed)
    x = (torch.rand(400, dim, generator=g) * 2.0 - 0.5).to(device)
    check(x, x, 0.23)


@pytest.mark.parametrize("dim", [2, 3])
def test_query_and_source_sets_differ(dim, device):
    g = torch.Generator().manual_seed(5)
    q = torch.rand(150, dim, generator=g).to(device)
    s = (torch.rand(300, dim, generator=g) * 1.2 - 0.1).to(device)
    check(q, s, 0.17)


def test_points_exactly_at_radius_are_excluded(device):
    # Exactly representable coordinates: distance is exactly h.
    x = torch.tensor([[0.0, 0.0], [0.5, 0.0], [0.0, 0.5], [0.25, 0.25], [1.0, 0.0]], device=device)
    t = check(x, x, 0.5)
    assert table_lists(t)[0] == [0, 3]


def test_points_on_cell_faces(device):
    # A lattice whose spacing equals the cell size: every point sits on cell faces.
    ax = torch.arange(6, dtype=torch.float32) * 0.25
    x = torch.stack(torch.meshgrid(ax, ax, ax, indexing="ij"), -1).reshape(-1, 3).to(device)
    check(x, x, 0.25)
    check(x, x, 0.2500001)  # now the face neighbours count


def test_everything_in_one_cell(device):
    g = torch.Generator().manual_seed(3)
    x = (torch.rand(200, 3, generator=g) * 1e-3).to(device)
    t = check(x, x, 0.5, capacity=256, cand=4096)
    assert torch.all(t.count == 200)


def test_single_particle_and_empty(device):
    x = torch.tensor([[1.0, 2.0, 3.0]], device=device)
    t = check(x, x, 0.1)
    assert table_lists(t) == [[0]]
    e = torch.zeros(0, 3, device=device)
    t = find_neighbors(e, e, 0.1, 8, 64)
    assert t.index.shape == (0, 8) and not bool(t.overflow)
    t = find_neighbors(x, e, 0.1, 8, 64)
    assert table_lists(t) == [[]]


@pytest.mark.parametrize("offset", [-1e4, -3.7, 2.5e3])
def test_negative_and_large_coordinates(offset, device):
    g = torch.Generator().manual_seed(4)
    x = (torch.rand(300, 3, generator=g, dtype=torch.float64) + offset).to(device)
    check(x, x, 0.2)


def test_widely_spread_points(device):
    x = torch.tensor([[-5e3, 0.0, 0.0], [5e3, 0.0, 0.0], [5e3, 0.05, 0.0], [0.0, 7e3, -7e3]], dtype=torch.float64)
    check(x.to(device), x.to(device), 0.1)


def test_batches_never_mix(device):
    g = torch.Generator().manual_seed(6)
    x = torch.rand(300, 3, generator=g).to(device)
    b = torch.randint(0, 3, (300,), generator=g).to(device)
    check(x, x, 0.25, query_batch=b, source_batch=b)
    # Identical copies in two scenes: each sees only its own copy.
    y = torch.cat([x[:50], x[:50]])
    bb = torch.cat([torch.zeros(50, dtype=torch.int64), torch.ones(50, dtype=torch.int64)]).to(device)
    t = check(y, y, 0.25, query_batch=bb, source_batch=bb)
    rows = table_lists(t)
    assert all(all(j < 50 for j in r) for r in rows[:50]) and all(all(j >= 50 for j in r) for r in rows[50:])


def test_inactive_points_are_ignored(device):
    g = torch.Generator().manual_seed(7)
    x = torch.rand(200, 2, generator=g).to(device)
    active = (torch.rand(200, generator=g) > 0.3).to(device)
    x = torch.where(active[:, None], x, torch.full_like(x, 1e6))  # parked far away
    check(x, x, 0.2, query_active=active, source_active=active)


def test_overflow_is_reported_never_silent(device):
    g = torch.Generator().manual_seed(8)
    x = (torch.rand(100, 3, generator=g) * 0.1).to(device)
    t = find_neighbors(x, x, 0.5, 16, 4096)
    assert bool(t.overflow) and int(t.max_count()) == 100  # true count is kept
    t = find_neighbors(x, x, 0.5, 128, 27)
    assert bool(t.overflow)
    search = NeighborSearch(0.5, capacity=16, candidate_capacity=27)
    for _ in range(4):
        t = search(x, x)
        if not bool(t.overflow):
            break
        search.fit(t)
    assert not bool(t.overflow) and torch.all(t.count == 100)


def test_bad_arguments():
    x = torch.zeros(3, 3)
    with pytest.raises(ValueError, match="radius"):
        find_neighbors(x, x, 0.0, 8, 8)
    with pytest.raises(ValueError, match="backend"):
        find_neighbors(x, x, 0.1, 8, 8, backend="nope")
    with pytest.raises(ValueError, match="together"):
        find_neighbors(x, x, 0.1, 8, 8, query_batch=torch.zeros(3, dtype=torch.int64))
