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


BACKENDS = ["torch", "compiled"]


@pytest.fixture(params=BACKENDS)
def backend(request, monkeypatch):
    return request.param


def check(query, source, radius, capacity=128, cand=1024, backend="torch", **kw):
    t = find_neighbors(query, source, radius, capacity, cand, backend=backend, **kw)
    assert not bool(t.overflow)
    got = table_lists(t)
    want = neighbors_brute_force(query, source, radius, **kw)
    assert got == want
    for row in got:
        assert row == sorted(row)
    return t


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_random_clouds_match_brute_force(dim, seed, device, backend):
    g = torch.Generator().manual_seed(seed)
    x = (torch.rand(400, dim, generator=g) * 2.0 - 0.5).to(device)
    check(x, x, 0.23, backend=backend)


@pytest.mark.parametrize("dim", [2, 3])
def test_query_and_source_sets_differ(dim, device, backend):
    g = torch.Generator().manual_seed(5)
    q = torch.rand(150, dim, generator=g).to(device)
    s = (torch.rand(300, dim, generator=g) * 1.2 - 0.1).to(device)
    check(q, s, 0.17, backend=backend)


def test_points_exactly_at_radius_are_excluded(device, backend):
    # Exactly representable coordinates: distance is exactly h.
    x = torch.tensor([[0.0, 0.0], [0.5, 0.0], [0.0, 0.5], [0.25, 0.25], [1.0, 0.0]], device=device)
    t = check(x, x, 0.5, backend=backend)
    assert table_lists(t)[0] == [0, 3]


def test_points_on_cell_faces(device, backend):
    # A lattice whose spacing equals the cell size: every point sits on cell faces.
    ax = torch.arange(6, dtype=torch.float32) * 0.25
    x = torch.stack(torch.meshgrid(ax, ax, ax, indexing="ij"), -1).reshape(-1, 3).to(device)
    check(x, x, 0.25, backend=backend)
    check(x, x, 0.2500001, backend=backend)  # now the face neighbours count


def test_everything_in_one_cell(device, backend):
    g = torch.Generator().manual_seed(3)
    x = (torch.rand(200, 3, generator=g) * 1e-3).to(device)
    t = check(x, x, 0.5, capacity=256, cand=4096, backend=backend)
    assert torch.all(t.count == 200)


def test_single_particle_and_empty(device, backend):
    x = torch.tensor([[1.0, 2.0, 3.0]], device=device)
    t = check(x, x, 0.1, backend=backend)
    assert table_lists(t) == [[0]]
    e = torch.zeros(0, 3, device=device)
    t = find_neighbors(e, e, 0.1, 8, 64, backend=backend)
    assert t.index.shape == (0, 8) and not bool(t.overflow)
    t = find_neighbors(x, e, 0.1, 8, 64, backend=backend)
    assert table_lists(t) == [[]]


@pytest.mark.parametrize("offset", [-1e4, -3.7, 2.5e3])
def test_negative_and_large_coordinates(offset, device, backend):
    g = torch.Generator().manual_seed(4)
    x = (torch.rand(300, 3, generator=g, dtype=torch.float64) + offset).to(device)
    check(x, x, 0.2, backend=backend)


def test_widely_spread_points(device, backend):
    x = torch.tensor([[-5e3, 0.0, 0.0], [5e3, 0.0, 0.0], [5e3, 0.05, 0.0], [0.0, 7e3, -7e3]], dtype=torch.float64)
    check(x.to(device), x.to(device), 0.1, backend=backend)


def test_batches_never_mix(device, backend):
    g = torch.Generator().manual_seed(6)
    x = torch.rand(300, 3, generator=g).to(device)
    b = torch.randint(0, 3, (300,), generator=g).to(device)
    check(x, x, 0.25, query_batch=b, source_batch=b, backend=backend)
    # Identical copies in two scenes: each sees only its own copy.
    y = torch.cat([x[:50], x[:50]])
    bb = torch.cat([torch.zeros(50, dtype=torch.int64), torch.ones(50, dtype=torch.int64)]).to(device)
    t = check(y, y, 0.25, query_batch=bb, source_batch=bb, backend=backend)
    rows = table_lists(t)
    assert all(all(j < 50 for j in r) for r in rows[:50]) and all(all(j >= 50 for j in r) for r in rows[50:])


def test_inactive_points_are_ignored(device, backend):
    g = torch.Generator().manual_seed(7)
    x = torch.rand(200, 2, generator=g).to(device)
    active = (torch.rand(200, generator=g) > 0.3).to(device)
    x = torch.where(active[:, None], x, torch.full_like(x, 1e6))  # parked far away
    check(x, x, 0.2, query_active=active, source_active=active, backend=backend)


def test_overflow_is_reported_never_silent(device, backend):
    g = torch.Generator().manual_seed(8)
    x = (torch.rand(100, 3, generator=g) * 0.1).to(device)
    t = find_neighbors(x, x, 0.5, 16, 4096, backend=backend)
    assert bool(t.overflow) and int(t.max_count()) == 100  # true count is kept
    assert torch.equal(t.index, torch.arange(16).expand(100, 16).to(device))  # the first K, sorted
    if backend == "torch":  # only the torch path has a candidate buffer
        assert bool(find_neighbors(x, x, 0.5, 128, 27, backend=backend).overflow)
    search = NeighborSearch(0.5, capacity=16, candidate_capacity=27, backend=backend)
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


@pytest.mark.parametrize("dim", [2, 3])
def test_backends_agree_on_a_dam_break_block(dim):
    import torchsph

    x = torchsph.dam_break(dim=dim, particles=(12,) * dim, spacing=0.05).state.positions
    x = x + 0.01 * torch.randn(x.shape, generator=torch.Generator().manual_seed(0))
    a = find_neighbors(x, x, 0.1, 64, 1024, backend="torch")
    b = find_neighbors(x, x, 0.1, 64, 1024, backend="compiled")
    assert torch.equal(a.index, b.index) and torch.equal(a.count, b.count)


def test_opcheck_on_the_custom_op():
    from torchsph.ops import neighbors_op

    g = torch.Generator().manual_seed(9)
    x = torch.rand(60, 3, generator=g)
    b = torch.randint(0, 2, (60,), generator=g)
    for backend in BACKENDS:
        torch.library.opcheck(neighbors_op, (x, x, 0.3, 32, 512, None, None, None, None, backend))
        torch.library.opcheck(neighbors_op, (x, x, 0.3, 32, 512, b, b, None, None, backend))


def test_torch_compile_fullgraph_through_the_op():
    from torchsph.kernels import poly6

    g = torch.Generator().manual_seed(10)
    x = torch.rand(80, 3, generator=g)

    def density(x):
        t = find_neighbors(x, x, 0.3, 64, 1024, backend="torch")
        xj = t.gather(x)
        r2 = ((x[:, None, :] - xj) ** 2).sum(-1)
        return (t.mask * poly6(r2, 0.3, 3)).sum(1)

    compiled = torch.compile(density, fullgraph=True, backend="eager")
    assert torch.allclose(compiled(x), density(x))


def test_pair_within_an_ulp_of_the_radius_is_classified_alike(backend):
    # float32 |d|^2 equals float32(0.01) here: every backend must round r^2 the same way.
    x = torch.tensor(
        [
            [0.8248665928840637, 1.024680733680725, 0.8741253018379211],
            [0.8244476914405823, 1.0256502628326416, 0.9741197228431702],
        ],
        dtype=torch.float32,
    )
    check(x, x, 0.1, backend=backend)
