"""Trilinear transfers between the particles and one grid level: the fused ops or the torch reference.

:func:`gather` interpolates a cell-centred field to the particles (the G2P transfer) and
:func:`scatter` spreads per-particle values onto the cells (the sums of the trilinear P2G
average); :func:`scatter_sum` is the torch path's sum into bins (also the PCA's). Both use the multilinear weights of
:meth:`~torchsph.vorticity.grid.GridLevel.trilinear_stencil`.

Where the compiled kernels are available for the tensors' device (and dtype float32 or
float64), the custom ops of :mod:`torchsph.ops.grid` run: they compute each stencil in
registers and keep nothing per particle and corner. Otherwise (``TORCHSPH_NEIGHBOR_BACKEND=torch``,
no compiler, another dtype, or on CUDA before the ops' self-check against the reference has
passed there: :mod:`torchsph.vorticity.transfer_check`) the torch reference runs on the
stencil, which the caller may pass in when it has computed it already. Both are
differentiable in the positions and the values and agree to rounding (tested, values and
gradients).
"""

from __future__ import annotations

import torch
from torch import nn

from ..ops import backends
from ..ops import grid as grid_ops
from .grid import GridLevel

#: The family name of the grid-transfer ops in :func:`torchsph.ops.backends.fused_allowed`.
CHECK_FAMILY = "grid_transfer"


def implementation(which: str):
    """Context manager: within it run the ``"reference"`` transfers everywhere, or the ``"fused"``
    ops wherever they fit without waiting for their self-check (:func:`torchsph.ops.backends.implementation`)."""
    return backends.implementation(CHECK_FAMILY, which)


def fused_available(x: torch.Tensor, *values: torch.Tensor) -> bool:
    """True when :mod:`torchsph.ops.grid` can run on ``x`` ``(N, dim)`` and ``values``: float32 or
    float64 positions of dim 2 or 3, the values on their device with their dtype, and compiled
    kernels for that device that passed their self-check there
    (:func:`torchsph.ops.backends.fused_allowed`)."""
    if x.dim() != 2 or x.shape[1] not in (2, 3) or x.dtype not in (torch.float32, torch.float64):
        return False
    if any(v.dtype != x.dtype or v.device != x.device for v in values):
        return False
    return backends.fused_allowed(CHECK_FAMILY, x.device)


def grid_args(level: GridLevel) -> tuple:
    """``(origin, cell_size, shape, periodic)`` of ``level`` as the ops of :mod:`torchsph.ops.grid` take them."""
    return list(level.origin), float(level.cell_size), list(level.shape), list(level.periodic_axes())


def scatter_sum(src: torch.Tensor, index: torch.Tensor, size: int, backend: str = "native") -> torch.Tensor:
    """Sum rows of ``src`` ``(M, ...)`` into ``size`` bins by ``index`` ``(M,)`` -> ``(size, ...)``."""
    if backend == "torch_scatter":
        import torch_scatter

        return torch_scatter.scatter(src, index, dim=0, dim_size=size, reduce="sum")
    if src.dim() == 1:
        return src.new_zeros(size).scatter_add(0, index, src)
    return src.new_zeros((size,) + tuple(src.shape[1:])).index_add(0, index, src)


def gather(
    level: GridLevel, positions: torch.Tensor, scene: torch.Tensor | None, field: torch.Tensor, stencil=None
) -> torch.Tensor:
    """``(N, C)`` trilinear interpolation of ``field`` ``(scenes * cells, C)`` to ``positions`` ``(N, dim)`` m.

    ``scene``: ``(N,)`` int64 scene ids or ``None``; ``stencil``: the level's
    ``trilinear_stencil(positions, scene)`` if the caller has it (used by the torch path only).
    """
    if fused_available(positions, field):
        return grid_ops.grid_gather(positions, scene, field.contiguous(), *grid_args(level))
    keys, w = level.trilinear_stencil(positions, scene) if stencil is None else stencil
    # One fused weighted gather-sum (differentiable in both the field and the weights);
    # field[keys] would materialise the (N, 2**dim, C) corner values first.
    return nn.functional.embedding_bag(keys, field, per_sample_weights=w, mode="sum")


def scatter(
    level: GridLevel,
    positions: torch.Tensor,
    scene: torch.Tensor | None,
    values: torch.Tensor,
    num_scenes: int,
    stencil=None,
    backend: str = "native",
) -> torch.Tensor:
    """``(num_scenes * cells, C)`` sums ``sum_i w_ic values_i`` of ``values`` ``(N, C)`` at ``positions``.

    ``stencil``: as in :func:`gather`; ``backend``: the :func:`scatter_sum` backend of the torch path.
    """
    if fused_available(positions, values):
        return grid_ops.grid_scatter(positions, scene, values.contiguous(), int(num_scenes), *grid_args(level))
    size = num_scenes * level.num_cells
    keys, w = level.trilinear_stencil(positions, scene) if stencil is None else stencil
    # Corner-major (2**dim, N): the stencil's own storage, so flattening copies nothing; one
    # 1-D scatter per channel is about 2x faster on the CPU than scattering (M, C) rows.
    flat_keys, w = keys.t().reshape(-1), w.t()
    return torch.stack(
        [scatter_sum((w * values[:, c]).reshape(-1), flat_keys, size, backend) for c in range(values.shape[1])], 1
    )
