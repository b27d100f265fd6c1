"""Structural errors of SPlisHSPlasH JSON scenes, broken mesh files and obstacles name the key or
the file; nothing bad is silently accepted."""

import copy
import json
import warnings

import numpy as np
import pytest
import trimesh

from torchsph.data.spec import parse_spec
from torchsph.scene.file import SceneSpec, load_scene_file
from torchsph.scene.obstacles import inside_mesh, load_mesh

BASE = {
    "Configuration": {"particleRadius": 0.01, "timeStepSize": 0.002, "stopAt": 0.1},
    "Materials": [{"id": "Fluid", "density0": 1000, "viscosity": 0.01}],
    "FluidBlocks": [{"start": [0.0, 0.0, 0.0], "end": [0.1, 0.1, 0.1], "translation": [0.05, 0.0, 0.05]}],
    "RigidBodies": [{"geometryFile": "../models/UnitBox.obj", "translation": [0.2, 0.2, 0.2],
                     "scale": [0.4, 0.4, 0.4], "isWall": True}],
}  # fmt: skip


def _edit(path, change):
    data = copy.deepcopy(BASE)
    change(data)
    path.write_text(json.dumps(data))
    return path


@pytest.mark.parametrize(
    "change, message",
    [
        (lambda d: d.__setitem__("Configuration", [1, 2]), "Configuration must be an object"),
        (lambda d: d["FluidBlocks"][0].pop("start"), r"FluidBlocks\[0\].start is required"),
        (lambda d: d["FluidBlocks"][0].__setitem__("end", [0.1, 0.1]), r"FluidBlocks\[0\].end must be a list of 3"),
        (lambda d: d["FluidBlocks"].__setitem__(0, 7), r"FluidBlocks\[0\] must be an object"),
        (lambda d: d.__setitem__("FluidBlocks", {"start": 1}), "FluidBlocks must be a list of objects"),
        (lambda d: d["Configuration"].__setitem__("gravitation", [0, -9.81]), "Configuration.gravitation must be"),
        (lambda d: d["Configuration"].__setitem__("timeStepSize", "0.002"), "timeStepSize must be a finite number"),
        (lambda d: d["RigidBodies"][0].__setitem__("geometryFile", "Sphere.obj"), "only a UnitBox.obj wall"),
        (lambda d: d["RigidBodies"].append(dict(d["RigidBodies"][0])), r"RigidBodies\[1\] is a second isWall"),
        (lambda d: d["RigidBodies"].append({"isWall": False}), r"RigidBodies\[1\].geometryFile is required"),
        (lambda d: d["Materials"].append({"id": "Oil", "density0": 800}), r"Materials\[1\] differs .* density0"),
        (lambda d: d["RigidBodies"][0].__setitem__("rotationAngle", "x"), "rotationAngle must be a finite number"),
    ],
)
def test_splishsplash_structure_errors_name_the_key(tmp_path, change, message):
    path = _edit(tmp_path / "scene.json", change)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with pytest.raises(ValueError, match=message) as info:
            load_scene_file(path)
    assert str(path) in str(info.value)


def test_unsupported_method_and_no_end_are_stated_clearly(tmp_path):
    def change(d):
        d["Configuration"].update(simulationMethod=4, stopAt=-1)

    path = _edit(tmp_path / "scene.json", change)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        spec = load_scene_file(path)
    text = " ".join(str(w.message) for w in caught)
    assert "DFSPH is not supported: torchsph runs PCISPH" in text
    assert "stopAt = -1 means 'no end'" in text and spec.duration == 1.0


def test_a_second_material_with_the_same_values_is_fine(tmp_path):
    path = _edit(tmp_path / "scene.json", lambda d: d["Materials"].append(dict(d["Materials"][0], id="Copy")))
    assert load_scene_file(path).config.viscosity == 0.01


def test_non_utf8_scene_files_name_the_file(tmp_path):
    for name in ("scene.json", "scene.toml"):
        (tmp_path / name).write_bytes(b"\xff\xfe\x00 not text")
        with pytest.raises(ValueError, match=f"{name} is not UTF-8 text"):
            load_scene_file(tmp_path / name)


def test_broken_mesh_files_are_clear_errors(tmp_path):
    (tmp_path / "nan.obj").write_text("v 0 0 0\nv 1 0 0\nv nan 1 0\nf 1 2 3\n")
    (tmp_path / "noise.stl").write_bytes(np.random.default_rng(0).bytes(3000))
    (tmp_path / "latin.obj").write_bytes(b"v 0 0 0 \xe9\n")
    with pytest.raises(ValueError, match="nan.obj has 1 vertices that are not finite"):
        load_mesh(tmp_path / "nan.obj")
    with pytest.raises(ValueError, match="noise.stl is not an STL file"):
        load_mesh(tmp_path / "noise.stl")
    with pytest.raises(ValueError, match="latin.obj is not a text .obj file"):
        load_mesh(tmp_path / "latin.obj")
    trimesh.creation.box().export(tmp_path / "box.stl")  # a real binary STL still loads
    assert len(load_mesh(tmp_path / "box.stl").faces) == 12


def _scene(obstacle, dim=3):
    block = {"lo": [0.0] * dim, "hi": [0.4] * (dim - 1) + [0.2]}
    return {"dim": dim, "domain": {"size": [0.4] * dim}, "solver": {"spacing": 0.02}, "fluid_blocks": [block],
            "obstacles": [obstacle]}  # fmt: skip


def test_fluid_inside_an_obstacle_is_removed_not_only_near_its_surface():
    spec = SceneSpec.from_dict(_scene({"mesh": "sphere", "scale": 0.08, "translation": [0.2, 0.2, 0.1]}))
    x = spec.build(dtype=__import__("torch").float64).state.positions.numpy()
    assert not (np.linalg.norm(x - [0.2, 0.2, 0.1], axis=1) < 0.08).any()
    spec2 = SceneSpec.from_dict(_scene({"mesh": "circle", "scale": 0.08, "translation": [0.2, 0.1]}, dim=2))
    x2 = spec2.build().state.positions.numpy()
    assert not (np.linalg.norm(x2 - [0.2, 0.1], axis=1) < 0.08).any()


def test_inside_mesh_matches_a_sphere():
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=1.0)
    p = np.random.default_rng(1).uniform(-1.2, 1.2, (4000, 3))
    r = np.linalg.norm(p, axis=1)
    inside = inside_mesh(sphere, p, 0.05)
    assert inside[r < 0.9].all() and not inside[r > 1.1].any()


def test_an_obstacle_outside_the_tank_is_refused():
    spec = SceneSpec.from_dict(_scene({"mesh": "sphere", "scale": 0.05, "translation": [2.0, 2.0, 2.0]}))
    with pytest.raises(ValueError, match=r"obstacles\[0\] \(sphere, .*\) lies outside the domain"):
        spec.build()


def test_a_typo_in_small_is_found_without_small():
    from tests.data.test_data_generate import TINY
    from torchsph.scene.file import tomllib

    raw = tomllib.loads(TINY)
    raw["small"]["splitz"] = {"train": 1}
    with pytest.raises(ValueError, match="unknown key small.splitz"):
        parse_spec(raw)
