"""A small synthetic dataset in the three folder layouts, for smoke tests and CI (no solver).

Each trajectory is a block of "fluid" particles on a lattice thrown with a random velocity
under gravity, reflecting specularly off the walls of the box (closed form per frame),
plus an optional row of static wall particles (kinematic). The motion is not a fluid's,
but it has what the training pipeline needs: smooth per-frame velocities, accelerations
from gravity and wall bounces, kinematic particles and varying particle counts.

:func:`write_synthetic` writes one of three layouts into a folder:

* ``"torchsph"``: ``<split>.npz`` (GNS ids: 5 fluid, 3 wall) and ``<split>.h5``
  (LagrangeBench ids: 0 fluid, 1 wall, padding -1 to ``num_particles_max``) and a
  ``metadata.json`` like :mod:`torchsph.data.generate` writes (``sequence_length`` = frames,
  a ``torchsph`` table);
* ``"gns"``: ``.npz`` files only and the GNS metadata convention ``sequence_length`` =
  frames - 1, no LagrangeBench keys;
* ``"lagrangebench"``: ``.h5`` files only.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ..data import formats
from ..data.stats import merge_all, metadata_stats, trajectory_stats

LAYOUTS = ("torchsph", "gns", "lagrangebench")


def _reflect(x: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """Fold free-flight coordinates into ``[lo, hi]`` (specular walls)."""
    length = hi - lo
    y = np.mod(x - lo, 2 * length)
    return lo + np.where(y > length, 2 * length - y, y)


def synthetic_trajectory(
    rng: np.random.Generator,
    frames: int,
    spacing: float = 0.05,
    frame_dt: float = 0.01,
    gravity: float = -9.81,
    walls: bool = True,
    box: float = 1.0,
) -> tuple[np.ndarray, np.ndarray]:
    """One trajectory: positions ``(frames, N, 2)`` float32 (m) and fluid mask ``(N,)`` (the rest walls)."""
    nx, ny = int(rng.integers(3, 6)), int(rng.integers(3, 6))
    corner = rng.uniform([0.2, 0.3], [0.5, 0.6])
    ij = np.stack(np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij"), -1).reshape(-1, 2)
    x0 = corner + ij * spacing
    v0 = rng.uniform([-1.0, -1.0], [1.0, 0.5])
    t = np.arange(frames)[:, None, None] * frame_dt
    free = x0[None] + v0 * t + 0.5 * np.array([0.0, gravity]) * t**2
    margin = 0.5 * spacing
    fluid = _reflect(free, margin, box - margin)
    if walls:
        wx = np.arange(margin, box, spacing)
        wall = np.stack([wx, np.full_like(wx, -margin)], -1)
        pos = np.concatenate([fluid, np.broadcast_to(wall, (frames,) + wall.shape)], axis=1)
        mask = np.r_[np.ones(fluid.shape[1], bool), np.zeros(wall.shape[0], bool)]
    else:
        pos, mask = fluid, np.ones(fluid.shape[1], bool)
    return pos.astype(np.float32), mask


def write_synthetic(
    folder: str | os.PathLike,
    layout: str = "torchsph",
    splits: dict[str, int] | None = None,
    frames: int = 12,
    seed: int = 0,
    walls: bool = True,
    spacing: float = 0.05,
    frame_dt: float = 0.01,
    radius: float | None = None,
) -> dict:
    """Write a synthetic dataset (module docstring); returns the metadata written."""
    if layout not in LAYOUTS:
        raise ValueError(f"layout must be one of {list(LAYOUTS)}, got {layout!r}")
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    splits = splits or {"train": 3, "valid": 1, "test": 1}
    rng = np.random.default_rng(seed)
    data = {s: [synthetic_trajectory(rng, frames, spacing, frame_dt, walls=walls) for _ in range(n)]
            for s, n in splits.items()}
    n_max = max(p.shape[1] for rows in data.values() for p, _ in rows)
    box = 1.0
    bounds = [[0.0, box], [-spacing, box]] if walls else [[0.0, box], [0.0, box]]
    for split, rows in data.items():
        files = formats.split_files(folder, split)
        if layout in ("torchsph", "gns"):
            formats.write_gns(files["gns"], [(p, np.where(m, 5, 3)) for p, m in rows])
        if layout in ("torchsph", "lagrangebench"):
            formats.write_lagrangebench(
                files["lagrangebench"],
                [formats.pad_trajectory(p, np.where(m, 0, 1), n_max, [0.0, 0.0]) for p, m in rows],
            )
    vel = merge_all(trajectory_stats(p, m)[0] for p, m in data["train"])
    acc = merge_all(trajectory_stats(p, m)[1] for p, m in data["train"])
    meta = formats.build_metadata(
        bounds=bounds, dim=2, dt=frame_dt, write_every=1,
        sequence_length=frames - 1 if layout == "gns" else frames,
        connectivity_radius=radius if radius is not None else 2.5 * spacing,
        stats=metadata_stats(vel, acc), num_particles_max=n_max, dx=spacing,
        extra={"synthetic": True} if layout == "torchsph" else None,
    )
    if layout == "gns":
        for key in ("periodic_boundary_conditions", "num_particles_max", "write_every", "dx"):
            meta.pop(key)
    formats.write_metadata(folder / "metadata.json", meta)
    return meta
