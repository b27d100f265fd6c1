"""torchsph: PCISPH fluids in PyTorch with the multi-level vorticity method.

Core objects: :class:`ParticleState`, :class:`SPHConfig`, :class:`Simulator`,
:func:`find_neighbors`, and the built-in scenes in :mod:`torchsph.scene`. The layers, from
the bottom: ``state``/``errors``, ``ops``, ``spatial``, ``sph``, ``vorticity``,
``simulator``, ``scene``, ``io``, ``run``, ``data``, ``learn``, ``cli`` (README,
"Architecture").
"""

from . import _compat
from .errors import NeighborOverflow, SimulationDiverged
from .scene import Scene, dam_break, make_scene
from .simulator import Simulator, SPHConfig, StepDiagnostics
from .spatial import NeighborTable, find_neighbors
from .state import BoundaryParticles, ParticleState, ParticleType
from .version import __version__

_compat.install()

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
