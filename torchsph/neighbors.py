"""Fixed-capacity neighbour tables (DESIGN §3), pure-torch reference implementation.

A table answers "which source points lie strictly within ``radius`` of each query
point". It has a fixed capacity ``K`` per query so shapes never depend on data, which is
what lets the step run under CUDA graphs and ``torch.compile``:

* ``index``: ``(Nq, K)`` int64 source indices, sorted ascending per row, padded with the
  sentinel ``Ns`` (the number of sources).
* ``count``: ``(Nq,)`` int64, the *true* number of neighbours (may exceed ``K``).
* ``overflow``: 0-dim bool tensor, ``True`` when any row had more than ``K`` neighbours or
  more than ``candidate_capacity`` candidates. An overflowed table is incomplete and must
  be rebuilt with larger capacities (:meth:`NeighborSearch.grow`); the simulator does so.
  Neighbours are never dropped silently.

The algorithm (hash grid with cell size = radius):

1. cell coordinates ``c = floor((x - lo) / radius)`` on a grid that spans all points with
   a margin of one cell; linear key ``key = batch * n_cells + linear(c)``, x fastest;
2. sources sorted by key;
3. for each query, the ``3^(dim-1)`` runs of cells that are contiguous in key order
   (the three x-neighbours of each (y, z) offset) are found by ``searchsorted``;
4. each run's points are enumerated into ``candidate_capacity / 3^(dim-1)`` slots,
   filtered by distance and compacted into the ``K`` slots.

Everything is tensor code: no ``.item()`` or host synchronisation, so it is safe inside
a captured step. Limits: the grid must have fewer than ``2**62`` cells in total
(about ``1.6e6 * radius`` of extent per axis in 3D); larger extents set ``overflow`` and
:func:`find_neighbors` with ``check=True`` raises.

Compiled backends (another module) implement the same contract and plug in through
:func:`find_neighbors`.
"""

from __future__ import annotations

import dataclasses
import itertools
import math

import torch

_MAX_CELLS = float(2**62)


@dataclasses.dataclass(frozen=True)
class NeighborTable:
    """Result of a neighbour query; see the module docstring for the layout."""

    index: torch.Tensor
    count: torch.Tensor
    overflow: torch.Tensor
    max_candidates: torch.Tensor
    num_sources: int

    @property
    def capacity(self) -> int:
        return self.index.shape[1]

    @property
    def mask(self) -> torch.Tensor:
        """``(Nq, K)`` bool, true where ``index`` holds a real neighbour."""
        return self.index < self.num_sources

    def gather(self, values: torch.Tensor) -> torch.Tensor:
        """Gather per-source ``values`` ``(Ns, ...)`` into ``(Nq, K, ...)``; padding gives 0.

        Differentiable with respect to ``values``.
        """
        pad = values.new_zeros((1,) + tuple(values.shape[1:]))
        return torch.cat([values, pad], dim=0)[self.index]

    def max_count(self) -> torch.Tensor:
        return self.count.max() if self.count.numel() else self.count.new_zeros(())


def squared_norm(d: torch.Tensor) -> torch.Tensor:
    """``sum_a d_a^2`` over the last axis, added left to right.

    The explicit order makes every backend (torch, C++, CUDA) round identically, so pairs
    within an ulp of the radius are classified the same way everywhere.
    """
    out = d[..., 0] * d[..., 0]
    for a in range(1, d.shape[-1]):
        out = out + d[..., a] * d[..., a]
    return out


def _empty_table(nq: int, ns: int, capacity: int, device) -> NeighborTable:
    return NeighborTable(
        index=torch.full((nq, capacity), ns, dtype=torch.int64, device=device),
        count=torch.zeros(nq, dtype=torch.int64, device=device),
        overflow=torch.zeros((), dtype=torch.bool, device=device),
        max_candidates=torch.zeros((), dtype=torch.int64, device=device),
        num_sources=ns,
    )


def _masked_bounds(x: torch.Tensor, active: torch.Tensor | None):
    if active is None:
        return x.min(0).values, x.max(0).values
    big = torch.finfo(x.dtype).max
    lo = torch.where(active[:, None], x, torch.full_like(x, big)).min(0).values
    hi = torch.where(active[:, None], x, torch.full_like(x, -big)).max(0).values
    return lo, hi


def neighbors_torch(
    query: torch.Tensor,
    source: torch.Tensor,
    radius: float,
    capacity: int,
    candidate_capacity: int,
    query_batch: torch.Tensor | None = None,
    source_batch: torch.Tensor | None = None,
    query_active: torch.Tensor | None = None,
    source_active: torch.Tensor | None = None,
    chunk_size: int = 2048,
) -> NeighborTable:
    """Pure-torch neighbour table; the reference every backend is tested against.

    Args:
        query: ``(Nq, dim)`` positions.
        source: ``(Ns, dim)`` positions (may be the same tensor as ``query``; a point is
            then its own neighbour).
        radius: search radius (same unit as positions); pairs with ``|x_q - x_s| < radius``.
        capacity: ``K``, slots per query.
        candidate_capacity: slots for candidates (points in the ``3^dim`` surrounding
            cells) per query, split evenly over the ``3^(dim-1)`` runs of three cells;
            a run holding more than ``candidate_capacity / 3^(dim-1)`` points overflows.
        query_batch, source_batch: optional ``(Nq,)``/``(Ns,)`` int64 scene ids; pairs
            from different scenes are excluded. Give both or neither.
        query_active, source_active: optional bool masks; inactive points have no
            neighbours and are nobody's neighbour.
        chunk_size: queries processed at once (bounds memory to about
            ``chunk_size * candidate_capacity`` entries per temporary).

    Returns:
        :class:`NeighborTable`.
    """
    nq, dim = query.shape
    ns = source.shape[0]
    device = query.device
    if (query_batch is None) != (source_batch is None):
        raise ValueError("query_batch and source_batch must be given together")
    if nq == 0 or ns == 0:
        return _empty_table(nq, ns, capacity, device)
    query = query.detach()
    source = source.detach()

    # Grid over all active points with a one-cell margin on each side, so that the
    # neighbour cells c-1 and c+1 of every point exist and keys never wrap across rows.
    qlo, qhi = _masked_bounds(query, query_active)
    slo, shi = _masked_bounds(source, source_active)
    lo = torch.minimum(qlo, slo)
    hi = torch.maximum(qhi, shi)
    finite = torch.isfinite(lo).all() & torch.isfinite(hi).all()
    lo = torch.where(torch.isfinite(lo), lo, torch.zeros_like(lo)) - radius
    hi = torch.where(torch.isfinite(hi), hi, torch.zeros_like(hi))
    dims = torch.floor((hi - lo) / radius).to(torch.int64) + 2  # (dim,)
    dims = dims.clamp(min=3)

    def cells(x):
        c = torch.floor((x - lo) / radius).to(torch.int64)
        return torch.minimum(c.clamp(min=1), dims - 2)

    strides = [torch.ones((), dtype=torch.int64, device=device)]
    for a in range(dim - 1):
        strides.append(strides[-1] * dims[a])
    n_cells = strides[-1] * dims[dim - 1]
    n_batches = torch.ones((), dtype=torch.int64, device=device)
    if source_batch is not None:
        n_batches = torch.maximum(source_batch.max(), query_batch.max()) + 1
    too_big = (n_cells.to(torch.float64) * n_batches.to(torch.float64)) > _MAX_CELLS
    too_big = too_big | ~finite

    def keys(c, b):
        k = c[:, 0].clone()
        for a in range(1, dim):
            k = k + c[:, a] * strides[a]
        if b is not None:
            k = k + b * n_cells
        return k

    inactive_key = torch.iinfo(torch.int64).max
    skey = keys(cells(source), source_batch)
    if source_active is not None:
        skey = torch.where(source_active, skey, torch.full_like(skey, inactive_key))
    sorted_keys, perm = torch.sort(skey, stable=True)
    # Sources in cell order: a run of cells is a contiguous slice, so candidate gathers
    # are local in memory and only the survivors need mapping back through ``perm``.
    sorted_source = torch.cat([source[perm], source.new_zeros(1, dim)])

    offsets = torch.tensor(
        list(itertools.product((-1, 0, 1), repeat=dim - 1)), dtype=torch.int64, device=device
    ).reshape(-1, dim - 1)  # (R, dim-1): offsets in y (and z); x is covered by the run
    n_runs = offsets.shape[0]
    # Candidate slots are split evenly over the runs: run r of query i occupies
    # slots [r * per_run, (r + 1) * per_run).
    per_run = max(1, -(-candidate_capacity // n_runs))
    r2 = radius * radius
    slots = torch.arange(per_run, device=device)
    perm_ext = torch.cat([perm, perm.new_full((1,), ns)])  # the padding position maps to the sentinel
    out_index, out_count, out_cand = [], [], []
    for start in range(0, nq, chunk_size):
        q = query[start : start + chunk_size]
        cq = cells(q)
        qb = None if query_batch is None else query_batch[start : start + chunk_size]
        c_lo = cq[:, None, :].repeat(1, n_runs, 1)
        c_lo[:, :, 1:] += offsets
        c_lo[:, :, 0] -= 1
        k_lo = keys(c_lo.reshape(-1, dim), None if qb is None else qb.repeat_interleave(n_runs)).view(-1, n_runs)
        first = torch.searchsorted(sorted_keys, k_lo)
        last = torch.searchsorted(sorted_keys, k_lo + 2, right=True)  # +2: cells x-1 .. x+1
        length = last - first  # (n, R)
        n = q.shape[0]
        pos = first[:, :, None] + slots  # (n, R, per_run) positions in sorted order
        valid = slots < length[:, :, None]
        pos = torch.where(valid, pos, ns).view(n, -1)  # ns: the zero row, masked below
        d = q[:, None, :] - sorted_source[pos]
        within = valid.view(n, -1) & (squared_norm(d) < r2)
        if query_active is not None:
            within = within & query_active[start : start + chunk_size, None]
        count = within.sum(1)
        slot = within.cumsum(1) - 1
        keep = within & (slot < capacity)
        table = torch.full((n, capacity + 1), ns, dtype=torch.int64, device=device)
        table.scatter_(1, torch.where(keep, slot, capacity), torch.where(keep, pos, ns))
        out_index.append(perm_ext[table[:, :capacity]].sort(dim=1).values)
        out_count.append(count)
        out_cand.append(length.max() * n_runs)
    count = torch.cat(out_count)
    max_cand = torch.stack(out_cand).max()
    overflow = (count.max() > capacity) | (max_cand > candidate_capacity) | too_big
    return NeighborTable(
        index=torch.cat(out_index), count=count, overflow=overflow, max_candidates=max_cand, num_sources=ns
    )


def neighbors_brute_force(
    query: torch.Tensor,
    source: torch.Tensor,
    radius: float,
    query_batch: torch.Tensor | None = None,
    source_batch: torch.Tensor | None = None,
    query_active: torch.Tensor | None = None,
    source_active: torch.Tensor | None = None,
) -> list[list[int]]:
    """O(Nq * Ns) reference: sorted neighbour lists per query (for tests)."""
    d2 = squared_norm(query[:, None, :] - source[None, :, :])
    ok = d2 < radius * radius
    if query_batch is not None:
        ok &= query_batch[:, None] == source_batch[None, :]
    if query_active is not None:
        ok &= query_active[:, None]
    if source_active is not None:
        ok &= source_active[None, :]
    return [torch.nonzero(row).flatten().tolist() for row in ok.cpu()]


BACKENDS = ("auto", "torch", "compiled")


def available_backends() -> list[str]:
    return list(BACKENDS)


def resolve_backend(backend: str, device: torch.device) -> str:
    """``"auto"`` becomes what runs on ``device``: ``"compiled"`` where it builds, else ``"torch"``.

    The environment variable ``TORCHSPH_NEIGHBOR_BACKEND=torch`` forces pure torch.
    """
    from . import _extensions

    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {list(BACKENDS)}, got {backend!r}")
    if _extensions.requested_backend() == "torch":
        return "torch"
    if backend == "auto":
        return _extensions.backend_for(torch.device(device))
    return backend


def find_neighbors(
    query,
    source,
    radius,
    capacity,
    candidate_capacity,
    backend: str = "auto",
    query_batch=None,
    source_batch=None,
    query_active=None,
    source_active=None,
) -> NeighborTable:
    """The one entry point every caller uses: the ``torchsph::neighbors`` op as a table.

    ``backend``: ``"auto"`` (compiled kernel where available, else torch), ``"torch"``
    or ``"compiled"``. Arguments as in :func:`neighbors_torch`.
    """
    from .ops import neighbors_op

    if not radius > 0:
        raise ValueError(f"radius must be > 0, got {radius!r}")
    if capacity < 1 or candidate_capacity < 1:
        raise ValueError(f"capacity and candidate_capacity must be >= 1, got {capacity}, {candidate_capacity}")
    if (query_batch is None) != (source_batch is None):
        raise ValueError("query_batch and source_batch must be given together")
    if query.shape[1] != source.shape[1]:
        raise ValueError(f"query and source must have the same dim, got {query.shape[1]} and {source.shape[1]}")
    backend = resolve_backend(backend, query.device)
    index, count, max_cand, overflow = neighbors_op(
        query.detach(),
        source.detach(),
        float(radius),
        int(capacity),
        int(candidate_capacity),
        query_batch,
        source_batch,
        query_active,
        source_active,
        backend,
    )
    return NeighborTable(
        index=index, count=count, overflow=overflow, max_candidates=max_cand, num_sources=source.shape[0]
    )


def _round_up(n: int, multiple: int = 8) -> int:
    return int(math.ceil(n / multiple) * multiple)


class NeighborSearch:
    """Holds the capacities of one kind of table and grows them on overflow.

    ``grow(table)`` is called by the driver *outside* the step (it synchronises) after a
    step reported ``overflow``; the step is then recomputed with the larger capacities.
    """

    def __init__(self, radius: float, capacity: int = 64, candidate_capacity: int = 256, backend: str = "auto"):
        if not radius > 0:
            raise ValueError(f"radius must be > 0, got {radius!r}")
        self.radius = float(radius)
        self.capacity = int(capacity)
        self.candidate_capacity = int(candidate_capacity)
        self.backend = backend

    def __call__(self, query, source, **kwargs) -> NeighborTable:
        return find_neighbors(
            query, source, self.radius, self.capacity, self.candidate_capacity, backend=self.backend, **kwargs
        )

    def fit_needs(self, need_k: int, need_c: int, headroom: float = 1.5) -> bool:
        """Grow capacities to ``headroom`` times the needs (never shrink); True if changed."""
        new_k = max(self.capacity, _round_up(int(need_k * headroom) + 1))
        new_c = max(self.candidate_capacity, _round_up(int(need_c * headroom) + 1))
        changed = (new_k, new_c) != (self.capacity, self.candidate_capacity)
        self.capacity, self.candidate_capacity = new_k, new_c
        return changed

    def fit(self, table: NeighborTable, headroom: float = 1.5) -> bool:
        """:meth:`fit_needs` with what ``table`` needed (synchronises)."""
        return self.fit_needs(int(table.max_count()), int(table.max_candidates), headroom)
