"""The particles' memory order inside :meth:`Simulator.run`: cell order, the user's order outside.

A step's pair sums read, for every pair, the neighbour's position and per-particle values.
When particles near in space are near in memory those reads hit the caches; particles in no
spatial order made the 44,649-particle step 1.2-1.5x slower (``benchmarks/ordering.py``).
Particles move, so an order taken once decays. :class:`CellOrder` sorts them by cell every
``every`` steps of the state's step counter (cells of the search radius, as the neighbour
search's, ordered by scene, then z, y, x; inactive particles last; stable within a cell, in
the caller's order) and carries the permutation as ids:
``ids[k]`` is the caller's index of the particle held at position ``k``.
:meth:`CellOrder.user_order` gives any state back in the caller's order, so callbacks,
outputs, datasets, checkpoints and the state ``run`` returns never show the internal order.

The cells are anchored at the origin, not at the particles' bounds, so the order of one
scene's particles does not depend on the other scenes of a batch: a trajectory generated
alone gives the bytes it gives in a batch (``tests/data``). Sorting synchronises (it checks
that the keys fit in int64): it runs in the run loop between two steps, never inside one.
"""

from __future__ import annotations

import torch

from ..state import ParticleState

_MAX_KEY = 2.0**62  # keys above this (a huge or non-finite cloud) skip the sort


def cell_order(state: ParticleState, radius: float) -> torch.Tensor | None:
    """``(N,)`` int64 permutation that sorts ``state`` by (scene, cell z, y, x), inactive last, stable.

    Cells are ``floor(x / radius)`` per axis; their lexicographic order is independent of the
    cloud's extent. ``None`` when the active particles are not finite or span more than
    ``2**62`` keys (the run then keeps its order; its divergence checks report the cause).
    """
    active = state.active
    if not bool(active.any()):
        return None
    cells = torch.floor(state.positions.detach() / radius)
    lo = cells[active].amin(0)
    extent = cells[active].amax(0) - lo + 1
    scenes = 1 if state.batch is None else int(state.batch.max()) + 1
    size = float(extent.prod()) * scenes
    if not size < _MAX_KEY:  # also NaN
        return None
    digits = (cells - lo).clamp(min=0).to(torch.int64)
    extent = extent.to(torch.int64)
    key = torch.zeros_like(state.masses, dtype=torch.int64) if state.batch is None else state.batch.clone()
    for axis in reversed(range(state.dim)):  # z most significant, x least
        key = key * extent[axis] + digits[:, axis]
    key = torch.where(active, key, torch.full_like(key, int(_MAX_KEY)))
    return torch.sort(key, stable=True).indices


class CellOrder:
    """Keeps a run's particles in cell order and maps them back to the caller's order.

    The particles are sorted before every step whose ``state.step`` is a multiple of
    ``every``, from the state in the caller's order, so the internal order is a function of
    the state at the last such step. The states handed out carry it as
    :attr:`ParticleState.cell_order`; :meth:`start` takes it up again, so a run resumed from
    any step (a checkpoint keeps the field) steps in the order of the uninterrupted run and
    reproduces it bit for bit.

    Args:
        every: steps between sorts; 0 never sorts (the state keeps the caller's order).
        radius: the cell size, m (the fluid search radius).
    """

    def __init__(self, every: int, radius: float):
        if isinstance(every, bool) or not isinstance(every, int) or every < 0:
            raise ValueError(f"sort_every must be an integer >= 0 (0: never), got {every!r}")
        self.every = every
        self.radius = float(radius)
        self.ids: torch.Tensor | None = None  # None: the caller's order
        self._inverse: torch.Tensor | None = None  # position of each caller's particle, for ids
        self._inverse_of: torch.Tensor | None = None  # the ids _inverse was computed for

    def start(self, state: ParticleState) -> ParticleState:
        """The caller's ``state`` in the internal order its ``cell_order`` names (if that is a
        permutation of its particles; anything else is ignored), else as it is."""
        ids = state.cell_order
        self.ids = None
        if self.every == 0 or ids is None:
            return state.replace(cell_order=None)
        n = state.num_particles
        if not torch.equal(torch.sort(ids).values, torch.arange(n, device=ids.device)):
            return state.replace(cell_order=None)
        self.ids = ids
        return state.take(ids)

    def before_step(self, state: ParticleState) -> ParticleState:
        """``state`` (internal order) sorted anew when its step is a multiple of ``every``."""
        if self.every == 0 or state.step % self.every != 0 or state.num_particles == 0:
            return state
        user = self.user_order(state).replace(cell_order=None)
        self.ids = cell_order(user, self.radius)
        return user if self.ids is None else user.take(self.ids)

    def user_order(self, state: ParticleState) -> ParticleState:
        """``state`` (internal order) in the caller's order, carrying the order as ``cell_order``."""
        if self.ids is None:
            return state
        if self._inverse_of is not self.ids:  # once per sort, not per callback
            self._inverse = torch.empty_like(self.ids)
            self._inverse[self.ids] = torch.arange(self.ids.shape[0], device=self.ids.device)
            self._inverse_of = self.ids
        return state.take(self._inverse).replace(cell_order=self.ids)
