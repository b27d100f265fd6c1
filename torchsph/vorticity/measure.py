"""Method-independent vorticity measures: the SPH curl of the velocity and enstrophy.

These do not depend on the multi-level grids, so runs with and without the multi-level
confinement are compared with the same yardstick.
"""

from __future__ import annotations

import torch

from ..context import StepContext
from .confinement import cross_with_vorticity


def sph_vorticity(ctx: StepContext) -> torch.Tensor:
    """SPH curl ``w_i = sum_j (m_j / rho_j) grad_i W_ij x (v_j - v_i)`` in 1/s.

    It is the curl of the gradient estimate ``grad f_i = sum_j V_j (f_j - f_i) grad_i W_ij``.
    For a linear field that estimate is exact in the continuum limit; on a particle lattice
    it reads the lattice gradient moment times the exact value (0.81 in 2D at h = 2.5
    spacings, 0.77 in 3D at h = 2: :func:`torchsph.pcisph.lattice_gradient_moment`). No
    correction is applied: the measure serves to compare runs.

    Returns ``(N, 3)`` in 3D, ``(N, 1)`` (the out-of-plane component) in 2D; zero for
    inactive particles.
    """
    st, pairs = ctx.state, ctx.fluid_pairs
    v = st.velocities
    volume = pairs.table.gather(st.masses / ctx.density)
    dv = pairs.table.gather(v) - v[:, None, :]
    g = pairs.grad_w
    if v.shape[1] == 2:
        cross = g[..., 0] * dv[..., 1] - g[..., 1] * dv[..., 0]
        w = (volume * cross).sum(1, keepdim=True)
    else:
        w = (volume[..., None] * torch.linalg.cross(g, dv, dim=-1)).sum(1)
    return torch.where(st.active[:, None], w, torch.zeros_like(w))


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


__all__ = ["cross_with_vorticity", "enstrophy", "sph_vorticity", "vorticity_as_3d"]
