"""Run monitoring: TensorBoard event files and a progress bar on stderr.

:class:`TensorBoardMonitor` logs, once per frame,

* ``diag/<name>`` for every numeric diagnostic the simulator stacked (its value at the
  frame's last step; ``diag/<name>/chunk_max`` and ``/chunk_mean`` over the steps since the
  previous frame; per-level diagnostics of shape ``(steps, levels)`` such as
  ``enstrophy`` or ``deformable_cells`` become ``diag/<name>/level_<i>``),
* ``run/active_particles``, ``run/step_time_s`` and ``run/steps_per_s``,
* every ``mesh_every`` frames a point cloud ``particles`` (``add_mesh``) coloured like the
  renders, and, when given, the rendered image ``render`` (``add_image``),
* once, the scene settings as text ``scene/settings`` and as hparams.
"""

from __future__ import annotations

import math
import sys

import numpy as np
import torch

from .render import colormap

#: Most points sent to TensorBoard per point cloud (a random but fixed subset beyond this).
MAX_MESH_POINTS = 50_000


def _hparam_value(v):
    if isinstance(v, bool | int | float | str):
        return v
    return str(v)


class TensorBoardMonitor:
    """Writes TensorBoard scalars, point clouds, images and settings for one run.

    Args:
        log_dir: folder of the event files.
        mesh_every: frames between point clouds (``0`` disables them).
        purge_step: on resume, the first step of the continued run: events at or after it
            from an interrupted run are hidden by TensorBoard.
    """

    def __init__(self, log_dir, mesh_every: int = 5, purge_step: int | None = None):
        from torch.utils.tensorboard import SummaryWriter

        self.writer = SummaryWriter(log_dir=str(log_dir), purge_step=purge_step)
        self.mesh_every = int(mesh_every)
        self.frames = 0

    def settings(self, settings: dict, metrics: dict | None = None) -> None:
        """Log ``settings`` (flat dict) as a markdown table and as hparams with ``metrics`` names."""
        from torch.utils.tensorboard.summary import hparams

        rows = "\n".join(f"| {k} | {v} |" for k, v in settings.items())
        self.writer.add_text("scene/settings", "| setting | value |\n|---|---|\n" + rows, 0)
        exp, ssi, sei = hparams({k: _hparam_value(v) for k, v in settings.items()}, dict(metrics or {}))
        fw = self.writer._get_file_writer()
        for summary in (exp, ssi, sei):
            fw.add_summary(summary)

    def frame(
        self,
        step: int,
        state,
        stacked: dict[str, torch.Tensor],
        step_time_s: float,
        colour_values: np.ndarray | None = None,
        image: np.ndarray | None = None,
    ) -> None:
        """Log one frame (see the module docstring). ``colour_values``: ``(N_active,)`` in 0..1 for the point cloud."""
        w = self.writer
        for name, value in stacked.items():
            if not isinstance(value, torch.Tensor):
                continue
            v = value.detach().to("cpu", torch.float64)
            if v.dim() == 1 and v.numel():
                w.add_scalar(f"diag/{name}", float(v[-1]), step)
                w.add_scalar(f"diag/{name}/chunk_max", float(v.max()), step)
                w.add_scalar(f"diag/{name}/chunk_mean", float(v.mean()), step)
            elif v.dim() == 2 and v.shape[0]:
                for level in range(v.shape[1]):
                    w.add_scalar(f"diag/{name}/level_{level}", float(v[-1, level]), step)
        w.add_scalar("run/active_particles", int(state.active.sum()), step)
        w.add_scalar("run/step_time_s", step_time_s, step)
        if step_time_s > 0:
            w.add_scalar("run/steps_per_s", 1.0 / step_time_s, step)
        if self.mesh_every and self.frames % self.mesh_every == 0:
            self.point_cloud(step, state, colour_values)
        if image is not None:
            w.add_image("render", image, step, dataformats="HWC")
        self.frames += 1

    def point_cloud(self, step: int, state, colour_values: np.ndarray | None) -> None:
        """``add_mesh('particles')`` of the active particles (2D padded with z = 0)."""
        x = state.positions.detach()[state.active].to("cpu", torch.float32)
        if x.shape[1] == 2:
            x = torch.cat([x, torch.zeros(len(x), 1)], 1)
        values = np.zeros(len(x)) if colour_values is None else np.asarray(colour_values)
        if len(x) > MAX_MESH_POINTS:
            keep = np.random.default_rng(0).choice(len(x), MAX_MESH_POINTS, replace=False)
            x, values = x[torch.as_tensor(keep)], values[keep]
        colours = torch.as_tensor(colormap(values, 0.0, 1.0))
        self.writer.add_mesh("particles", vertices=x[None], colors=colours[None], global_step=step)

    def close(self, metrics: dict | None = None, step: int = 0) -> None:
        """Log final ``metrics`` as ``final/<name>`` scalars (the hparams' metrics) and close."""
        for k, v in (metrics or {}).items():
            if isinstance(v, int | float) and math.isfinite(v):
                self.writer.add_scalar(k, v, step)
        self.writer.close()


class ProgressBar:
    """A progress bar over steps (tqdm) with steps/s, time remaining and a status text, on ``stream``.

    ``update(done, extra)`` moves it to ``done`` of ``total`` steps; it closes itself at the
    total. On a terminal it redraws in place; in logs it redraws at most every
    ``min_interval_s`` seconds.
    """

    FORMAT = "[{bar:28}] {n}/{total} steps  {rate_fmt}  ETA {remaining}  {desc}"

    def __init__(self, total: int, start: int = 0, stream=None, min_interval_s: float = 5.0):
        from tqdm import tqdm

        stream = sys.stderr if stream is None else stream
        tty = bool(getattr(stream, "isatty", lambda: False)())
        self.total = int(total)
        self._bar = tqdm(
            total=self.total,
            initial=int(start),
            file=stream,
            ascii="-#",
            bar_format=self.FORMAT,
            unit="steps",
            mininterval=0.1 if tty else min_interval_s,
            dynamic_ncols=tty,
        )

    def update(self, done: int, extra: str = "") -> None:
        """Advance to ``done`` steps with the status text ``extra``."""
        if self._bar.disable:
            return
        self._bar.set_description_str(extra, refresh=False)
        self._bar.update(int(done) - self._bar.n)
        if done >= self.total:
            self._bar.close()
