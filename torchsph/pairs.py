"""Per-pair geometry gathered through a neighbour table.

Everything here is differentiable with respect to positions: the table only supplies
integer indices, distances are recomputed in torch (DESIGN §3). With a periodic box the
displacements are minimum images (:func:`torchsph.neighbors.minimum_image`), the same
rounding as every neighbour backend: :func:`torchsph.neighbors.squared_norm` of
:func:`displacements` reproduces the search's decision for every pair.
"""

from __future__ import annotations

import dataclasses

import torch

from .kernels import safe_norm, spiky_gradient
from .neighbors import NeighborTable, PeriodicBox, minimum_image


@dataclasses.dataclass(frozen=True)
class PairGeometry:
    """Geometry of the ``(N, K)`` pairs of a table.

    Attributes:
        x_ij: ``(N, K, dim)`` displacements ``x_i - x_j`` in m (garbage on padding slots).
        r: ``(N, K)`` distances in m.
        grad_w: ``(N, K, dim)`` spiky-kernel gradients w.r.t. ``x_i``, zero on padding.
        table: the table the pairs come from.
    """

    x_ij: torch.Tensor
    r: torch.Tensor
    grad_w: torch.Tensor
    table: NeighborTable


def displacements(
    x_query: torch.Tensor, x_source: torch.Tensor, table: NeighborTable, box: PeriodicBox | None = None
) -> torch.Tensor:
    """``(N, K, dim)`` displacements ``x_i - x_j`` in m through ``table`` (garbage on padding).

    ``box``: periodic box for minimum images; default: the box the table was built with.
    """
    box = table.box if box is None else box
    d = x_query[:, None, :] - table.gather(x_source)
    return minimum_image(d, None if box is None else box.lengths)


def pair_geometry(
    x_query: torch.Tensor, x_source: torch.Tensor, table: NeighborTable, h: float, box: PeriodicBox | None = None
) -> PairGeometry:
    """Build :class:`PairGeometry` for queries ``(N, dim)`` against sources ``(Ns, dim)`` (m).

    ``box``: periodic box (minimum-image displacements); default ``table.box``.
    """
    x_ij = displacements(x_query, x_source, table, box)
    r = safe_norm(x_ij)
    grad = spiky_gradient(x_ij, h, x_query.shape[1], r=r)
    grad = grad * table.mask[..., None].to(grad.dtype)
    return PairGeometry(x_ij=x_ij, r=r, grad_w=grad, table=table)


def squared_distances(
    x_query: torch.Tensor, x_source: torch.Tensor, table: NeighborTable, box: PeriodicBox | None = None
) -> torch.Tensor:
    """``(N, K)`` squared distances in m^2 through ``table`` (no gradient kernels).

    ``box`` as in :func:`pair_geometry`. (Summed with ``sum(-1)``, as before periodic boxes
    existed; kernels vanish at ``r = h``, so this does not need the search's rounding.)
    """
    d = displacements(x_query, x_source, table, box)
    return (d * d).sum(-1)
