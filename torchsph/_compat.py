"""Old import paths of the flat layout (torchsph 0.1), kept working for one release.

``import torchsph.neighbors`` (and every other module that moved into a subpackage) gives
the module at its new path, with a ``DeprecationWarning`` that names it. Checkpoints that
recorded the old paths load through the same aliases.
"""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.util
import sys
import warnings

#: Old module -> new module.
MOVED = {
    "torchsph.neighbors": "torchsph.spatial",
    "torchsph.pairs": "torchsph.sph.context",
    "torchsph._extensions": "torchsph.ops.backends",
    "torchsph.kernels": "torchsph.sph.kernels",
    "torchsph.context": "torchsph.sph.context",
    "torchsph.density": "torchsph.sph.density",
    "torchsph.forces": "torchsph.sph.forces",
    "torchsph.pcisph": "torchsph.sph.pcisph",
    "torchsph.boundary": "torchsph.sph.boundary",
    "torchsph.shifting": "torchsph.sph.shifting",
    "torchsph.integrate": "torchsph.sph.integrate",
    "torchsph.prototype": "torchsph.sph.prototype",
    "torchsph.config": "torchsph.simulator.config",
    "torchsph.scenes": "torchsph.scene.builtin",
    "torchsph.scenefile": "torchsph.scene.file",
    "torchsph.obstacles": "torchsph.scene.obstacles",
    "torchsph.emitters": "torchsph.scene.emitters",
    "torchsph.output": "torchsph.io.frames",
    "torchsph.render": "torchsph.io.render",
    "torchsph.surface": "torchsph.io.surface",
    "torchsph.recording": "torchsph.io.recording",
    "torchsph.monitor": "torchsph.io.monitor",
    "torchsph.checkpoint": "torchsph.io.checkpoint",
    "torchsph.info": "torchsph.cli.info",
}


class _Alias(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    def find_spec(self, fullname, path=None, target=None):
        if fullname not in MOVED:
            return None
        return importlib.util.spec_from_loader(fullname, self)

    def create_module(self, spec):
        new = MOVED[spec.name]
        warnings.warn(f"{spec.name} moved to {new}; import it from there", DeprecationWarning, stacklevel=2)
        return importlib.import_module(new)

    def exec_module(self, module):
        pass


def install() -> None:
    """Add the alias finder to ``sys.meta_path`` (once)."""
    if not any(isinstance(f, _Alias) for f in sys.meta_path):
        sys.meta_path.append(_Alias())
