"""The one neighbour-search entry point: :func:`find_neighbors`, :func:`query_cell_table` and
:class:`NeighborSearch`, which holds a table's capacities and fits them.

Each call resolves the backend once (:func:`compiled_search`): the compiled
``torchsph::neighbors`` op (C++ on CPU, CUDA on GPU) where it builds, else the pure-torch
reference of :mod:`torchsph.spatial.hashing`. Both give identical tables. On CUDA, ``"auto"``
takes the compiled op only once its self-check against the reference has passed on that GPU
(:mod:`torchsph.spatial.search_check`); ``backend="compiled"`` takes it regardless.
"""

from __future__ import annotations

import math

import torch

from ..ops import backends
from ..ops.neighbors import neighbors_in_table_op, neighbors_op
from .box import PeriodicBox
from .hashing import SortedCellTable, neighbors_torch, query_cell_table_torch
from .table import NeighborTable

#: Backend names a caller may pass (``"auto"``: compiled where it builds, else torch).
BACKENDS = backends.BACKEND_CHOICES
available_backends = backends.available_backends
resolve_backend = backends.resolve_backend
#: The family name of the neighbour ops in :func:`torchsph.ops.backends.kernels_checked`.
CHECK_FAMILY = "neighbors"


def compiled_search(backend: str, device: torch.device) -> bool:
    """True when a search with ``backend`` on ``device`` runs the compiled op: ``"compiled"``
    asked for by name (unless ``TORCHSPH_NEIGHBOR_BACKEND=torch``), or ``"auto"`` where the
    family's gate lets it (:func:`torchsph.ops.backends.fused_allowed`: built, not pinned to the
    reference, self-check passed on CUDA)."""
    if resolve_backend(backend, device) == "torch":  # also validates the name
        return False
    return backend == "compiled" or backends.fused_allowed(CHECK_FAMILY, device)


def _check_capacities(capacity, candidate_capacity) -> None:
    if capacity < 1 or candidate_capacity < 1:
        raise ValueError(f"capacity and candidate_capacity must be >= 1, got {capacity}, {candidate_capacity}")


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
    box: PeriodicBox | None = None,
) -> NeighborTable:
    """The one entry point every caller uses: the ``torchsph::neighbors`` op as a table.

    ``backend``: ``"auto"`` (compiled kernel where available, else torch), ``"torch"``
    or ``"compiled"``. ``box``: optional :class:`PeriodicBox` (minimum-image distances on
    its periodic axes; raises ``ValueError`` when an axis is shorter than ``3 * radius``).
    Other arguments as in :func:`neighbors_torch`.
    """
    if not radius > 0:
        raise ValueError(f"radius must be > 0, got {radius!r}")
    _check_capacities(capacity, candidate_capacity)
    if (query_batch is None) != (source_batch is None):
        raise ValueError("query_batch and source_batch must be given together")
    if query.shape[1] != source.shape[1]:
        raise ValueError(f"query and source must have the same dim, got {query.shape[1]} and {source.shape[1]}")
    plo, plen = (None, None) if box is None else box.op_args(float(radius), query.shape[1])
    if not compiled_search(backend, query.device):
        table = neighbors_torch(
            query.detach(),
            source.detach(),
            float(radius),
            int(capacity),
            int(candidate_capacity),
            query_batch=query_batch,
            source_batch=source_batch,
            query_active=query_active,
            source_active=source_active,
            periodic_lo=plo,
            periodic_length=plen,
        )
        index, count, max_cand, overflow = table.index, table.count, table.max_candidates, table.overflow
    else:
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
            plo,
            plen,
        )
    return NeighborTable(
        index=index, count=count, overflow=overflow, max_candidates=max_cand, num_sources=source.shape[0], box=box
    )


def query_cell_table(
    table: SortedCellTable,
    query: torch.Tensor,
    capacity: int,
    candidate_capacity: int,
    backend: str = "auto",
    query_batch: torch.Tensor | None = None,
    query_active: torch.Tensor | None = None,
    box: PeriodicBox | None = None,
) -> NeighborTable:
    """Neighbours of ``query`` ``(Nq, dim)`` among the prebuilt ``table``'s sources.

    Same output as :func:`find_neighbors` with the table's sources (through the
    ``torchsph::neighbors_in_table`` op). ``query_batch`` is required exactly when the
    table was built with ``source_batch``; ``box`` is only recorded on the result (the
    table's own periodic box is used for the search).
    """
    _check_capacities(capacity, candidate_capacity)
    if (query_batch is not None) != table.batched:
        raise ValueError("query_batch must be given exactly when the table was built with source_batch")
    if query.shape[1] != table.sorted_positions.shape[1]:
        raise ValueError(
            f"query has dim {query.shape[1]} but the table's sources have dim {table.sorted_positions.shape[1]}"
        )
    if not compiled_search(backend, query.device):
        index, count, max_cand, overflow = query_cell_table_torch(
            table, query.detach(), int(capacity), int(candidate_capacity), query_batch=query_batch,
            query_active=query_active,
        )
    else:
        index, count, max_cand, overflow = neighbors_in_table_op(
            query.detach(),
            table.sorted_keys,
            table.perm,
            table.sorted_positions,
            table.grid,
            table.radius,
            int(capacity),
            int(candidate_capacity),
            query_batch,
            query_active,
            table.periodic_length,
        )
    return NeighborTable(
        index=index, count=count, overflow=overflow, max_candidates=max_cand, num_sources=table.num_sources, box=box
    )


def _round_up(n: int, multiple: int = 8) -> int:
    return int(math.ceil(n / multiple) * multiple)


def fitted_capacity(need: int, headroom: float = 1.5) -> int:
    """Slots for a table whose fullest row needs ``need``: ``headroom * need + 1`` rounded up to
    a multiple of 8, skipping multiples of 64.

    Why skip: an int32 row of 64 slots is 256 bytes, and rows at that stride made the fused pair
    sums about 1.4x slower than at 63 or 65 slots on the development machine's CPU (a stride
    effect of its caches, measured, not analysed further); README, "Performance".
    """
    k = _round_up(int(need * headroom) + 1)
    return k + 8 if k % 64 == 0 else k


class NeighborSearch:
    """Holds the capacities of one kind of table and grows them on overflow.

    ``grow(table)`` is called by the driver *outside* the step (it synchronises) after a
    step reported ``overflow``; the step is then recomputed with the larger capacities.
    """

    def __init__(
        self,
        radius: float,
        capacity: int = 64,
        candidate_capacity: int = 256,
        backend: str = "auto",
        box: PeriodicBox | None = None,
    ):
        if not radius > 0:
            raise ValueError(f"radius must be > 0, got {radius!r}")
        self.radius = float(radius)
        self.capacity = int(capacity)
        self.candidate_capacity = int(candidate_capacity)
        self.backend = backend
        self.box = box
        if box is not None:
            box.cells(self.radius)  # validate early

    def __call__(self, query, source, **kwargs) -> NeighborTable:
        kwargs.setdefault("box", self.box)
        return find_neighbors(
            query, source, self.radius, self.capacity, self.candidate_capacity, backend=self.backend, **kwargs
        )

    def build_static(self, source, source_batch=None, source_active=None) -> SortedCellTable:
        """Hash static ``source`` points once (:meth:`SortedCellTable.build`, synchronises)."""
        return SortedCellTable.build(source, self.radius, source_batch, source_active, self.box)

    def query_static(self, table: SortedCellTable, query, query_batch=None, query_active=None) -> NeighborTable:
        """Query a table from :meth:`build_static` with this search's capacities."""
        return query_cell_table(
            table, query, self.capacity, self.candidate_capacity, self.backend, query_batch, query_active, self.box
        )

    def fit_needs(self, need_k: int, need_c: int, headroom: float = 1.5, shrink: bool = False) -> bool:
        """Grow capacities to ``headroom`` times the needs (:func:`fitted_capacity`); True if changed.

        ``shrink=True`` sets them to that size even when it is smaller than today's. The fused
        kernels loop to each row's count, but spare slots still cost time, not only memory: the
        rows are further apart, so a pair sum streams more cache lines of the table (on the
        44,649-particle dam break, 56 fluid / 32 boundary slots instead of 64 / 64 made the step
        1.27x faster on one thread), besides less to write and to keep for backward.
        """
        new_k = fitted_capacity(need_k, headroom)
        new_c = _round_up(int(need_c * headroom) + 1)  # the search's candidate buffer: no table rows
        if not shrink:
            new_k, new_c = max(self.capacity, new_k), max(self.candidate_capacity, new_c)
        changed = (new_k, new_c) != (self.capacity, self.candidate_capacity)
        self.capacity, self.candidate_capacity = new_k, new_c
        return changed

    def fit(self, table: NeighborTable, headroom: float = 1.5) -> bool:
        """:meth:`fit_needs` with what ``table`` needed (synchronises)."""
        return self.fit_needs(int(table.max_count()), int(table.max_candidates), headroom)
