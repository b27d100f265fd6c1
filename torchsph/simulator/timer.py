"""Per-stage wall-clock timing of a step, for benchmarks."""

from __future__ import annotations

import time

import torch


class StageTimer:
    """Optional per-stage wall-clock timer; synchronises the device at each mark.

    Only for benchmarks: passing it to a step adds synchronisation.
    """

    def __init__(self, device: torch.device | str = "cpu"):
        self.device = torch.device(device)
        self.totals: dict[str, float] = {}
        self._t = None

    def _sync(self):
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)

    def start(self):
        self._sync()
        self._t = time.perf_counter()

    def mark(self, name: str):
        self._sync()
        now = time.perf_counter()
        self.totals[name] = self.totals.get(name, 0.0) + now - self._t
        self._t = now
