"""Deformation detection by per-cell PCA (DESIGN §2, "Deformation detection").

Per occupied cell of a level: ``Cov = sum_p (p - c)(p - c)^T`` over the particles in the
cell about the cell centre ``c`` (a sum, as in the paper, so it also grows with the
number of particles), its sorted eigenvalues ``lambda_0 <= ... <= lambda_{d-1}`` by a
batched ``torch.linalg.eigvalsh``, and the rate

    ``D = sqrt(sum_m (lambda_m(t) - lambda_m(t - dt_l))^2) / dt_l``   (m^2/s)

over the level's own interval ``dt_l``. A cell is deformable when ``D`` reaches the level's
threshold (:attr:`VorticityConfig.k_deform <torchsph.vorticity.VorticityConfig>`). A
cell that was empty at the previous sample had ``Cov = 0``; at a level's first sample
there is no previous one and no cell is deformable.

Only occupied cells are solved: they are compacted, without a host read, into a buffer
of fixed ``capacity`` (occupied cells first, by a stable sort of the occupancy flags);
more occupied cells than ``capacity`` raise the returned overflow flag, and
:meth:`torchsph.Simulator.run` then grows the capacity and recomputes the steps. The PCA
is a detector, not a differentiable quantity: it runs on detached positions (the
eigenvalue gradient is undefined for repeated eigenvalues, e.g. an isotropic cloud).
"""

from __future__ import annotations

import dataclasses

import torch

from .grid import GridLevel
from .p2g import scatter_sum


@dataclasses.dataclass(frozen=True)
class CellEigenvalues:
    """Result of :func:`cell_eigenvalues` for ``M = num_scenes * num_cells`` cells.

    Attributes:
        eigenvalues: ``(M, dim)`` sorted eigenvalues in m^2 (zero in empty cells).
        occupied: ``(M,)`` bool.
        occupied_count: 0-dim int64, the number of occupied cells.
        overflow: 0-dim bool, more occupied cells than the capacity (eigenvalues of the
            cells beyond it are missing: the result is invalid).
    """

    eigenvalues: torch.Tensor
    occupied: torch.Tensor
    occupied_count: torch.Tensor
    overflow: torch.Tensor


def cell_covariance(
    level: GridLevel,
    positions: torch.Tensor,
    active: torch.Tensor,
    scene: torch.Tensor | None = None,
    num_scenes: int = 1,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Covariance about the cell centre and particle count of every cell.

    Args:
        positions: ``(N, dim)`` in m (detached inside).
        active: ``(N,)`` bool.

    Returns:
        ``(cov, count)``: ``(M, dim, dim)`` in m^2 and ``(M,)`` particle counts.
    """
    x = positions.detach()
    cell = level.cell_of(x)
    keys = level.flat(cell, scene)
    on = active.to(x.dtype)
    d = (x - level.centers(cell, x.dtype)) * on[:, None]
    size = num_scenes * level.num_cells
    cov = scatter_sum(d[:, :, None] * d[:, None, :], keys, size)
    return cov, scatter_sum(on, keys, size)


def cell_eigenvalues(cov: torch.Tensor, count: torch.Tensor, capacity: int | None = None) -> CellEigenvalues:
    """Sorted eigenvalues of the occupied cells' covariances, solved in a compacted batch.

    Args:
        cov: ``(M, dim, dim)`` symmetric covariances.
        count: ``(M,)`` particles per cell.
        capacity: how many cells the eigen-solve takes; ``None`` takes all ``M``.
    """
    m = cov.shape[0]
    cap = m if capacity is None else max(1, min(int(capacity), m))
    occupied = count > 0
    n_occ = occupied.sum()
    # Occupied cells first, in cell order; the tail of the buffer is empty cells (Cov = 0).
    order = torch.argsort((~occupied).to(torch.int8), stable=True)[:cap]
    lam = torch.linalg.eigvalsh(cov[order])
    lam = lam * occupied[order, None].to(lam.dtype)
    eig = cov.new_zeros((m, cov.shape[-1])).index_copy(0, order, lam)
    return CellEigenvalues(eigenvalues=eig, occupied=occupied, occupied_count=n_occ, overflow=n_occ > cap)


def deformation_rate(eigenvalues: torch.Tensor, previous: torch.Tensor, interval_s: float) -> torch.Tensor:
    """``D = |lambda - lambda_prev| / dt_l`` per cell, ``(M,)`` in m^2/s."""
    diff = eigenvalues - previous
    return (diff * diff).sum(-1).sqrt() / interval_s
