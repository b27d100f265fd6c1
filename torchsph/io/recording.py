"""Per-frame outputs of a run: npz / PLY frames, PNG renders, TensorBoard, animation.

:class:`FrameRecorder` is what ``torchsph simulate`` calls once per frame; it can be used
from Python the same way (``recorder.frame(step, state, stacked)`` as a
:meth:`Simulator.run` callback body). Layout under ``out``::

    frames/frame_<step>.npz     positions, velocities, active (numpy)
    frames/frame_<step>.ply     binary PLY point cloud (torchsph.io.frames)
    renders/frame_<step>.png    front view coloured by vorticity magnitude
    renders/animation.gif       the renders as a looping animation (written by finish())
    surfaces/surface_<step>.ply fluid surface mesh (3D, torchsph.io.surface; when surface_every > 0)
    tensorboard/                event files (torchsph.io.monitor)
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import torch

from ..scene.spec import FRAME_FORMATS
from .atomic import check_inside, output_root, safe_mkdir, write_npz
from .frames import frame_fields, write_state_ply
from .render import render_particles, save_png, write_gif


@dataclasses.dataclass
class RecorderOptions:
    """What :class:`FrameRecorder` writes.

    Attributes:
        formats: frame file formats, a subset of :data:`FRAME_FORMATS`.
        render_every: frames between PNG renders (0: none).
        render_width: render width in pixels.
        render_vmax: colour-map maximum; ``None``: the running maximum of the frames' 99th percentiles.
        tensorboard: TensorBoard folder, or ``None`` for none.
        mesh_every: frames between TensorBoard point clouds.
        gif_fps: frames per second of the animation.
        surface_every: frames between surface meshes (0: none; 3D only).
        surface_resolution: marching-cubes grid nodes along the fluid's longest axis.
    """

    formats: tuple[str, ...] = FRAME_FORMATS
    render_every: int = 1
    render_width: int = 640
    render_vmax: float | None = None
    tensorboard: str | Path | None = None
    mesh_every: int = 5
    gif_fps: float = 10.0
    surface_every: int = 0
    surface_resolution: int = 128

    def __post_init__(self):
        bad = [f for f in self.formats if f not in FRAME_FORMATS]
        if bad:
            raise ValueError(f"formats must be among {FRAME_FORMATS}, got {bad}")
        for name in ("render_every", "render_width", "mesh_every", "surface_every"):
            if int(getattr(self, name)) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)!r}")


class FrameRecorder:
    """Writes the outputs of one run (see the module docstring).

    Args:
        out: output folder.
        scene: the :class:`~torchsph.scene.builtin.Scene` (domain, spacing, settings).
        sim: its :class:`~torchsph.Simulator` (for frame densities).
        options: :class:`RecorderOptions`.
        resume_step: first step of a resumed run (TensorBoard hides later stale events).
    """

    def __init__(self, out, scene, sim, options: RecorderOptions | None = None, resume_step: int | None = None):
        self.out = Path(out)
        self.scene, self.sim = scene, sim
        self.options = options or RecorderOptions()
        self.frames_dir = self.out / "frames"
        self.renders_dir = self.out / "renders"
        self.surfaces_dir = self.out / "surfaces"
        safe_mkdir(self.frames_dir, self.out)
        if self.options.surface_every and scene.config.dim == 3:
            safe_mkdir(self.surfaces_dir, self.out)
        if self.options.render_every:
            safe_mkdir(self.renders_dir, self.out)
        self.monitor = None
        if self.options.tensorboard is not None:
            from .monitor import TensorBoardMonitor

            check_inside(self.options.tensorboard, self.out)  # event files are appended, not replaced: no link out

            self.monitor = TensorBoardMonitor(
                self.options.tensorboard, mesh_every=self.options.mesh_every, purge_step=resume_step
            )
        self.frame_count = 0
        self.vmax = 0.0
        self.solids = self._obstacle_points()

    def _obstacle_points(self):
        """Boundary particles strictly inside the domain (obstacles, not the box walls), ``(M, dim)`` numpy."""
        b = self.scene.boundary
        if b is None or b.num_particles == 0:
            return None
        x = b.positions.detach().cpu().double()
        lo, hi = (torch.as_tensor(v, dtype=torch.float64) for v in self.scene.domain)
        margin = 1e-6 + 1e-3 * self.scene.config.spacing
        inside = ((x > lo + margin) & (x < hi - margin)).all(1)
        return x[inside].numpy() if bool(inside.any()) else None

    def settings(self, settings: dict, metrics: list[str]) -> None:
        """Log the run's settings once (TensorBoard text and hparams)."""
        if self.monitor is not None:
            self.monitor.settings(settings, {m: 0.0 for m in metrics})

    def frame(self, step: int, state, stacked: dict[str, torch.Tensor], step_time_s: float = 0.0) -> dict:
        """Write one frame; returns ``{kind: path}`` of the files written (each atomically, never through a
        symbolic link out of ``out``: :mod:`torchsph.io.atomic`)."""
        with output_root(self.out):
            return self._frame(step, state, stacked, step_time_s)

    def _frame(self, step: int, state, stacked: dict[str, torch.Tensor], step_time_s: float) -> dict:
        opts, written = self.options, {}
        name = f"frame_{step:06d}"
        density, vorticity, source = frame_fields(self.sim, state)
        if "npz" in opts.formats:
            path = self.frames_dir / f"{name}.npz"
            write_npz(
                path,
                {
                    "positions": state.positions.detach().cpu().numpy(),
                    "velocities": state.velocities.detach().cpu().numpy(),
                    "active": state.active.cpu().numpy(),
                },
            )
            written["npz"] = path
        if "ply" in opts.formats:
            comment = (
                f"torchsph scene {self.scene.name} step {step} time {step * self.scene.config.dt:.6g} s\n"
                f"vorticity {source}"
            )
            written["ply"] = write_state_ply(self.frames_dir / f"{name}.ply", state, density, vorticity, comment)
        if opts.surface_every and state.dim == 3 and self.frame_count % opts.surface_every == 0:
            from .surface import write_surface

            path = write_surface(
                self.surfaces_dir / f"surface_{step:06d}.ply",
                state.positions[state.active],
                self.scene.config.spacing,
                resolution=opts.surface_resolution,
                bounds=self.scene.domain,
            )
            if path is not None:
                written["surface"] = path
        image = None
        render_now = opts.render_every and self.frame_count % opts.render_every == 0
        if render_now or self.monitor is not None:
            values = vorticity[state.active].norm(dim=1).cpu().numpy()
            label = f"|vorticity| 1/s ({source.replace('_', ' ')})"
            # running maximum of the 99th percentile: isolated splash particles (few neighbours,
            # noisy curl) do not wash out the colours of the bulk
            self.vmax = max(self.vmax, float(np.percentile(values, 99)) if values.size else 0.0)
            vmax = opts.render_vmax if opts.render_vmax is not None else max(self.vmax, 1e-6)
            if render_now:
                image = render_particles(
                    state.positions[state.active].detach().cpu().numpy(),
                    values,
                    *self.scene.domain,
                    width=opts.render_width,
                    spacing=self.scene.config.spacing,
                    vmax=vmax,
                    title=f"{self.scene.name}  t = {step * self.scene.config.dt:.3f} s  colour: {label} "
                    f"(red = {vmax:.3g})",
                    solids=self.solids,
                )
                written["png"] = save_png(self.renders_dir / f"{name}.png", image)
            if self.monitor is not None:
                self.monitor.frame(step, state, stacked, step_time_s, values / vmax, image)
        self.frame_count += 1
        return written

    def finish(self, metrics: dict | None = None, step: int = 0) -> Path | None:
        """Close TensorBoard and write ``renders/animation.gif``; returns the animation path."""
        if self.monitor is not None:
            self.monitor.close(metrics, step)
        if not self.options.render_every:
            return None
        pngs = sorted(self.renders_dir.glob("frame_*.png"))
        with output_root(self.out):
            return write_gif(pngs, self.renders_dir / "animation.gif", fps=self.options.gif_fps)
