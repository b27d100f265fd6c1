"""Per-stage wall-clock timing of a step, for benchmarks.

``with timer.stage("density"): ...`` adds the block's wall time to ``timer.totals["density"]``;
inside a stage, ``timer.lap("name")`` records the time since the stage began or since the
previous lap (the sub-stages of multi-level vorticity). :data:`NO_TIMER` does nothing, so
the step is written once, timed or not. A :class:`StageTimer` synchronises the CUDA device
at every boundary: use it only in benchmarks.
"""

from __future__ import annotations

import contextlib
import time

import torch


class StageTimer:
    """Accumulates seconds per stage name in :attr:`totals`.

    Args:
        device: the device whose stream is synchronised at each boundary (CUDA only).
    """

    def __init__(self, device: torch.device | str = "cpu"):
        self.device = torch.device(device)
        self.totals: dict[str, float] = {}
        self._lap = time.perf_counter()

    def _sync(self) -> float:
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
        return time.perf_counter()

    def _add(self, name: str, seconds: float) -> None:
        self.totals[name] = self.totals.get(name, 0.0) + seconds

    @contextlib.contextmanager
    def stage(self, name: str | None = None):
        """Time the block as ``name`` (``None``: only start the laps of the block)."""
        start = self._lap = self._sync()
        yield self
        if name is not None:
            self._add(name, self._sync() - start)

    def lap(self, name: str) -> None:
        """Record the time since the enclosing stage began or the previous lap as ``name``."""
        now = self._sync()
        self._add(name, now - self._lap)
        self._lap = now


class _NoTimer:
    """A timer that measures nothing (the default of every step)."""

    _null = contextlib.nullcontext()

    def stage(self, name: str | None = None):
        return self._null

    def lap(self, name: str) -> None:
        pass


#: The do-nothing timer.
NO_TIMER = _NoTimer()
