"""The simulator as a differentiable layer: recover a fluid's viscosity from its motion.

A Taylor–Green vortex is simulated with a "true" kinematic viscosity to give the observed
velocities after ``--rollout`` steps. Starting from a wrong guess, the viscosity is then
fitted by gradient descent (Adam on ``log nu``) through the whole rollout: the loss is the
mean squared velocity difference over the observations' mean square, and its gradient flows through every PCISPH
step (pressure solve, viscosity, particle shifting) back to the ``nu`` parameter of the
:class:`~torchsph.sph.forces.Viscosity` block, passed in with ``torch.func.functional_call``.
Loss and viscosity are printed and, with ``--tensorboard DIR``, logged for TensorBoard.

    python examples/learn_viscosity.py
    python examples/learn_viscosity.py --true-viscosity 0.02 --initial-viscosity 0.001 --tensorboard runs/fit
"""

from __future__ import annotations

import argparse
import math

import torch
from torch.func import functional_call

from torchsph.scene.builtin import taylor_green


class ViscosityFit:
    """Fits ``nu``; ``step()`` is one optimiser iteration, ``render()`` the current estimate."""

    def __init__(self, true_viscosity=0.01, initial_viscosity=0.002, particles=16, rollout=20, lr=0.5, device="cpu"):
        self.scene = taylor_green(particles=particles, viscosity=true_viscosity, dtype=torch.float64, device=device)
        self.sim = self.scene.simulator()
        self.sim.fit_capacities(self.scene.state)
        self.rollout = int(rollout)
        # The Viscosity block's parameter, by name (functional_call replaces it per call).
        self.name = next(n for n, _ in self.sim.named_parameters() if n.endswith(".nu"))
        with torch.no_grad():
            self.target = self.simulate(torch.tensor(float(true_viscosity), dtype=torch.float64)).velocities
        self.log_nu = torch.tensor(math.log(initial_viscosity), dtype=torch.float64, requires_grad=True)
        # Adam with light momentum and decaying steps: with the defaults (betas 0.9, constant
        # step) the estimate kept overshooting the minimum of this 1-D fit (5 % off after 30
        # iterations); this setting lands within 0.1 % (examples/README).
        self.optimizer = torch.optim.Adam([self.log_nu], lr=lr, betas=(0.5, 0.99))
        self.schedule = torch.optim.lr_scheduler.ExponentialLR(self.optimizer, gamma=0.9)
        self.scale = float((self.target**2).mean())  # makes the loss dimensionless, O(1)
        self.iteration, self.loss = 0, float("nan")

    def simulate(self, nu: torch.Tensor):
        """The state after ``rollout`` steps with viscosity ``nu`` (0-dim, m^2/s)."""
        state = self.scene.state
        for _ in range(self.rollout):
            state, _ = functional_call(self.sim, {self.name: nu}, (state,))
        return state

    def loss_and_gradient(self) -> torch.Tensor:
        """Mean squared velocity error of a rollout over the observations' mean square
        (dimensionless), its gradient left in ``log_nu.grad``."""
        self.optimizer.zero_grad()
        final = self.simulate(self.log_nu.exp())
        loss = ((final.velocities - self.target) ** 2).mean() / self.scale
        loss.backward()
        return loss

    def step(self):
        """One optimiser iteration: a rollout, its backward pass and an Adam step."""
        self.loss = float(self.loss_and_gradient().detach())
        self.optimizer.step()
        self.schedule.step()
        self.iteration += 1

    def render(self) -> dict:
        return {"iteration": self.iteration, "loss": self.loss, "viscosity": float(self.log_nu.detach().exp())}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--true-viscosity", type=float, default=0.01, help="m^2/s, makes the observations")
    p.add_argument("--initial-viscosity", type=float, default=0.002, help="m^2/s, the first guess")
    p.add_argument("--particles", type=int, default=16, help="lattice points per axis")
    p.add_argument("--rollout", type=int, default=20, help="solver steps per rollout (dt 2 ms)")
    p.add_argument("--iterations", type=int, default=40)
    p.add_argument("--lr", type=float, default=0.5, help="first Adam step on log(nu), decayed by 0.9 per iteration")
    p.add_argument("--device", default="cpu")
    p.add_argument("--tensorboard", default=None, help="folder for TensorBoard events (optional)")
    args = p.parse_args(argv)
    for name in ("true_viscosity", "initial_viscosity"):
        if not getattr(args, name) > 0:
            p.error(f"--{name.replace('_', '-')} must be > 0")
    fit = ViscosityFit(args.true_viscosity, args.initial_viscosity, args.particles, args.rollout, args.lr, args.device)
    writer = None
    if args.tensorboard:
        from torch.utils.tensorboard import SummaryWriter

        writer = SummaryWriter(args.tensorboard)
    for _ in range(args.iterations):
        fit.step()
        row = fit.render()
        print(f"iteration {row['iteration']:3d}  relative loss {row['loss']:.3e}  nu {row['viscosity']:.5f} m^2/s",
              flush=True)  # fmt: skip
        if writer is not None:
            writer.add_scalar("fit/loss", row["loss"], row["iteration"])
            writer.add_scalar("fit/viscosity", row["viscosity"], row["iteration"])
    if writer is not None:
        writer.close()
    nu = fit.render()["viscosity"]
    error = abs(nu / args.true_viscosity - 1)
    print(f"recovered nu = {nu:.5f} m^2/s (true {args.true_viscosity}, error {100 * error:.2f} %)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
