"""The reference dam break as a small example class (``step()`` and ``render()``).

    python examples/dam_break.py --device cpu --particles 12x15x12 --steps 200 --out runs/example

Writes a PNG side view per frame (particles coloured by speed, blue slow to red fast)
when matplotlib is installed, else prints diagnostics only.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

import torchsph
from torchsph.run import run


class DamBreak:
    def __init__(self, device="cpu", particles=(12, 15, 12), dtype=torch.float32):
        self.scene = torchsph.dam_break(dim=len(particles), particles=particles, device=device, dtype=dtype)
        self.sim = self.scene.simulator()
        self.state = self.scene.state
        self.sim.validate_state(self.state)
        self.sim.fit_capacities(self.state)
        self.steps = 0

    def step(self, n: int = 10):
        """Advance ``n`` steps through the checked run loop (grows tables, detects divergence)."""
        result = run(self.sim, self.state, n, frame_every=n)
        if result.exception is not None:
            raise result.exception
        self.state = result.state
        self.steps += n

    def render(self, path: Path):
        try:
            import matplotlib

            matplotlib.use("Agg")
            import matplotlib.pyplot as plt
        except ImportError:
            return None
        x = self.state.positions.detach().cpu()
        speed = self.state.velocities.detach().cpu().norm(dim=1)
        lo, hi = self.scene.domain
        fig, ax = plt.subplots(figsize=(6, 4.5))
        ax.scatter(x[:, 0], x[:, 1], c=speed, cmap="jet", s=2, vmin=0, vmax=max(float(speed.max()), 1e-6))
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
        ax.set_aspect("equal")
        ax.set_title(f"t = {self.steps * self.scene.config.dt:.3f} s")
        fig.savefig(path, dpi=80)
        plt.close(fig)
        return path


def main():
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--device", default="cpu")
    p.add_argument("--particles", default="12x15x12")
    p.add_argument("--steps", type=int, default=200)
    p.add_argument("--frame-every", type=int, default=50)
    p.add_argument("--out", default="runs/example")
    args = p.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    example = DamBreak(args.device, tuple(int(v) for v in args.particles.split("x")))
    while example.steps < args.steps:
        example.step(args.frame_every)
        png = example.render(out / f"frame_{example.steps:06d}.png")
        speed = float(example.state.velocities.norm(dim=1).max())
        print(f"step {example.steps}: max speed {speed:.2f} m/s" + (f", wrote {png}" if png else ""))


if __name__ == "__main__":
    main()
