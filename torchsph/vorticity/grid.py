"""Uniform Eulerian grids of the multi-level method (DESIGN §2, "Grids").

Values live at **cell centres** (a collocated grid), not on the faces of a MAC grid:
the paper's particle-to-grid average, its per-cell PCA and its trilinear transfer back to
the particles all give or take one full vector per cell, so cell-centred storage needs no
face-to-centre averaging (:mod:`torchsph.vorticity.curl` documents the stencil).

Cells of a batch of ``S`` scenes are stored scene after scene: the flat key of cell
``(i, j[, k])`` of scene ``s`` is ``s * num_cells + ((i * ny) + j) * nz + k``, so
particles of different scenes never share a cell.
"""

from __future__ import annotations

import dataclasses
import itertools
import math

import torch


@dataclasses.dataclass(frozen=True)
class GridLevel:
    """One grid level.

    Attributes:
        origin: ``dim`` floats, the lower corner of cell ``(0, ..., 0)`` in m.
        cell_size: edge length of a cell in m.
        shape: cells per axis.
        interval: refresh interval in simulation steps.
    """

    origin: tuple[float, ...]
    cell_size: float
    shape: tuple[int, ...]
    interval: int

    @property
    def dim(self) -> int:
        return len(self.shape)

    @property
    def num_cells(self) -> int:
        return math.prod(self.shape)

    def strides(self) -> tuple[int, ...]:
        """Row-major strides of the flat cell index, one per axis."""
        return tuple(math.prod(self.shape[a + 1 :]) for a in range(self.dim))

    def cell_of(self, x: torch.Tensor) -> torch.Tensor:
        """``(N, dim)`` integer cell coordinates containing ``x`` ``(N, dim)``, clamped to the grid."""
        o = x.new_tensor(self.origin)
        hi = torch.tensor(self.shape, device=x.device) - 1
        c = torch.floor((x.detach() - o) / self.cell_size).to(torch.int64)
        return torch.minimum(torch.maximum(c, torch.zeros_like(c)), hi)

    def flat(self, cell: torch.Tensor, scene: torch.Tensor | None = None) -> torch.Tensor:
        """Flat keys ``(...,)`` of integer cell coordinates ``(..., dim)``, offset by ``scene``."""
        key = (cell * torch.tensor(self.strides(), device=cell.device)).sum(-1)
        if scene is not None:
            key = key + scene * self.num_cells
        return key

    def centers(self, cell: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
        """Cell-centre positions ``(..., dim)`` in m of integer cell coordinates ``(..., dim)``."""
        o = torch.tensor(self.origin, dtype=dtype, device=cell.device)
        return o + (cell.to(dtype) + 0.5) * self.cell_size

    def trilinear_stencil(self, x: torch.Tensor, scene: torch.Tensor | None = None):
        """Multilinear (bi-/trilinear) weights of ``x`` ``(N, dim)`` on the cell centres.

        Returns ``(keys, weights)``, both ``(N, 2**dim)``: the flat keys of the
        ``2**dim`` surrounding cell centres and weights that sum to 1 per particle and
        are differentiable in ``x``. Corners beyond the grid are clamped onto its edge
        cells (constant extension), so every weight lands in a real cell.
        """
        dim = self.dim
        o = x.new_tensor(self.origin)
        g = (x - o) / self.cell_size - 0.5
        base = torch.floor(g.detach())
        frac = g - base
        base = base.to(torch.int64)
        hi = torch.tensor(self.shape, device=x.device) - 1
        keys, weights = [], []
        for corner in itertools.product((0, 1), repeat=dim):
            off = torch.tensor(corner, device=x.device)
            cell = torch.minimum(torch.maximum(base + off, torch.zeros_like(base)), hi)
            w = torch.where(off.bool(), frac, 1.0 - frac).prod(-1)
            keys.append(self.flat(cell, scene))
            weights.append(w)
        return torch.stack(keys, 1), torch.stack(weights, 1)


def multilevel_grids(lo, hi, support_radius: float, levels: int, ratio: int) -> tuple[GridLevel, ...]:
    """Grids spanning the box ``lo..hi``, finest first.

    Level ``k`` has cell size ``support_radius * ratio**k``, ``ceil(extent / cell)``
    cells per axis (at least 1) and refresh interval ``ratio**k`` steps. With the
    paper's dam break box and ``h`` this gives its 42^3 / 21^3 / 11^3 layout.
    """
    lo = tuple(float(v) for v in lo)
    hi = tuple(float(v) for v in hi)
    if len(lo) != len(hi) or len(lo) not in (2, 3) or not all(b > a for a, b in zip(lo, hi)):
        raise ValueError(f"vorticity grid box must be (lo, hi) with 2 or 3 values each and hi > lo, got {lo}, {hi}")
    out = []
    for k in range(levels):
        size = float(support_radius) * ratio**k
        # A tiny tolerance keeps an extent that is an exact multiple of the cell size from
        # gaining an extra cell through rounding.
        shape = tuple(max(1, math.ceil((b - a) / size - 1e-9)) for a, b in zip(lo, hi))
        out.append(GridLevel(origin=lo, cell_size=size, shape=shape, interval=ratio**k))
    return tuple(out)
