"""What a run's checkpoint remembers of its scene, so that a resume with other settings is refused.

:func:`run_settings` flattens a :class:`~torchsph.scene.builtin.Scene` into plain values:
every :class:`~torchsph.SPHConfig` field (``dt``, ``viscosity``, ``spacing``, ...; the
vorticity settings as ``vorticity.<field>``) except ``neighbor_backend`` (it changes how
the neighbours are found, not the scene), the domain box, the particle counts, a digest of
the boundary (walls and obstacles) and of the initial fluid positions, and the hooks
(emitters, sinks) with their parameters. :func:`settings_differences` lists the keys whose
values differ, old and new.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json

import numpy as np

#: SPHConfig fields left out of the comparison.
NOT_COMPARED = ("neighbor_backend",)


def _plain(value):
    """JSON-able values: dataclasses as dicts, tuples as lists, anything else as text."""
    return json.loads(json.dumps(value, default=lambda v: dataclasses.asdict(v) if dataclasses.is_dataclass(v)
                                 else str(v)))  # fmt: skip


def _flatten(prefix: str, value, out: dict) -> None:
    if isinstance(value, dict):
        for k, v in value.items():
            _flatten(f"{prefix}.{k}" if prefix else str(k), v, out)
    else:
        out[prefix] = value


def _digest(x, spacing: float) -> str:
    """sha256 of positions rounded to 1e-6 spacing (the same on every device and dtype)."""
    if x is None:
        return "none"
    a = np.rint(x.detach().cpu().double().numpy() / spacing * 1e6).astype(np.int64)
    return hashlib.sha256(a.tobytes()).hexdigest()[:16]


def _hook(h) -> dict:
    fields = {k: v for k, v in vars(h).items() if not k.startswith("_") and k != "slots"}
    fields = {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in fields.items()
              if isinstance(v, int | float | str | bool | list | tuple | np.ndarray)}  # fmt: skip
    return {"kind": type(h).__name__, **fields}


def run_settings(scene) -> dict:
    """The flat ``{key: plain value}`` settings of ``scene`` that a resume must keep (module docstring)."""
    config = {k: v for k, v in dataclasses.asdict(scene.config).items() if k not in NOT_COMPARED}
    out: dict = {}
    _flatten("", _plain(config), out)
    sp = scene.config.spacing
    out["scene"] = scene.name
    out["domain.lo"], out["domain.hi"] = _plain(list(scene.domain[0])), _plain(list(scene.domain[1]))
    out["particles"] = int(scene.state.num_particles)
    out["boundary_particles"] = 0 if scene.boundary is None else int(scene.boundary.num_particles)
    out["boundary_geometry"] = _digest(None if scene.boundary is None else scene.boundary.positions, sp)
    out["initial_fluid"] = _digest(scene.state.positions, sp)
    for i, h in enumerate(scene.hooks):
        _flatten(f"hooks[{i}]", _plain(_hook(h)), out)
    return out


def settings_differences(saved: dict, now: dict) -> list[str]:
    """``"key: old -> new"`` for every key whose value differs (or exists on one side only)."""
    missing = object()
    lines = []
    for key in sorted(set(saved) | set(now)):
        a, b = saved.get(key, missing), now.get(key, missing)
        if a != b:
            lines.append(f"{key}: {'(absent)' if a is missing else a!r} -> {'(absent)' if b is missing else b!r}")
    return lines
