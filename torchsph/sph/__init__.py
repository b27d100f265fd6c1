"""SPH building blocks, each an ``nn.Module`` or a pure function usable alone.

* :mod:`~torchsph.sph.kernels`: smoothing kernels (Müller et al. 2003) for dim 2 and 3.
* :mod:`~torchsph.sph.prototype`: the prototype lattice particle (mass, PCISPH ``delta``).
* :mod:`~torchsph.sph.context`: :class:`StepContext`, what a step knows after its search.
* :mod:`~torchsph.sph.density`: density summation with Akinci boundaries.
* :mod:`~torchsph.sph.forces`: gravity and viscosity.
* :mod:`~torchsph.sph.pcisph`: the PCISPH pressure solve.
* :mod:`~torchsph.sph.boundary`: Akinci boundary particles and their volumes.
* :mod:`~torchsph.sph.shifting`: Fickian particle shifting (periodic boxes).
* :mod:`~torchsph.sph.integrate`: symplectic Euler.
* :mod:`~torchsph.sph.pairsum`: the pair-sum seam (fused custom ops or the torch reference);
  :mod:`~torchsph.sph.pair_check`: the fused sums' self-check against the reference, which
  importing this package registers (:func:`torchsph.ops.backends.register_check`).
"""

from . import pair_check  # noqa: F401  (registers the self-check of the fused pair sums)
