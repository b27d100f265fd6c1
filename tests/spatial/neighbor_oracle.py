"""O(Nq * Ns) brute-force neighbour lists: the oracle the neighbour tests compare against."""

from __future__ import annotations

import torch

from torchsph.spatial.box import PeriodicBox, minimum_image, squared_norm


def neighbors_brute_force(
    query: torch.Tensor,
    source: torch.Tensor,
    radius: float,
    query_batch: torch.Tensor | None = None,
    source_batch: torch.Tensor | None = None,
    query_active: torch.Tensor | None = None,
    source_active: torch.Tensor | None = None,
    box: PeriodicBox | None = None,
) -> list[list[int]]:
    """O(Nq * Ns) reference: sorted neighbour lists per query (for tests)."""
    d = query[:, None, :] - source[None, :, :]
    d2 = squared_norm(minimum_image(d, None if box is None else box.lengths))
    ok = d2 < radius * radius
    if query_batch is not None:
        ok &= query_batch[:, None] == source_batch[None, :]
    if query_active is not None:
        ok &= query_active[:, None]
    if source_active is not None:
        ok &= source_active[None, :]
    return [torch.nonzero(row).flatten().tolist() for row in ok.cpu()]
