"""Self-check of the compiled neighbour search on one device against the pure-torch reference.

On a device whose compiled kernels this project's CI cannot run (CUDA), ``backend="auto"``
searches use the ``torchsph::neighbors`` ops only after :func:`check_neighbor_search` found
their tables identical to :mod:`torchsph.spatial.hashing`'s there;
:func:`torchsph.ops.backends.kernels_checked` runs it once per kernel build and GPU model and
records the outcome in the cache.

The check: random points on the device in three cases (3D, two batched scenes with 15 %
inactive queries and sources; 2D, periodic on both axes; 3D, periodic on y), each searched
with room in the table and with a capacity too small, by
:func:`~torchsph.spatial.search.find_neighbors` (queries = sources, and two point sets) and by
a prebuilt :class:`~torchsph.spatial.hashing.SortedCellTable`
(:func:`~torchsph.spatial.search.query_cell_table`), in float32 and float64. With room, index,
count and overflow (false) must be equal; with a capacity too small, both must report overflow
with the same true counts (which neighbours a truncated row keeps is not part of the contract).
"""

from __future__ import annotations

import torch

from ..ops import backends
from .box import PeriodicBox
from .hashing import SortedCellTable
from .search import CHECK_FAMILY, find_neighbors, query_cell_table

#: Search radius of the check cases in m.
RADIUS = 0.1
#: Candidate slots: enough that the reference never overflows on candidates (only on capacity).
CANDIDATES = 512


def _case(kind: str, device: torch.device, dtype: torch.dtype, n: int = 600, seed: int = 0) -> dict:
    """Queries, sources and options of one check case (module docstring)."""
    g = torch.Generator().manual_seed(seed)
    dim = 2 if kind == "2d-periodic" else 3
    side = (n * 0.059**3) ** (1.0 / 3.0) if dim == 3 else (n * 0.046**2) ** 0.5  # about 20 / 15 neighbours
    x = torch.rand(n, dim, generator=g, dtype=torch.float64) * side
    xs = torch.rand(n // 2, dim, generator=g, dtype=torch.float64) * side
    opts: dict = {}
    if kind == "3d-batched":
        opts = {"query_batch": (torch.rand(n, generator=g) > 0.5).long().to(device),
                "source_batch": (torch.rand(n // 2, generator=g) > 0.5).long().to(device),
                "query_active": (torch.rand(n, generator=g) > 0.15).to(device),
                "source_active": (torch.rand(n // 2, generator=g) > 0.15).to(device)}  # fmt: skip
    elif kind == "2d-periodic":
        opts = {"box": PeriodicBox((0.0, 0.0), (side, side), (True, True))}
    else:
        opts = {"box": PeriodicBox((0.0,) * 3, (side,) * 3, (False, True, False))}
    return {"x": x.to(device=device, dtype=dtype), "xs": xs.to(device=device, dtype=dtype), "opts": opts}


def _tables(c: dict, backend: str, capacity: int) -> dict:
    """The fluid-like (sources = queries), the two-set and the prebuilt-table searches of a case."""
    o, x, xs = c["opts"], c["x"], c["xs"]
    self_opts = {k: o[k.replace("source", "query")] for k in o if k.startswith("source")}
    self_opts |= {k: v for k, v in o.items() if not k.startswith("source")}
    prebuilt = SortedCellTable.build(xs, RADIUS, o.get("source_batch"), o.get("source_active"), o.get("box"))
    return {
        "queries = sources": find_neighbors(x, x, RADIUS, capacity, CANDIDATES, backend, **self_opts),
        "two sets": find_neighbors(x, xs, RADIUS, capacity, CANDIDATES, backend, **o),
        "prebuilt table": query_cell_table(prebuilt, x, capacity, CANDIDATES, backend, o.get("query_batch"),
                                           o.get("query_active"), o.get("box")),
    }  # fmt: skip


def check_neighbor_search(device: torch.device | str) -> list[str]:
    """Compare the compiled neighbour search with the reference on ``device`` (module docstring).

    Returns one line per table field that differs (empty when all agree), naming the case, the
    search, the capacity and the dtype.
    """
    device = torch.device(device)
    found = []
    for dtype in (torch.float64, torch.float32):
        for kind in ("3d-batched", "2d-periodic", "3d-periodic-y"):
            c = _case(kind, device, dtype)
            for capacity in (64, 6):
                want, got = _tables(c, "torch", capacity), _tables(c, "compiled", capacity)
                where = f"{kind} {str(dtype).replace('torch.', '')}, capacity {capacity}"
                for search, ref in want.items():
                    if bool(ref.overflow) != (capacity == 6):
                        raise RuntimeError(f"check case {where}, {search}: the reference table overflowed unexpectedly")
                    for f in ("index", "count", "overflow") if capacity == 64 else ("count", "overflow"):
                        a, b = getattr(got[search], f), getattr(ref, f)
                        if a.shape != b.shape or not bool((a.to(b.dtype) == b).all()):
                            found.append(f"neighbors ({where}, {search}): {f} differs")
    return found


backends.register_check(CHECK_FAMILY, check_neighbor_search)
