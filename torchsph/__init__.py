"""torchsph: PCISPH fluids in PyTorch with the multi-level vorticity method.

Core objects: :class:`ParticleState`, :class:`SPHConfig`, :class:`Simulator`,
:func:`find_neighbors`, and the built-in scenes in :mod:`torchsph.scenes`.
"""

from .config import SPHConfig
from .errors import NeighborOverflow, SimulationDiverged
from .neighbors import NeighborTable, find_neighbors
from .scenes import Scene, dam_break, make_scene
from .simulator import Simulator, StepDiagnostics
from .state import BoundaryParticles, ParticleState, ParticleType

__version__ = "0.1.0"

__all__ = [
    "BoundaryParticles",
    "NeighborOverflow",
    "NeighborTable",
    "ParticleState",
    "ParticleType",
    "SPHConfig",
    "Scene",
    "SimulationDiverged",
    "Simulator",
    "StepDiagnostics",
    "__version__",
    "dam_break",
    "find_neighbors",
    "make_scene",
]
