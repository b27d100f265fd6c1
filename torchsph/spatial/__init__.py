"""Spatial search: fixed-capacity neighbour tables, periodic boxes and minimum images, the
pure-torch hash-grid reference, the search entry point and per-pair displacements.

* :mod:`~torchsph.spatial.table`: :class:`NeighborTable` (indices, counts, overflow).
* :mod:`~torchsph.spatial.box`: :class:`PeriodicBox`, :func:`minimum_image`.
* :mod:`~torchsph.spatial.hashing`: the pure-torch search (:class:`SortedCellTable`).
* :mod:`~torchsph.spatial.search`: :func:`find_neighbors`, :class:`NeighborSearch`.
* :mod:`~torchsph.spatial.pairs`: :func:`displacements`, :func:`squared_distances`.
* :mod:`~torchsph.spatial.search_check`: the compiled search's self-check against the
  reference, which importing this package registers (:func:`torchsph.ops.backends.register_check`).
"""

from . import search_check  # noqa: F401  (registers the self-check of the compiled neighbour search)
from .box import PeriodicBox, minimum_image, squared_norm, wrap_positions
from .hashing import SortedCellTable, neighbors_torch, query_cell_table_torch
from .pairs import displacements, safe_norm, squared_distances
from .search import BACKENDS, NeighborSearch, available_backends, find_neighbors, query_cell_table, resolve_backend
from .table import NeighborTable

__all__ = [
    "BACKENDS",
    "NeighborSearch",
    "NeighborTable",
    "PeriodicBox",
    "SortedCellTable",
    "available_backends",
    "displacements",
    "find_neighbors",
    "minimum_image",
    "neighbors_torch",
    "query_cell_table",
    "query_cell_table_torch",
    "resolve_backend",
    "safe_norm",
    "squared_distances",
    "squared_norm",
    "wrap_positions",
]
