"""The :class:`Simulator` (SPH blocks and multi-level vorticity composed into one step),
its :class:`SPHConfig`, per-step :class:`StepDiagnostics` and the :class:`StageTimer`."""

from .config import SPHConfig
from .diagnostics import StepDiagnostics
from .simulator import Simulator
from .timer import StageTimer

__all__ = ["SPHConfig", "Simulator", "StageTimer", "StepDiagnostics"]
