"""SPlisHSPlasH JSON scenes: the subset torchsph reads, mapped onto a :class:`~torchsph.scene.spec.SceneSpec`.

Fields outside :data:`SPLISHSPLASH_KEYS` are listed in one ``UserWarning``.
"""

from __future__ import annotations

import json
import math
import warnings
from pathlib import Path

import numpy as np

from ..errors import check_positive
from .spec import SceneSpec

#: Keys read from each SPlisHSPlasH section; all others are reported as ignored.
SPLISHSPLASH_KEYS = {
    "Configuration": {"particleRadius", "timeStepSize", "gravitation", "simulationMethod", "stopAt"},
    "Materials": {"id", "density0", "viscosity"},
    "FluidBlocks": {"start", "end", "translation", "scale", "initialVelocity", "id", "denseMode"},
    "RigidBodies": {"geometryFile", "translation", "scale", "rotationAxis", "rotationAngle", "isWall", "isDynamic"},
    "Emitters": {
        "width",
        "height",
        "translation",
        "rotationAxis",
        "rotationAngle",
        "velocity",
        "type",
        "emitStartTime",
        "emitEndTime",
        "id",
    },  # fmt: skip
}
_PCISPH = 1  # SPlisHSPlasH's simulationMethod id of PCISPH


def _rotation(entry) -> np.ndarray:
    from .obstacles import axis_angle_matrix

    if "rotationAxis" in entry and float(entry.get("rotationAngle", 0.0)) != 0.0:
        return axis_angle_matrix(entry["rotationAxis"], float(entry["rotationAngle"]))
    return np.eye(3)


def read_splishsplash_json(path) -> SceneSpec:
    """A :class:`SceneSpec` from a SPlisHSPlasH JSON scene (see :func:`splishsplash_tables`)."""
    path = Path(path)
    try:
        return SceneSpec.from_dict(splishsplash_tables(path), base_dir=path.parent)
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None


def splishsplash_tables(path) -> dict:
    """A SPlisHSPlasH JSON scene (subset, see :data:`SPLISHSPLASH_KEYS`) as the tables of a
    torchsph scene file (:meth:`SceneSpec.from_dict` reads them).

    Mapping: ``particleRadius`` r gives the spacing 2r; the first wall rigid body's box
    (``translation`` +- ``scale`` / 2; SPlisHSPlasH's UnitBox) is the domain; other rigid
    bodies become mesh obstacles (``isDynamic`` ones are kept static); emitters emit along
    their rotated x axis with ``width`` particles across (``radius = width * r``). The
    solver is always PCISPH. Everything else is listed in one ``UserWarning``.
    """
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"scene file {path} is not valid JSON: {exc}") from None
    ignored = [f"{k} (section)" for k in data if k not in SPLISHSPLASH_KEYS]
    for section, keys in SPLISHSPLASH_KEYS.items():
        items = data.get(section, {} if section == "Configuration" else [])
        for i, item in enumerate([items] if isinstance(items, dict) else items):
            where = section if section == "Configuration" else f"{section}[{i}]"
            ignored += [f"{where}.{k}" for k in item if k not in keys]
    conf = data.get("Configuration", {})
    if "particleRadius" not in conf:
        raise ValueError(f"{path}: Configuration.particleRadius is required")
    radius = check_positive("Configuration.particleRadius", conf["particleRadius"])
    spacing = 2 * radius
    method = conf.get("simulationMethod", _PCISPH)
    if method != _PCISPH:
        ignored.append(f"Configuration.simulationMethod={method} (torchsph always uses PCISPH)")
    materials = data.get("Materials", [])
    mat = materials[0] if materials else {}
    walls = [rb for rb in data.get("RigidBodies", []) if rb.get("isWall", False)]
    if not walls:
        raise ValueError(f"{path}: needs a RigidBodies entry with isWall = true (the tank)")
    wall = walls[0]
    if len(walls) > 1:
        ignored.append(f"RigidBodies: {len(walls) - 1} further isWall bodies (only the first is the tank)")
    centre = np.asarray(wall.get("translation", [0, 0, 0]), dtype=np.float64)
    size = np.abs(_rotation(wall) @ np.asarray(wall.get("scale", [1, 1, 1]), dtype=np.float64))
    spec = {
        "name": path.stem,
        "dim": 3,
        "domain": {"lo": list(centre - size / 2), "size": list(size)},
        "material": {k2: mat[k1] for k1, k2 in (("density0", "rest_density"), ("viscosity", "viscosity")) if k1 in mat},
        "solver": {"spacing": spacing, "dt": conf.get("timeStepSize", 0.002)},
        "fluid_blocks": [],
        "obstacles": [],
        "emitters": [],
    }
    if "gravitation" in conf:
        spec["solver"]["gravity"] = conf["gravitation"]
    if "stopAt" in conf and float(conf["stopAt"]) > 0:
        spec["duration"] = conf["stopAt"]
    for b in data.get("FluidBlocks", []):
        t = np.asarray(b.get("translation", [0, 0, 0]), dtype=np.float64)
        s = np.asarray(b.get("scale", [1, 1, 1]), dtype=np.float64)
        lo, hi = np.asarray(b["start"]) * s + t, np.asarray(b["end"]) * s + t
        block = {"lo": list(np.minimum(lo, hi)), "hi": list(np.maximum(lo, hi))}
        if "initialVelocity" in b:
            block["velocity"] = b["initialVelocity"]
        spec["fluid_blocks"].append(block)
    for rb in data.get("RigidBodies", []):
        if rb is wall:
            continue
        if "geometryFile" not in rb:
            raise ValueError(f"{path}: RigidBodies entry without geometryFile")
        if rb.get("isDynamic", False):
            ignored.append(f"RigidBodies[{rb['geometryFile']}].isDynamic (kept static)")
        rot = _rotation(rb)
        euler = _matrix_to_euler(rot)
        spec["obstacles"].append({"mesh": rb["geometryFile"], "translation": rb.get("translation", [0, 0, 0]),
                                  "scale": rb.get("scale", [1, 1, 1]), "rotation": euler})  # fmt: skip
    for e in data.get("Emitters", []):
        rot = _rotation(e)
        spec["emitters"].append({
            "position": e.get("translation", [0, 0, 0]), "direction": list(rot @ np.array([1.0, 0.0, 0.0])),
            "speed": e.get("velocity", 1.0), "radius": 0.5 * float(e.get("width", 1)) * spacing,
            "start_time": e.get("emitStartTime", 0.0),
            **({"end_time": e["emitEndTime"]} if "emitEndTime" in e and float(e["emitEndTime"]) < 1e30 else {}),
        })  # fmt: skip
    if ignored:
        warnings.warn(f"{path}: fields outside torchsph's SPlisHSPlasH subset were ignored: {', '.join(ignored)}",
                      stacklevel=2)  # fmt: skip
    return spec


def _matrix_to_euler(r: np.ndarray) -> list[float]:
    """Euler angles (degrees, ``R = Rz Ry Rx``) of a rotation matrix (inverse of :func:`obstacles.rotation_matrix`)."""
    ry = math.asin(-max(-1.0, min(1.0, r[2, 0])))
    if abs(math.cos(ry)) > 1e-9:
        rx, rz = math.atan2(r[2, 1], r[2, 2]), math.atan2(r[1, 0], r[0, 0])
    else:  # gimbal lock: put everything in rx
        rx, rz = math.atan2(-r[1, 2], r[1, 1]), 0.0
    return [math.degrees(rx), math.degrees(ry), math.degrees(rz)]
