"""Mesh obstacles: even surface sampling, loading errors, placement, and no penetration."""

import numpy as np
import pytest
import torch
import trimesh
from scipy.spatial import cKDTree

from torchsph.scene.builtin import pour
from torchsph.scene.obstacles import (
    default_obstacle,
    obstacle_boundary,
    rotation_matrix,
    sample_mesh_surface,
    transform_mesh,
)


@pytest.mark.parametrize(
    "mesh",
    [
        trimesh.creation.icosphere(subdivisions=3, radius=0.1),
        trimesh.creation.box((0.2, 0.1, 0.06)),
        default_obstacle(0.1),
    ],  # fmt: skip
    ids=["sphere", "box", "blob"],
)
def test_surface_sampling_is_even_with_no_gap_larger_than_the_spacing(mesh):
    spacing = 0.02
    points = sample_mesh_surface(mesh, spacing)
    assert points.dtype == np.float64 and points.shape[1] == 3
    probes, _ = trimesh.sample.sample_surface(mesh, 20_000, seed=3)
    gap, _ = cKDTree(points).query(probes)
    assert gap.max() <= spacing  # every surface point has a sample within one spacing
    nearest, _ = cKDTree(points).query(points, k=2)
    assert nearest[:, 1].min() >= 0.8 * spacing * (1 - 1e-6)  # no clumps
    assert 0.7 < len(points) * spacing**2 / mesh.area < 1.4
    lo, hi = mesh.bounds
    assert np.all(points >= lo - 1e-12) and np.all(points <= hi + 1e-12)


def test_open_meshes_are_sampled_as_thin_walls():
    plane = trimesh.Trimesh(vertices=[[0, 0, 0], [0.2, 0, 0], [0.2, 0.2, 0], [0, 0.2, 0]], faces=[[0, 1, 2], [0, 2, 3]])
    assert not plane.is_watertight
    bp = obstacle_boundary(plane, 0.02, 0.04, 1000.0)
    assert bp.positions.shape[0] > 50 and torch.all(bp.positions[:, 2] == 0)
    assert torch.all(torch.isfinite(bp.mass)) and torch.all(bp.mass > 0)


def test_mesh_files_load_and_bad_files_name_the_path(tmp_path):
    path = tmp_path / "sphere.stl"
    trimesh.creation.icosphere(subdivisions=2, radius=0.05).export(path)
    bp = obstacle_boundary(path, 0.02, 0.04, 1000.0, translation=(1.0, 2.0, 3.0), scale=2.0)
    r = (bp.positions - torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64)).norm(dim=1)
    assert torch.allclose(r, torch.full_like(r, 0.1), atol=0.002)  # radius 0.05 scaled by 2
    with pytest.raises(ValueError, match="missing.obj does not exist"):
        obstacle_boundary(tmp_path / "missing.obj", 0.02, 0.04, 1000.0)
    (tmp_path / "junk.stl").write_bytes(b"\x00garbage" * 3)
    with pytest.raises(ValueError, match="junk.stl"):
        obstacle_boundary(tmp_path / "junk.stl", 0.02, 0.04, 1000.0)


def test_rotation_and_transform():
    r = rotation_matrix((0.0, 0.0, 90.0))
    np.testing.assert_allclose(r @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], atol=1e-12)
    box = transform_mesh(trimesh.creation.box((0.2, 0.1, 0.1)), translation=(1, 0, 0), rotation=(0, 0, 90))
    np.testing.assert_allclose(box.extents, [0.1, 0.2, 0.1], atol=1e-12)
    np.testing.assert_allclose(box.centroid, [1, 0, 0], atol=1e-12)
    with pytest.raises(ValueError, match="scale must be > 0"):
        transform_mesh(box, scale=0)
    with pytest.raises(ValueError, match="rotation must be"):
        rotation_matrix((1.0, 2.0))


def test_fluid_poured_onto_a_sphere_never_penetrates_it():
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=1.0)
    scene = pour(dim=3, particles=(6, 6, 6), spacing=0.02, tank=(0.3, 0.45, 0.3), obstacle=sphere, obstacle_size=0.16)
    centre = torch.tensor([0.15, 0.1, 0.15])
    radius = 0.08
    sim = scene.simulator()
    closest = []

    def check(step, state, stacked):
        d = (state.positions[state.active] - centre).norm(dim=1)
        closest.append(float(d.min()))

    state = sim.run(scene.state, 80, check_every=5, callback=check)
    assert min(closest) > radius, f"a particle centre got {radius - min(closest):.4f} m inside the sphere"
    assert closest[-1] < radius + 0.03  # the fluid did land on the sphere
    assert float(state.positions[:, 1].min()) > scene.domain[0][1]  # and none left through the floor
