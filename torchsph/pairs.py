"""Per-pair geometry gathered through a neighbour table.

Everything here is differentiable with respect to positions: the table only supplies
integer indices, distances are recomputed in torch (DESIGN §3).
"""

from __future__ import annotations

import dataclasses

import torch

from .kernels import safe_norm, spiky_gradient
from .neighbors import NeighborTable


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


def pair_geometry(x_query: torch.Tensor, x_source: torch.Tensor, table: NeighborTable, h: float) -> PairGeometry:
    """Build :class:`PairGeometry` for queries ``(N, dim)`` against sources ``(Ns, dim)``."""
    x_ij = x_query[:, None, :] - table.gather(x_source)
    r = safe_norm(x_ij)
    grad = spiky_gradient(x_ij, h, x_query.shape[1], r=r)
    grad = grad * table.mask[..., None].to(grad.dtype)
    return PairGeometry(x_ij=x_ij, r=r, grad_w=grad, table=table)


def squared_distances(x_query: torch.Tensor, x_source: torch.Tensor, table: NeighborTable) -> torch.Tensor:
    """``(N, K)`` squared distances through ``table`` (no gradient kernels)."""
    d = x_query[:, None, :] - table.gather(x_source)
    return (d * d).sum(-1)
