"""Taylor–Green vortex in a periodic box against the analytic Navier–Stokes decay.

The 2D vortex ``u = -U cos(kx) sin(ky)``, ``v = U sin(kx) cos(ky)`` decays as
``exp(-2 nu k^2 t)``, its kinetic energy as ``exp(-4 nu k^2 t)``. Every ``--report-every``
steps this prints ``E / E_analytic`` (kinetic energy) and the amplitude of the Taylor–Green
mode over its analytic value (the projection of the velocities on the initial pattern, so
particle noise does not count), and writes the table to ``--out`` as JSON.

    python examples/taylor_green.py                          # 40 x 40, 500 steps (1 s)
    python examples/taylor_green.py --particle-shifting 0    # plain Lagrangian particles
    python examples/taylor_green.py --device cuda
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

from torchsph.run import run
from torchsph.scene.builtin import taylor_green, taylor_green_velocity


class TaylorGreen:
    """One Taylor–Green run: ``step(n)`` advances it, ``render()`` returns the report row."""

    def __init__(self, particles=40, particle_shifting=1.0, device="cpu"):
        self.scene = taylor_green(particles=particles, particle_shifting=particle_shifting, device=device)
        self.sim = self.scene.simulator()
        self.state = self.scene.state
        self.e0 = self.kinetic_energy()
        self.diverged = None  # the SimulationDiverged message once the run has diverged

    def kinetic_energy(self) -> float:
        """``(1/2) sum m |v|^2`` in J/m (2D)."""
        st = self.state
        return 0.5 * float((st.masses.double()[:, None] * st.velocities.double() ** 2).sum())

    def step(self, n: int):
        """Advance ``n`` steps through the checked driver (neighbour capacities grown on
        overflow; non-finite values, density errors and CFL > 1 detected)."""
        result = run(self.sim, self.state, n, frame_every=n)
        self.state, self.diverged = result.state, result.error

    def render(self) -> dict:
        cfg = self.scene.config
        t = self.state.step * cfg.dt
        length = self.scene.domain[1][0] - self.scene.domain[0][0]
        k = 2.0 * math.pi / length
        decay = math.exp(-2.0 * cfg.viscosity * k * k * t)
        x, v = self.state.positions.double(), self.state.velocities.double()
        mode = taylor_green_velocity(x, length=length)
        amplitude = float((v * mode).sum() / (mode * mode).sum())
        return {
            "step": self.state.step,
            "time_s": t,
            "energy_over_analytic": self.kinetic_energy() / (self.e0 * decay * decay),
            "mode_amplitude_over_analytic": amplitude / decay,
            "diverged": self.diverged,
        }


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--particles", type=int, default=40, help="lattice points per axis")
    p.add_argument("--steps", type=int, default=500, help="solver steps (dt 2 ms)")
    p.add_argument("--report-every", type=int, default=50)
    p.add_argument("--particle-shifting", type=float, default=1.0, help="shift coefficient A, 0 = off")
    p.add_argument("--device", default="cpu")
    p.add_argument("--out", default="runs/taylor_green", help="folder for report.json")
    args = p.parse_args(argv)
    if args.steps < 1 or args.report_every < 1:
        p.error("--steps and --report-every must be >= 1")
    run = TaylorGreen(args.particles, args.particle_shifting, args.device)
    rows = []
    done = 0
    while done < args.steps:
        n = min(args.report_every, args.steps - done)
        run.step(n)
        done += n
        row = run.render()
        rows.append(row)
        print(f"t = {row['time_s']:.2f} s  E/E_analytic = {row['energy_over_analytic']:.3f}  "
              f"mode amplitude/analytic = {row['mode_amplitude_over_analytic']:.3f}", flush=True)  # fmt: skip
        if row["diverged"]:
            print(f"stopped: {row['diverged']}", flush=True)
            break
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "report.json").write_text(json.dumps({"settings": vars(args), "rows": rows}, indent=1))
    return 1 if run.diverged else 0  # the last reported row is the last state that passed the checks


if __name__ == "__main__":
    raise SystemExit(main())
