"""Method-independent vorticity measures: the SPH curl of the velocity and enstrophy.

These do not depend on the multi-level grids, so runs with and without the multi-level
confinement are compared with the same yardstick.
"""

from __future__ import annotations

import torch

from ..sph.context import StepContext
from ..sph.pairsum import gradient_moment_sum, gradient_outer_sum
from .confinement import cross_with_vorticity

#: A particle's gradient correction is used only where ``det(M)`` exceeds this; elsewhere
#: (a few neighbours on one side: splashes, free-surface tips) ``M`` is near singular and
#: the uncorrected estimate is kept. In the bulk ``det(M)`` is the lattice moment to the
#: power ``dim`` (0.66 in 2D, 0.46 in 3D), at a box corner about 1/8 of that in 3D.
MIN_CORRECTION_DETERMINANT = 0.01


def sph_velocity_gradient(ctx: StepContext, corrected: bool = False) -> torch.Tensor:
    """SPH velocity gradient ``J[i, a, c] = d v_c / d x_a`` at each particle, ``(N, dim, dim)`` in 1/s.

    The raw estimate is ``G_i = sum_j V_j grad_i W_ij (x) (v_j - v_i)`` (``V_j = m_j / rho_j``,
    fluid neighbours). For a linear field it reads ``M_i J`` with the moment
    ``M_i = sum_j V_j grad_i W_ij (x) (x_j - x_i)``, which is ``c I`` inside a lattice
    (``c`` = 0.81 in 2D at h = 2.5 spacings, 0.77 in 3D at h = 2:
    :func:`torchsph.sph.pcisph.lattice_gradient_moment`) and smaller at free surfaces.
    ``corrected=True`` returns ``M_i^{-1} G_i`` (the kernel-gradient correction of Bonet &
    Lok 1999), exact for linear fields wherever ``det(M_i)`` exceeds
    :data:`MIN_CORRECTION_DETERMINANT`, and ``G_i`` elsewhere; the default ``False`` returns
    ``G_i``. No host synchronisation (``torch.linalg.solve_ex`` without error checks).

    Why the plain estimate is the default: in a splashing flow most particles have
    truncated neighbourhoods (free surfaces, and walls, whose particles ``M`` does not
    count), where ``M^{-1}`` amplifies the velocity noise (docs/method_choices.md). Use the
    correction for smooth flows that fill their box (a periodic box, say), where it is exact.
    """
    st, pairs = ctx.state, ctx.fluid_pairs
    v = st.velocities
    volume = st.masses / ctx.density
    raw = gradient_outer_sum(pairs, volume, v)  # (N, dim, dim): [a, c]
    if not corrected:
        return raw
    moment = gradient_moment_sum(pairs, volume)  # (N, dim, dim): [a, b]
    eye = torch.eye(v.shape[1], dtype=v.dtype, device=v.device).expand_as(moment)
    ok = torch.linalg.det(moment) > MIN_CORRECTION_DETERMINANT
    safe = torch.where(ok[:, None, None], moment, eye)  # identity where M is near singular
    solved, _ = torch.linalg.solve_ex(safe, raw, check_errors=False)
    return torch.where(ok[:, None, None], solved, raw)


def sph_vorticity(ctx: StepContext, corrected: bool = False) -> torch.Tensor:
    """SPH curl of the velocity, in 1/s, from :func:`sph_velocity_gradient`.

    ``corrected=False`` (default): the plain SPH curl
    ``w_i = sum_j V_j grad_i W_ij x (v_j - v_i)``, which reads the lattice moment (0.81 in
    2D, 0.77 in 3D) times the true value inside the fluid; it serves to compare runs.
    ``True``: from the corrected gradient, so a rigid rotation reads exactly ``2 Omega``
    wherever the correction applies (tested; see :func:`sph_velocity_gradient` for why it
    is not the default).

    Returns ``(N, 3)`` in 3D, ``(N, 1)`` (the out-of-plane component) in 2D; zero for
    inactive particles.
    """
    j = sph_velocity_gradient(ctx, corrected)
    if j.shape[-1] == 2:
        w = (j[:, 0, 1] - j[:, 1, 0])[:, None]
    else:
        w = torch.stack([j[:, 1, 2] - j[:, 2, 1], j[:, 2, 0] - j[:, 0, 2], j[:, 0, 1] - j[:, 1, 0]], -1)
    return torch.where(ctx.state.active[:, None], w, torch.zeros_like(w))


def vorticity_as_3d(w: torch.Tensor) -> torch.Tensor:
    """``(N, 3)`` vorticity from ``(N, 3)`` or the 2D out-of-plane ``(N, 1)`` (put in z)."""
    if w.shape[1] == 1:
        return torch.cat([torch.zeros_like(w), torch.zeros_like(w), w], 1)
    return w


def enstrophy(ctx: StepContext, vorticity: torch.Tensor | None = None) -> torch.Tensor:
    """``(1/2) sum_i V_i |w_i|^2`` with ``V_i = m_i / rho_i``: 0-dim, m^3/s^2 (m^2/s^2 in 2D)."""
    w = sph_vorticity(ctx) if vorticity is None else vorticity
    volume = torch.where(ctx.state.active, ctx.state.masses / ctx.density, torch.zeros_like(ctx.density))
    return 0.5 * (volume * (w * w).sum(-1)).sum()


__all__ = ["cross_with_vorticity", "enstrophy", "sph_velocity_gradient", "sph_vorticity", "vorticity_as_3d"]
