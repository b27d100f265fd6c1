"""Particle-to-grid scatter of velocities.

The cell velocity is a weighted average ``u_c = sum_i w_ic v_i / sum_i w_ic``. The paper
writes the weight as ``d_i``, the particle's distance to the cell centre; read literally
that gives far particles more weight, so it is kept as the option ``"distance"`` and the
default is the usual tent weight that falls with distance:

* ``"trilinear"`` (default): multilinear weights on the ``2**dim`` nearest cell centres
  (the particle-in-cell tent function); a particle also informs neighbouring cells.
* ``"box"``: the plain mean of the particles inside the cell.
* ``"distance"``: the literal ``w = |x_i - c|`` over the particles inside the cell; a cell
  whose particles all sit exactly on its centre (zero total weight) takes the box mean.

The trilinear sums go through :func:`torchsph.vorticity.transfer.scatter`: the fused
``torchsph::grid_scatter`` op where the compiled kernels run, else the torch reference on
the stencil. Other sums (and the reference) go through
:func:`~torchsph.vorticity.transfer.scatter_sum`:
``Tensor.scatter_add`` (1-D values) or ``Tensor.index_add`` (rows) natively, or
``torch_scatter.scatter`` when that optional package is installed and selected; both give
the same numbers (tested). Everything is differentiable with respect to the
velocities (and, for ``"trilinear"``, the positions).
"""

from __future__ import annotations

import torch
from torch import nn

from ..ops.backends import torch_scatter_available
from . import transfer
from .grid import GridLevel
from .transfer import scatter_sum


def resolve_scatter(backend: str) -> str:
    """``"auto"`` -> ``"torch_scatter"`` when installed, else ``"native"``."""
    if backend == "auto":
        return "torch_scatter" if torch_scatter_available() else "native"
    if backend == "torch_scatter" and not torch_scatter_available():
        raise ValueError("scatter='torch_scatter' needs the optional torch-scatter package; use 'native' or 'auto'")
    if backend not in ("native", "torch_scatter"):
        raise ValueError(f"scatter must be 'auto', 'native' or 'torch_scatter', got {backend!r}")
    return backend


class ParticleToGrid(nn.Module):
    """Weighted-average velocity per cell of one :class:`GridLevel`.

    Args:
        weight: ``"trilinear"``, ``"box"`` or ``"distance"`` (module docstring).
        scatter: ``"auto"``, ``"native"`` or ``"torch_scatter"``.
    """

    def __init__(self, weight: str = "trilinear", scatter: str = "auto"):
        super().__init__()
        if weight not in ("trilinear", "box", "distance"):
            raise ValueError(f"weight must be 'trilinear', 'box' or 'distance', got {weight!r}")
        self.weight = weight
        self.scatter = resolve_scatter(scatter)

    def forward(
        self,
        level: GridLevel,
        positions: torch.Tensor,
        velocities: torch.Tensor,
        active: torch.Tensor,
        scene: torch.Tensor | None = None,
        num_scenes: int = 1,
        stencil: tuple[torch.Tensor, torch.Tensor] | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Scatter velocities onto ``level``.

        Args:
            positions, velocities: ``(N, dim)`` in m and m/s.
            active: ``(N,)`` bool; inactive particles contribute nothing.
            scene: optional ``(N,)`` int64 scene index; ``num_scenes`` scenes in all.
            stencil: ``level.trilinear_stencil(positions, scene)`` when the caller has it
                already (the torch path of the trilinear weight reuses it).

        Returns:
            ``(u, weight_sum)``: ``(num_scenes * num_cells, dim)`` cell velocities in m/s
            (zero in cells no particle reaches) and ``(num_scenes * num_cells,)`` total
            weights (``> 0`` exactly where the cell velocity is defined).
        """
        size = num_scenes * level.num_cells
        on = active.to(velocities.dtype)
        if self.weight == "trilinear":
            # Sums of w v and of w in one transfer (transfer.scatter: the fused op or the reference).
            values = torch.cat([velocities * on[:, None], on[:, None]], 1)
            sums = transfer.scatter(level, positions, scene, values, num_scenes, stencil, self.scatter)
            num, wsum = sums[:, :-1], sums[:, -1]
        else:
            cell = level.cell_of(positions)
            keys = level.flat(cell, scene)
            v = velocities
            if self.weight == "box":
                w = on
            else:
                w = level.offset_from_center(positions, cell).norm(dim=1) * on
            wsum = scatter_sum(w, keys, size, self.scatter)
            num = scatter_sum(w[:, None] * v, keys, size, self.scatter)
        u = num / torch.where(wsum > 0, wsum, torch.ones_like(wsum))[:, None]
        if self.weight == "distance":
            # Cells whose particles all sit on the centre have zero total distance weight.
            count = scatter_sum(on, keys, size, self.scatter)
            mean = scatter_sum(on[:, None] * v, keys, size, self.scatter)
            mean = mean / torch.where(count > 0, count, torch.ones_like(count))[:, None]
            fallback = (wsum <= 0) & (count > 0)
            u = torch.where(fallback[:, None], mean, u)
            wsum = torch.where(fallback, count, wsum)
        return u, wsum
