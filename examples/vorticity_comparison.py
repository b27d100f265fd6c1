"""The paper's experiment: the dam break with and without multi-level vorticity.

    python examples/vorticity_comparison.py --particles 17x21x17 --steps 500 --out runs/vorticity_comparison

Both runs start from the same state and take the same steps (the scene is deterministic).
Per frame it records kinetic energy and enstrophy; enstrophy is measured the same way in
both runs, ``(1/2) sum_i V_i |w_i|^2`` with the SPH curl of the velocity
(:func:`torchsph.vorticity.enstrophy`), not with the method's own masked grid vorticity.
It writes into ``--out``:

* ``comparison.png``: the final frames side by side (front view), particles coloured by
  the SPH vorticity magnitude, blue low to red high, one colour scale for both;
* ``energy_enstrophy.png``: kinetic energy and enstrophy over time, both runs;
* ``comparison.json``: the curves and the enstrophy and kinetic energy at the last frame;
* ``pcisph/`` and ``multilevel/``: each run's own outputs (:mod:`torchsph.io.recording`):
  PLY and npz frames, PNG renders and an animated GIF, surface meshes (``--surface-every``
  frames, marching cubes), TensorBoard events (``tensorboard --logdir OUT``).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import numpy as np
import torch
from PIL import Image

import torchsph
from torchsph.io.frames import frame_fields
from torchsph.io.plots import time_series
from torchsph.io.recording import FrameRecorder, RecorderOptions
from torchsph.io.render import render_particles
from torchsph.run import run as run_loop
from torchsph.vorticity import VorticityConfig


class DamBreakRun:
    """One dam break; ``step(n)`` advances through the checked driver and records curves."""

    def __init__(self, label, particles, device="cpu", vorticity=None, out=None, surface_every=0):
        kw = {} if vorticity is None else {"vorticity": vorticity}
        self.label = label
        self.scene = torchsph.dam_break(dim=len(particles), particles=particles, device=device, **kw)
        self.sim = self.scene.simulator()
        self.state = self.scene.state
        self.curves = {"time": [], "kinetic_energy": [], "enstrophy": [], "deformable_cells": []}
        self.recorder = None
        if out is not None:
            options = RecorderOptions(tensorboard=Path(out) / "tensorboard", surface_every=surface_every)
            self.recorder = FrameRecorder(out, self.scene, self.sim, options)

    def step(self, n: int):
        def record(frame):
            stacked = frame.stacked
            self.curves["time"].append(frame.state.step * self.scene.config.dt)
            self.curves["kinetic_energy"].append(float(stacked["kinetic_energy"][-1]))
            self.curves["enstrophy"].append(float(stacked["enstrophy"][-1]))
            self.curves["deformable_cells"].append(stacked["deformable_cells"][-1].tolist())
            if self.recorder is not None:
                self.recorder.frame(frame.state.step, frame.state, stacked)

        result = run_loop(self.sim, self.state, n, frame_every=n, on_frame=[record])
        if result.exception is not None:
            raise result.exception
        self.state = result.state

    def vorticity_magnitude(self) -> np.ndarray:
        """``(N_active,)`` SPH-curl vorticity magnitude in 1/s (the same measure for both runs)."""
        _, w, _ = frame_fields(self.sim, self.state.replace(vorticity=None))
        return w[self.state.active].norm(dim=1).cpu().numpy()

    def render(self, vmax: float, width: int = 640) -> np.ndarray:
        x = self.state.positions[self.state.active].detach().cpu().numpy()
        lo, hi = self.scene.domain
        t = self.state.step * self.scene.config.dt
        return render_particles(
            x,
            self.vorticity_magnitude(),
            lo,
            hi,
            width=width,
            spacing=self.scene.config.spacing,
            vmax=vmax,
            title=f"{self.label}  t = {t:.2f} s",
        )


class VorticityComparison:
    """The two runs side by side (an example class with ``step()`` and ``render()``)."""

    def __init__(
        self, particles=(17, 21, 17), device="cpu", vorticity: VorticityConfig | None = None, out=None, surface_every=0
    ):
        sub = (None, None) if out is None else (Path(out) / "pcisph", Path(out) / "multilevel")
        self.runs = [
            DamBreakRun("PCISPH", particles, device, out=sub[0], surface_every=surface_every),
            DamBreakRun(
                "PCISPH + multi-level vorticity",
                particles,
                device,
                vorticity or VorticityConfig(),
                out=sub[1],
                surface_every=surface_every,
            ),
        ]

    def step(self, n: int):
        for run in self.runs:
            run.step(n)

    def render(self, out: Path) -> dict:
        out.mkdir(parents=True, exist_ok=True)
        for run in self.runs:
            if run.recorder is not None:
                run.recorder.finish({}, run.state.step)
        mags = [run.vorticity_magnitude() for run in self.runs]
        vmax = float(np.percentile(np.concatenate(mags), 99)) or 1.0
        side = np.concatenate([run.render(vmax) for run in self.runs], axis=1)
        Image.fromarray(side).save(out / "comparison.png")
        panels = [
            (name, {run.label: (run.curves["time"], run.curves[key]) for run in self.runs})
            for name, key in (
                ("kinetic energy (J; J/m in 2D)", "kinetic_energy"),
                ("enstrophy (m³/s²; m²/s² in 2D)", "enstrophy"),
            )
        ]
        title = "dam break: PCISPH with and without multi-level vorticity"
        time_series(panels, out / "energy_enstrophy.png", title=title)
        plain, multi = self.runs
        summary = {
            "particles": plain.scene.state.num_particles,
            "steps": plain.state.step,
            "time_s": plain.state.step * plain.scene.config.dt,
            "vorticity_config": dataclasses.asdict(multi.sim.vorticity.config),
            "final": {
                run.label: {
                    "kinetic_energy": run.curves["kinetic_energy"][-1],
                    "enstrophy": run.curves["enstrophy"][-1],
                    "mean_enstrophy": float(np.mean(run.curves["enstrophy"])),
                }
                for run in self.runs
            },
            "curves": {run.label: run.curves for run in self.runs},
        }
        summary["enstrophy_ratio_final"] = multi.curves["enstrophy"][-1] / max(plain.curves["enstrophy"][-1], 1e-30)
        summary["enstrophy_ratio_mean"] = summary["final"][multi.label]["mean_enstrophy"] / max(
            summary["final"][plain.label]["mean_enstrophy"], 1e-30
        )
        (out / "comparison.json").write_text(json.dumps(summary, indent=2))
        return summary


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", default="cpu")
    p.add_argument("--particles", default="17x21x17")
    p.add_argument("--steps", type=int, default=500)
    p.add_argument("--frame-every", type=int, default=25)
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--out", default="runs/vorticity_comparison")
    p.add_argument("--surface-every", type=int, default=5, help="frames between surface meshes (0: none; 3D)")
    args = p.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    particles = tuple(int(v) for v in args.particles.split("x"))
    comparison = VorticityComparison(particles, args.device, out=args.out, surface_every=args.surface_every)
    done = 0
    while done < args.steps:
        n = min(args.frame_every, args.steps - done)
        comparison.step(n)
        done += n
        ens = [run.curves["enstrophy"][-1] for run in comparison.runs]
        print(f"step {done}/{args.steps}: enstrophy without {ens[0]:.4g}, with {ens[1]:.4g}", flush=True)
    summary = comparison.render(Path(args.out))
    print(
        f"wrote {args.out}/comparison.png, energy_enstrophy.png, comparison.json and each run's frames, renders, "
        f"surfaces and TensorBoard events under {args.out}/pcisph and {args.out}/multilevel; "
        f"enstrophy at t={summary['time_s']:.2f} s: ratio with/without {summary['enstrophy_ratio_final']:.3f}"
    )


if __name__ == "__main__":
    main()
