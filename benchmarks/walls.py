"""Wall diagnostics of the dam break with the wall projection off (issue 15).

Runs ``torchsph.dam_break`` with ``enforce_domain=False`` (particles that cross a wall are not
projected back) and prints, every ``--every`` steps, the maximum speed over the chunk, the
fastest particles and where they are, the particles outside the tank, the density errors
and the PCISPH iterations; at the end the peak speed. Variants of the solver and the walls
are flags, so the causes can be told apart:

    python benchmarks/walls.py --dim 3                         # the 44,649-particle reference scene
    python benchmarks/walls.py --dim 3 --spacing 0.1           # the same block and tank, 5,120 particles
    python benchmarks/walls.py --dim 3 --spacing 0.1 --layers 3 | --dt 0.001 | --tolerance 0.001 | --own-sum
    python benchmarks/walls.py --dim 3 --spacing 0.1 --extrapolated-wall-pressure
    python benchmarks/walls.py --dim 3 --spacing 0.1 --cubic-gradient [--cubic-density] | --rest-density-pressure
    python benchmarks/walls.py --dim 3 --spacing 0.1 --double-predictor | --no-gradient-correction | --viscosity 0
    python benchmarks/walls.py --dim 3 --surface-walls 1.37 [--surface-lattice-mass] | --wall-mass-scale 1.3
    python benchmarks/walls.py --dim 3 --wall-pressure-factor 2 | --boundary-pressure mirror   # the fix (docs/walls.md)
    python benchmarks/walls.py --dim 2 --width 0.25 --resolution 40   # a 2D column of width a, height 2a

3D: the reference block (1.65 x 2.05 x 1.65 m) in the 4 x 3 x 1.8 m tank. 2D: a column of
``width`` x ``2 width`` at spacing ``width / resolution`` in a ``4 width`` x ``2.5 width``
tank; the front position ``Z = x_front / width`` and ``T = t sqrt(2 g / width)`` are printed
for comparison with Martin & Moyce.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import time

import torch

import torchsph
from torchsph.sph import context, kernels, pcisph
from torchsph.sph.boundary import boundary_particles, box_wall_points
from torchsph.sph.kernels import spiky
from torchsph.sph.pairsum import pressure_sum


def extrapolated_wall_pressure(gravity, rest_density):
    """An experiment, for this process only: a ``PCISPHPressure._pressure_acceleration`` whose wall
    term uses ``q = max(p_i / rho_i^2, p_b / rho0^2)`` with the wall pressure ``p_b`` extrapolated
    from the fluid around each wall particle (Adami et al. 2012, static walls):
    ``p_b = (sum_f p_f W_bf + g . sum_f rho_f (x_b - x_f) W_bf) / sum_f W_bf``, so a free-surface
    particle pushed into the wall meets the pressure of the fluid behind it. Pure torch."""
    g = torch.tensor(gravity)

    def acceleration(self, ctx, pressure, inv_rho_sq):
        q = pressure * inv_rho_sq
        acc = pressure_sum(ctx.fluid_pairs, q, ctx.state.masses, q)
        pairs = ctx.boundary_pairs
        if pairs is not None:
            table, mask = pairs.table, pairs.table.mask.to(q.dtype)
            w = spiky(pairs.r, pairs.h, pairs.dim) * mask  # (N, K)
            walls, flat = pairs.x_source.shape[0], pairs.table.index.reshape(-1)
            hydrostatic = ctx.density[:, None] * -(pairs.x_ij * g.to(q.dtype)).sum(-1)  # rho_f g . (x_b - x_f)
            num = q.new_zeros(walls + 1).index_add_(0, flat, ((pressure[:, None] + hydrostatic) * w).reshape(-1))
            den = q.new_zeros(walls + 1).index_add_(0, flat, w.reshape(-1))
            p_wall = torch.where(den > 0, num / den.clamp(min=1e-30), torch.zeros_like(num)).clamp(min=0.0)
            q_pair = torch.maximum(q[:, None], (p_wall / rest_density**2)[table.index])
            psi = torch.cat([ctx.boundary_mass, ctx.boundary_mass.new_zeros(1)])[table.index]
            acc = acc - ((psi * q_pair * mask)[..., None] * pairs.grad_w).sum(1)
        return self.alpha * acc

    return acceleration


def cubic_spline(r2, h, dim):
    """The cubic B-spline kernel (Monaghan 1992) with support ``h`` (SPlisHSPlasH's default), from
    squared distances: ``s (6 q^3 - 6 q^2 + 1)`` for ``q = r / h <= 1/2``, ``2 s (1 - q)^3`` up to 1,
    ``s = 8 / (pi h^3)`` (3D) or ``40 / (7 pi h^2)`` (2D)."""
    q = r2.clamp(min=0.0).sqrt() / h
    s = 8.0 / (math.pi * h**3) if dim == 3 else 40.0 / (7.0 * math.pi * h**2)
    inner = 6.0 * q**3 - 6.0 * q**2 + 1.0
    outer = 2.0 * (1.0 - q).clamp(min=0.0) ** 3
    return s * torch.where(q <= 0.5, inner, outer)


def cubic_spline_gradient(x_ij, h, dim, r=None):
    """``grad_i W`` of :func:`cubic_spline` for displacements ``x_ij = x_i - x_j`` (zero at r = 0 and r >= h)."""
    if r is None:
        r = kernels.safe_norm(x_ij)
    q = r / h
    s = 8.0 / (math.pi * h**3) if dim == 3 else 40.0 / (7.0 * math.pi * h**2)
    dw = torch.where(q <= 0.5, s / h * (18.0 * q * q - 12.0 * q), -6.0 * s / h * (1.0 - q).clamp(min=0.0) ** 2)
    inv_r = torch.where(r > 0, 1.0 / torch.where(r > 0, r, torch.ones_like(r)), torch.zeros_like(r))
    return (dw * inv_r).unsqueeze(-1) * x_ij


def use_cubic_gradient():
    """An experiment, for this process only: the cubic spline's gradient in every pressure sum and in the
    PCISPH ``delta`` and ``alpha`` (torchsph: spiky). Needs the pure-torch sums (the fused ops hard-code the
    spiky kernel), so it sets ``TORCHSPH_NEIGHBOR_BACKEND=torch``."""
    os.environ["TORCHSPH_NEIGHBOR_BACKEND"] = "torch"
    context.spiky_gradient = cubic_spline_gradient
    pcisph.spiky_gradient = cubic_spline_gradient


def rest_density_pressure_term():
    """An experiment, for this process only: the PCISPH pressure term in ``p / rho0^2`` (SPlisHSPlasH's PCISPH)
    instead of ``p / rho_i^2`` with ``rho_i >= rho0``: the pressure solve sees every density as ``rho0``."""
    forward = pcisph.PCISPHPressure.forward

    def patched(self, ctx, nonpressure_acceleration):
        return forward(self, dataclasses.replace(ctx, density=torch.full_like(ctx.density, ctx.rest_density)),
                       nonpressure_acceleration)  # fmt: skip

    pcisph.PCISPHPressure.forward = patched


def double_counted_predictor():
    """An experiment, for this process only: SPlisHSPlasH's PCISPH predictor, which adds ``dt a_np`` to the
    velocity before the loop and again inside each prediction (``v* = v + dt a_np + dt (a_np + a_p)``;
    the step itself applies ``a_np`` once)."""
    forward = pcisph.PCISPHPressure.forward

    def patched(self, ctx, nonpressure_acceleration):
        st = ctx.state
        v = torch.where(st.active[:, None], st.velocities + ctx.dt * nonpressure_acceleration, st.velocities)
        return forward(self, dataclasses.replace(ctx, state=st.replace(velocities=v)), nonpressure_acceleration)

    pcisph.PCISPHPressure.forward = patched


def scaled_wall_pressure_term(factor):
    """An experiment, for this process only: the wall term of the pressure acceleration times ``factor``
    (the densities keep ``Psi_b``). ``factor = 2`` is the mirror ``p_b = p_i`` in the symmetric pair form
    ``-Psi_b (p_i / rho_i^2 + p_b / rho_i^2) grad W_ib`` (a wall particle pushes as a fluid neighbour at the
    same pressure would); Akinci et al. 2012 and SPlisHSPlasH use ``factor = 1``."""

    def acceleration(self, ctx, pressure, inv_rho_sq):
        q = pressure * inv_rho_sq
        acc = pressure_sum(ctx.fluid_pairs, q, ctx.state.masses, q)
        if ctx.boundary_pairs is not None:
            acc = acc + pressure_sum(ctx.boundary_pairs, q, ctx.boundary_mass * factor)
        return self.alpha * acc

    return acceleration


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--dim", type=int, choices=(2, 3), default=3)
    p.add_argument("--spacing", type=float, default=0.05, help="3D particle spacing in m")
    p.add_argument("--width", type=float, default=0.25, help="2D column width a in m")
    p.add_argument("--resolution", type=int, default=40, help="2D particles across the column")
    p.add_argument("--steps", type=int, default=200)
    p.add_argument("--every", type=int, default=10)
    p.add_argument("--dt", type=float, default=0.002, help="time step in s")
    p.add_argument("--iterations", type=int, default=3, help="PCISPH iterations (the minimum with --tolerance)")
    p.add_argument("--tolerance", type=float, default=None, help="PCISPH mean density-error tolerance")
    p.add_argument("--layers", type=int, default=None, help="wall particle layers (default: fill the support)")
    p.add_argument("--own-sum", action="store_true", help="Akinci's own-sum wall volumes instead of lattice ones")
    p.add_argument(
        "--surface-walls",
        type=float,
        default=None,
        metavar="F",
        help="one wall layer on the wall-particle plane sampled at spacing/F with own-sum volumes "
        "(SPlisHSPlasH's sampling: F about 1.4)",
    )
    p.add_argument(
        "--surface-lattice-mass",
        action="store_true",
        help="with --surface-walls: volumes spacing^dim / F^(dim-1) (the mass per wall area of one "
        "lattice layer) instead of own-sum ones",
    )
    p.add_argument(
        "--wall-mass-scale",
        type=float,
        default=None,
        metavar="S",
        help="experiment: multiply every wall particle's Psi_b by S",
    )
    p.add_argument(
        "--wall-pressure-factor",
        type=float,
        default=None,
        metavar="F",
        help="experiment: the wall term of the pressure acceleration times F (densities unchanged)",
    )
    p.add_argument("--project", action="store_true", help="keep the wall projection on")
    p.add_argument(
        "--extrapolated-wall-pressure",
        action="store_true",
        help="experiment: the wall term with a pressure extrapolated from the fluid (see the function)",
    )
    p.add_argument(
        "--cubic-gradient",
        action="store_true",
        help="experiment: cubic-spline gradient in the pressure sums, delta and alpha (pure-torch sums)",
    )
    p.add_argument(
        "--cubic-density",
        action="store_true",
        help="experiment: cubic-spline density kernel (pure-torch sums; masses recalibrated)",
    )
    p.add_argument(
        "--rest-density-pressure",
        action="store_true",
        help="experiment: pressure term p / rho0^2 instead of p / rho_i^2",
    )
    p.add_argument(
        "--double-predictor",
        action="store_true",
        help="experiment: SPlisHSPlasH's predictor, with the non-pressure acceleration counted twice",
    )
    p.add_argument(
        "--no-gradient-correction",
        action="store_true",
        help="SPHConfig(pressure_gradient_correction=False): no alpha = 1/c scaling of the pressure",
    )
    p.add_argument(
        "--boundary-pressure",
        choices=("akinci", "mirror"),
        default=None,
        help="SPHConfig.boundary_pressure (mirror: the wall term in the symmetric pair form, twice Akinci's)",
    )
    p.add_argument("--viscosity", type=float, default=None, help="kinematic viscosity in m^2/s (default: the scene's)")
    p.add_argument("--torch-sums", action="store_true", help="the pure-torch sums (TORCHSPH_NEIGHBOR_BACKEND=torch)")
    p.add_argument("--threads", type=int, default=2)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    if args.torch_sums or args.cubic_density:
        os.environ["TORCHSPH_NEIGHBOR_BACKEND"] = "torch"
    if args.cubic_gradient:
        use_cubic_gradient()
    if args.cubic_density:
        kernels.DENSITY_KERNELS["cubic"] = cubic_spline
    if args.rest_density_pressure:
        rest_density_pressure_term()
    if args.double_predictor:
        double_counted_predictor()
    overrides = {}
    if args.cubic_density:
        overrides["density_kernel"] = "cubic"
    if args.no_gradient_correction:
        overrides["pressure_gradient_correction"] = False
    if args.viscosity is not None:
        overrides["viscosity"] = args.viscosity
    if args.boundary_pressure is not None:
        overrides["boundary_pressure"] = args.boundary_pressure

    if args.dim == 3:
        n = [round(1.65 / args.spacing), round(2.05 / args.spacing), round(1.65 / args.spacing)]
        scene = torchsph.dam_break(dim=3, particles=n, spacing=args.spacing, boundary_layers=args.layers, **overrides)
        width = None
    else:
        width, res = args.width, args.resolution
        scene = torchsph.dam_break(dim=2, particles=(res, 2 * res), spacing=width / res, tank=(4 * width, 2.5 * width),
                                   boundary_layers=args.layers, **overrides)  # fmt: skip
    cfg = dataclasses.replace(
        scene.config,
        dt=args.dt,
        pressure_iterations=args.iterations,
        pressure_tolerance=args.tolerance,
        max_pressure_iterations=max(50, args.iterations),
    )
    scene = dataclasses.replace(scene, config=cfg)
    if args.own_sum:
        walls = boundary_particles(scene.boundary.positions, cfg.support_radius, cfg.rest_density,
                                   kernel=cfg.density_kernel)  # fmt: skip
        ratio = float((walls.mass / scene.boundary.mass).median())
        print(f"own-sum wall volumes: median {ratio:.3f} x the lattice one")
        scene = dataclasses.replace(scene, boundary=walls)
    if args.surface_walls:
        step = cfg.spacing / args.surface_walls
        lo, hi = ([float(c) + sign * step / 2 for c in corner] for corner, sign in zip(scene.domain, (1, -1)))
        points = box_wall_points(lo, hi, step, layers=1, dtype=scene.boundary.positions.dtype)
        volume = cfg.spacing**cfg.dim / args.surface_walls ** (cfg.dim - 1) if args.surface_lattice_mass else None
        walls = boundary_particles(points, cfg.support_radius, cfg.rest_density, volume=volume,
                                   kernel=cfg.density_kernel)  # fmt: skip
        print(f"surface walls: {points.shape[0]} particles at {step:.4g} m, volumes median "
              f"{float(walls.mass.median()) / cfg.rest_density / cfg.spacing**cfg.dim:.3f} spacing^dim")  # fmt: skip
        scene = dataclasses.replace(scene, boundary=walls)
    if args.wall_mass_scale is not None:
        b = scene.boundary
        scene = dataclasses.replace(scene, boundary=dataclasses.replace(b, mass=b.mass * args.wall_mass_scale))
    if args.wall_pressure_factor is not None:
        pcisph.PCISPHPressure._pressure_acceleration = scaled_wall_pressure_term(args.wall_pressure_factor)
    if args.extrapolated_wall_pressure:
        pcisph.PCISPHPressure._pressure_acceleration = extrapolated_wall_pressure(cfg.gravity, cfg.rest_density)
    sim = scene.simulator(enforce_domain=args.project, track_enstrophy=False)
    lo, hi = (torch.tensor(c) for c in scene.domain)
    print(f"{scene.state.num_particles} particles, spacing {cfg.spacing:g} m, h {cfg.support_radius:g} m, "
          f"dt {cfg.dt:g} s, {scene.boundary.num_particles} wall particles")  # fmt: skip
    peak = [0.0]
    start = time.perf_counter()

    def record(step, state, diag):
        x, speed = state.positions, state.velocities.norm(dim=1)
        out = int((~((x >= lo) & (x <= hi)).all(1)).sum())
        chunk_max = float(diag["max_speed"].max())
        peak[0] = max(peak[0], chunk_max)
        fastest = "; ".join(
            f"{float(speed[i]):.2f} at ({', '.join(f'{float(c):.3f}' for c in x[i])})"
            for i in torch.argsort(speed, descending=True)[:2]
        )
        front = ""
        if width is not None:
            t_star = step * cfg.dt * math.sqrt(2 * 9.81 / width)
            front = f" T={t_star:4.2f} Z={(float(x[:, 0].max()) + cfg.spacing / 2) / width:5.3f}"
        print(f"step {step:4d}{front} max speed {chunk_max:6.2f} m/s [{fastest}] outside {out} "
              f"density error max {float(diag['density_error_max'].max()):.3f} "
              f"mean {float(diag['density_error_mean'].mean()):.4f} "
              f"iterations {float(diag['pressure_iterations'].float().mean()):.1f} "
              f"({time.perf_counter() - start:.0f} s)", flush=True)  # fmt: skip

    sim.run(scene.state, args.steps, check_every=args.every, callback=record)
    print(f"peak speed {peak[0]:.2f} m/s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
