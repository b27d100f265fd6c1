"""Surface meshes: marching cubes on the particle colour field."""

import numpy as np
import pytest
import trimesh

from torchsph.io.surface import surface_mesh, write_surface


def _ball(radius, spacing, centre=(1.0, 2.0, 3.0)):
    ax = np.arange(-radius, radius + 1e-9, spacing)
    g = np.stack(np.meshgrid(ax, ax, ax, indexing="ij"), -1).reshape(-1, 3)
    return g[np.linalg.norm(g, axis=1) <= radius] + np.asarray(centre)


def test_a_sphere_of_particles_gives_a_closed_mesh_of_its_volume(tmp_path):
    spacing = 0.02
    x = _ball(0.16, spacing)
    mesh = surface_mesh(x, spacing, resolution=64)
    assert mesh.is_watertight and mesh.is_winding_consistent
    assert mesh.volume > 0  # outward normals
    assert mesh.volume == pytest.approx(len(x) * spacing**3, rel=0.04)
    np.testing.assert_allclose(mesh.centroid, [1.0, 2.0, 3.0], atol=0.2 * spacing)
    r = np.linalg.norm(mesh.vertices - [1.0, 2.0, 3.0], axis=1)
    assert r.std() < 0.1 * spacing  # round
    path = write_surface(tmp_path / "s.ply", x, spacing, resolution=32)
    assert trimesh.load(path).is_watertight
    # on a fixed box (e.g. the scene domain) that cuts the fluid, the mesh is still closed (capped at the box)
    boxed = surface_mesh(x, spacing, resolution=48, bounds=((0.9, 1.9, 2.9), (1.3, 2.3, 3.3)))
    assert boxed.is_watertight and 0.5 * mesh.volume < boxed.volume < mesh.volume
    assert np.all(boxed.bounds[0] >= np.array([0.9, 1.9, 2.9]) - 0.4 / 47)  # caps within a cell of the box


def test_surface_arguments_are_checked():
    assert surface_mesh(np.zeros((0, 3)), 0.02) is None
    with pytest.raises(ValueError, match="positions must have shape"):
        surface_mesh(np.zeros((5, 2)), 0.02)
    with pytest.raises(ValueError, match="resolution must be >= 8"):
        surface_mesh(np.zeros((5, 3)), 0.02, resolution=4)
