"""Multi-level vorticity, one concept of the method per module (Jang, Blanco i Ribera, Bae and
Noh, "Simulating SPH Fluid with Multi-Level Vorticity").

* :mod:`.config` -- :class:`VorticityConfig`;
* :mod:`.grid` -- the uniform grid levels and their trilinear stencil;
* :mod:`.p2g` -- particle-to-grid velocity scatter;
* :mod:`.curl` -- finite-difference curl on the collocated grid;
* :mod:`.deformation` -- per-cell PCA and the deformation rate ``D``;
* :mod:`.confinement` -- the paper's and SPlisHSPlasH's confinement accelerations;
* :mod:`.multilevel` -- :class:`MultiLevelVorticity`, composing them per step;
* :mod:`.measure` -- SPH vorticity and enstrophy, independent of the grids;
* :mod:`.transfer` -- the particle-grid transfers (fused ops or the torch reference), and
  :mod:`.transfer_check`, their self-check against the reference, which importing this package
  registers (:func:`torchsph.ops.backends.register_check`).
"""

from . import transfer_check  # noqa: F401  (registers the self-check of the fused grid transfers)
from .config import VorticityConfig
from .measure import enstrophy, sph_vorticity
from .multilevel import MultiLevelVorticity, VorticityDiagnostics, VorticityState, particle_vorticity

__all__ = [
    "MultiLevelVorticity",
    "VorticityConfig",
    "VorticityDiagnostics",
    "VorticityState",
    "enstrophy",
    "particle_vorticity",
    "sph_vorticity",
]
