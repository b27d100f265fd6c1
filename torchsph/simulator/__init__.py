"""The :class:`Simulator` (SPH blocks and multi-level vorticity composed into one step),
its :class:`SPHConfig`, per-step :class:`StepDiagnostics` and the :class:`StageTimer`."""

from ..timing import StageTimer
from .config import SPHConfig
from .diagnostics import StepDiagnostics
from .simulator import Simulator

__all__ = ["SPHConfig", "Simulator", "StageTimer", "StepDiagnostics"]
