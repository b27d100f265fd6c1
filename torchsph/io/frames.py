"""Particle frames people open in other tools: binary PLY point clouds.

A frame is one binary little-endian PLY file with a single ``vertex`` element and, per
active particle, the properties

==========  =======  ==========================================================
name        type     meaning
==========  =======  ==========================================================
x, y, z     float    position in m (``z = 0`` in 2D)
vx, vy, vz  float    velocity in m/s (``vz = 0`` in 2D)
density     float    SPH density in kg/m^3 (kg/m^2 in 2D)
wx, wy, wz  float    vorticity in 1/s (2D: the scalar in ``wz``), see :func:`frame_fields`
type        int      :class:`torchsph.state.ParticleType` id
id          int      index of the particle in the state (stable over a run)
==========  =======  ==========================================================

ParaView, Blender (>= 4.0 PLY importer keeps custom attributes), Houdini and trimesh read
these files; ``x y z`` are the vertex positions and the others are point attributes.
A ``comment vorticity multilevel|sph_curl`` header line says which vorticity was written.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from ..state import ParticleState
from .atomic import atomic_path

#: ``(name, numpy little-endian dtype, PLY type name)`` of every vertex property, in order.
PLY_PROPERTIES: tuple[tuple[str, str, str], ...] = (
    ("x", "<f4", "float"),
    ("y", "<f4", "float"),
    ("z", "<f4", "float"),
    ("vx", "<f4", "float"),
    ("vy", "<f4", "float"),
    ("vz", "<f4", "float"),
    ("density", "<f4", "float"),
    ("wx", "<f4", "float"),
    ("wy", "<f4", "float"),
    ("wz", "<f4", "float"),
    ("type", "<i4", "int"),
    ("id", "<i4", "int"),
)


def _host(t, n: int, cols: int | None, name: str) -> np.ndarray:
    """``t`` as a float64 numpy array of shape ``(n,)`` or ``(n, cols)``; zeros for ``None``."""
    shape = (n,) if cols is None else (n, cols)
    if t is None:
        return np.zeros(shape)
    a = t.detach().cpu().numpy() if isinstance(t, torch.Tensor) else np.asarray(t)
    if a.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {a.shape}")
    return a.astype(np.float64)


def to_3d(a: np.ndarray) -> np.ndarray:
    """Pad ``(N, 2)`` to ``(N, 3)`` with a zero third column; ``(N, 3)`` is returned as is."""
    if a.shape[1] == 3:
        return a
    return np.concatenate([a, np.zeros((a.shape[0], 3 - a.shape[1]), dtype=a.dtype)], axis=1)


def vorticity_3d(vorticity, n: int) -> np.ndarray:
    """Vorticity as ``(n, 3)``: accepts ``(n, 3)``, ``(n, 1)`` / ``(n,)`` (2D scalar, put in z) or ``None`` (zeros)."""
    if vorticity is None:
        return np.zeros((n, 3))
    a = vorticity.detach().cpu().numpy() if isinstance(vorticity, torch.Tensor) else np.asarray(vorticity)
    a = a.astype(np.float64)
    if a.shape in ((n,), (n, 1)):
        out = np.zeros((n, 3))
        out[:, 2] = a.reshape(n)
        return out
    if a.shape != (n, 3):
        raise ValueError(f"vorticity must have shape ({n}, 3), ({n}, 1) or ({n},), got {a.shape}")
    return a


def ply_vertex_array(
    positions,
    velocities=None,
    density=None,
    vorticity=None,
    particle_type=None,
    active=None,
) -> np.ndarray:
    """Structured numpy array (dtype of :data:`PLY_PROPERTIES`) of the active particles.

    Args:
        positions: ``(N, dim)`` in m, ``dim`` 2 or 3.
        velocities: ``(N, dim)`` in m/s, or ``None`` (zeros).
        density: ``(N,)`` in kg/m^dim, or ``None`` (zeros).
        vorticity: ``(N, 3)`` (or ``(N,)`` in 2D) in 1/s, or ``None`` (zeros).
        particle_type: ``(N,)`` ints, or ``None`` (0, fluid).
        active: ``(N,)`` bool, or ``None`` (all); inactive particles are left out.
    """
    x = positions.detach().cpu().numpy() if isinstance(positions, torch.Tensor) else np.asarray(positions)
    if x.ndim != 2 or x.shape[1] not in (2, 3):
        raise ValueError(f"positions must have shape (N, 2) or (N, 3), got {x.shape}")
    n, dim = x.shape
    cols = {
        "x": to_3d(x.astype(np.float64)),
        "v": to_3d(_host(velocities, n, dim, "velocities")),
        "w": vorticity_3d(vorticity, n),
    }
    rho = _host(density, n, None, "density")
    ptype = _host(particle_type, n, None, "particle_type").astype(np.int64)
    keep = np.ones(n, dtype=bool) if active is None else _host(active, n, None, "active").astype(bool)
    data = np.empty(int(keep.sum()), dtype=[(name, dt) for name, dt, _ in PLY_PROPERTIES])
    for a, axis in enumerate("xyz"):
        data[axis] = cols["x"][keep, a]
        data["v" + axis] = cols["v"][keep, a]
        data["w" + axis] = cols["w"][keep, a]
    data["density"] = rho[keep]
    data["type"] = ptype[keep]
    data["id"] = np.nonzero(keep)[0]
    return data


def write_ply(path, vertices: np.ndarray, comment: str | None = None) -> Path:
    """Write a structured vertex array as binary little-endian PLY, atomically
    (:func:`~torchsph.io.atomic.atomic_path`: a reader never sees a half-written frame)."""
    path = Path(path)
    props = {name: ply for name, _, ply in PLY_PROPERTIES}
    header = ["ply", "format binary_little_endian 1.0"]
    if comment:
        header += [f"comment {line}" for line in str(comment).splitlines()]
    header.append(f"element vertex {len(vertices)}")
    header += [f"property {props.get(name, 'float')} {name}" for name in vertices.dtype.names]
    header.append("end_header")
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        f.write(("\n".join(header) + "\n").encode("ascii"))
        f.write(np.ascontiguousarray(vertices).tobytes())
    return path


def write_state_ply(path, state: ParticleState, density=None, vorticity=None, comment: str | None = None) -> Path:
    """Write the active particles of ``state`` as a PLY frame (see the module table).

    Args:
        density: ``(N,)`` densities in kg/m^dim (see :func:`frame_fields`), or ``None``.
        vorticity: ``(N, 3)`` per-particle vorticity in 1/s, or ``None`` (written as zeros).
    """
    data = ply_vertex_array(state.positions, state.velocities, density, vorticity, state.particle_type, state.active)
    return write_ply(path, data, comment=comment)


@torch.no_grad()
def frame_fields(sim, state: ParticleState) -> tuple[torch.Tensor, torch.Tensor, str]:
    """Per-particle fields of a frame: ``(density (N,), vorticity (N, 3), vorticity_source)``.

    ``density`` is the SPH density in kg/m^dim with ``sim``'s kernel and boundary (rest
    density for inactive particles). ``vorticity`` (1/s; 2D: ``(0, 0, w_z)``) is the
    multi-level vorticity (:func:`torchsph.vorticity.particle_vorticity`) when the state
    carries it (``vorticity_source = "multilevel"``), else the SPH curl of the velocity
    (:func:`torchsph.vorticity.sph_vorticity`, ``"sph_curl"``), so frames of runs without
    the method still show where the flow rotates.
    """
    from ..vorticity import particle_vorticity, sph_vorticity
    from ..vorticity.measure import vorticity_as_3d

    ctx = sim.step_context(state)
    if state.vorticity is not None:
        return ctx.density, particle_vorticity(state), "multilevel"
    return ctx.density, vorticity_as_3d(sph_vorticity(ctx)), "sph_curl"
