"""Custom ops and the machinery around them: registration (``torch.library``), fakes,
the lazy build of their C++ and CUDA kernels (:mod:`~torchsph.ops.build`, sources in
``torchsph/csrc/<op>/``) and the one module that decides what runs
(:mod:`~torchsph.ops.backends`).

* :mod:`~torchsph.ops.neighbors`: the neighbour-search ops;
* :mod:`~torchsph.ops.pairs`: the fused SPH pair sums (density, viscosity, pressure,
  concentration gradient) with analytic backward ops, chosen in :mod:`torchsph.sph.pairsum`;
* :mod:`~torchsph.ops.grid`: the trilinear particle-grid transfers of the vorticity grids,
  chosen in :mod:`torchsph.vorticity.transfer`.

Ops here run compiled kernels only; the pure-torch reference of each lives with its
concept (:mod:`torchsph.spatial.hashing` for the neighbour search) and the layer that
owns the concept chooses between them through :func:`~torchsph.ops.backends.resolve_backend`.
"""

from . import grid, pairs
from .backends import (
    BACKEND_CHOICES,
    BACKEND_ENV,
    ISA_CHOICES,
    ISA_ENV,
    backend_for,
    cpu_extension,
    cpu_isa,
    cuda_extension,
    requested_backend,
    resolve_backend,
)
from .neighbors import neighbors_in_table_op, neighbors_op

__all__ = [
    "BACKEND_CHOICES",
    "BACKEND_ENV",
    "ISA_CHOICES",
    "ISA_ENV",
    "backend_for",
    "cpu_extension",
    "cpu_isa",
    "cuda_extension",
    "grid",
    "neighbors_in_table_op",
    "neighbors_op",
    "pairs",
    "requested_backend",
    "resolve_backend",
]
