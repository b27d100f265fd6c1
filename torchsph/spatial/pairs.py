"""Per-pair displacements and distances gathered through a neighbour table.

Everything here is differentiable with respect to positions: the table only supplies
integer indices, distances are recomputed in torch. With a periodic box the displacements
are minimum images (:func:`torchsph.spatial.minimum_image`), the same rounding as every
neighbour backend: :func:`torchsph.spatial.squared_norm` of :func:`displacements`
reproduces the search's decision for every pair.
"""

from __future__ import annotations

import torch

from .box import PeriodicBox, minimum_image
from .table import NeighborTable


def safe_norm(x: torch.Tensor, eps: float = 1e-12) -> torch.Tensor:
    """``|x|`` over the last axis with a finite gradient at ``x = 0``.

    Uses the double-``where`` pattern so that autograd never sees ``sqrt(0)``.
    Returns shape ``x.shape[:-1]``; exact zeros stay zero.
    """
    sq = (x * x).sum(-1)
    nonzero = sq > eps * eps
    safe_sq = torch.where(nonzero, sq, torch.ones_like(sq))
    return torch.where(nonzero, safe_sq.sqrt(), torch.zeros_like(sq))


def displacements(
    x_query: torch.Tensor, x_source: torch.Tensor, table: NeighborTable, box: PeriodicBox | None = None
) -> torch.Tensor:
    """``(N, K, dim)`` displacements ``x_i - x_j`` in m through ``table`` (garbage on padding).

    ``box``: periodic box for minimum images; default: the box the table was built with.
    """
    box = table.box if box is None else box
    d = x_query[:, None, :] - table.gather(x_source)
    return minimum_image(d, None if box is None else box.lengths)


def squared_distances(
    x_query: torch.Tensor, x_source: torch.Tensor, table: NeighborTable, box: PeriodicBox | None = None
) -> torch.Tensor:
    """``(N, K)`` squared distances in m^2 through ``table`` (no gradient kernels).

    ``box`` as in :func:`pair_geometry`. (Summed with ``sum(-1)``, as before periodic boxes
    existed; kernels vanish at ``r = h``, so this does not need the search's rounding.)
    """
    d = displacements(x_query, x_source, table, box)
    return (d * d).sum(-1)
