"""The ``torchsph::neighbors`` custom op (``torch.library``).

One op, three implementations chosen by its ``backend`` argument and the device:

* ``"torch"``: :func:`torchsph.neighbors.neighbors_torch` (reference, any device);
* ``"compiled"``: the C++/OpenMP kernel on CPU tensors, the CUDA kernel on CUDA tensors
  (built lazily, see :mod:`torchsph._extensions`), falling back to torch when unavailable;
* a fake (meta) implementation, so ``torch.compile`` can trace callers with fixed shapes.

It returns integer indices and counts only (plus the overflow flag): distances are
recomputed in torch by the caller, so the op needs no backward.
"""

from __future__ import annotations

import torch
from torch import Tensor

from . import _extensions


def _empty(t: Tensor | None) -> Tensor:
    return torch.empty(0) if t is None else t


@torch.library.custom_op("torchsph::neighbors", mutates_args=())
def neighbors_op(
    query: Tensor,
    source: Tensor,
    radius: float,
    capacity: int,
    candidate_capacity: int,
    query_batch: Tensor | None,
    source_batch: Tensor | None,
    query_active: Tensor | None,
    source_active: Tensor | None,
    backend: str,
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Returns ``(index (Nq, K) int64, count (Nq,) int64, max_candidates () int64, overflow () bool)``."""
    if backend == "compiled":
        ext = _extensions.cpu_extension() if query.device.type == "cpu" else _extensions.cuda_extension()
        if ext is not None:
            args = (
                query.detach(),
                source.detach(),
                float(radius),
                int(capacity),
                _empty(query_batch),
                _empty(source_batch),
                _empty(query_active),
                _empty(source_active),
            )
            if query.device.type == "cpu":
                return tuple(ext.neighbors_cpu(*args))
            with torch.cuda.device(query.device):
                return tuple(ext.neighbors_cuda(*args, torch.cuda.current_stream().cuda_stream))
    elif backend != "torch":
        raise ValueError(f"backend must be 'torch' or 'compiled', got {backend!r}")
    from .neighbors import neighbors_torch

    t = neighbors_torch(
        query,
        source,
        radius,
        capacity,
        candidate_capacity,
        query_batch=query_batch,
        source_batch=source_batch,
        query_active=query_active,
        source_active=source_active,
    )
    return t.index, t.count, t.max_candidates, t.overflow


@neighbors_op.register_fake
def _(
    query, source, radius, capacity, candidate_capacity, query_batch, source_batch, query_active, source_active, backend
):
    nq = query.shape[0]
    return (
        query.new_empty((nq, capacity), dtype=torch.int64),
        query.new_empty((nq,), dtype=torch.int64),
        query.new_empty((), dtype=torch.int64),
        query.new_empty((), dtype=torch.bool),
    )
