"""Command line: ``torchsph simulate``, ``torchsph bench`` and ``torchsph info``."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

from .errors import SimulationDiverged
from .neighbors import resolve_backend
from .scenes import SCENES, make_scene
from .simulator import StageTimer

_DTYPES = {"float32": torch.float32, "float64": torch.float64}


def _scene_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--dim", type=int, default=3, choices=(2, 3), help="spatial dimension")
    p.add_argument(
        "--particles",
        type=lambda s: tuple(int(v) for v in s.split("x")),
        default=None,
        help="fluid block counts per axis, e.g. 33x41x33 (default: the scene's)",
    )
    p.add_argument("--spacing", type=float, default=None, help="particle spacing in m")
    p.add_argument("--dt", type=float, default=None, help="time step in s")
    p.add_argument("--viscosity", type=float, default=None, help="kinematic viscosity in m^2/s")
    p.add_argument("--pressure-iterations", type=int, default=None, help="fixed PCISPH iterations (default 3)")
    p.add_argument("--pressure-tolerance", type=float, default=None, help="tolerance mode: mean density error")
    p.add_argument("--device", default="cpu", help="torch device, e.g. cpu or cuda")
    p.add_argument("--dtype", default="float32", choices=sorted(_DTYPES))
    p.add_argument("--threads", type=int, default=None, help="CPU threads (torch.set_num_threads)")


def _build_scene(args, name):
    kw = {"dim": args.dim, "device": args.device, "dtype": _DTYPES[args.dtype]}
    if args.particles is not None:
        kw["particles"] = args.particles
    for key in ("spacing", "dt", "viscosity", "pressure_iterations", "pressure_tolerance"):
        if getattr(args, key) is not None:
            kw[key] = getattr(args, key)
    return make_scene(name, **kw)


def _setup(args) -> None:
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    if args.device.startswith("cuda") and not torch.cuda.is_available():
        raise SystemExit("error: --device cuda requested but torch.cuda.is_available() is False")


def cmd_simulate(args) -> int:
    _setup(args)
    scene = _build_scene(args, args.scene)
    sim = scene.simulator()
    out = Path(args.out)
    frames = out / "frames"
    frames.mkdir(parents=True, exist_ok=True)
    history: list[dict] = []
    totals = {"wall_corrections": 0, "max_speed": 0.0}
    t0 = time.perf_counter()

    def on_frame(step, state, stacked):
        totals["wall_corrections"] += int(stacked["wall_corrections"].sum())
        totals["max_speed"] = max(totals["max_speed"], float(stacked["max_speed"].max()))
        last = {k: float(v[-1]) for k, v in stacked.items()}
        last["step"] = step
        last["time"] = step * scene.config.dt
        history.append(last)
        np.savez_compressed(
            frames / f"frame_{step:06d}.npz",
            positions=state.positions.detach().cpu().numpy(),
            velocities=state.velocities.detach().cpu().numpy(),
            active=state.active.cpu().numpy(),
        )
        if not args.quiet:
            rate = step / (time.perf_counter() - t0)
            print(
                f"step {step}/{args.steps}  t={last['time']:.3f}s  {rate:.1f} steps/s  "
                f"density_err={last['density_error_mean']:.4f}  max_speed={last['max_speed']:.2f} m/s",
                flush=True,
            )

    status = "ok"
    error = None
    try:
        state = sim.run(scene.state, args.steps, check_every=args.frame_every, callback=on_frame)
    except SimulationDiverged as exc:
        status, error = "diverged", str(exc)
        state = None
    wall = time.perf_counter() - t0
    summary = {
        "scene": args.scene,
        "status": status,
        "error": error,
        "particles": scene.state.num_particles,
        "boundary_particles": 0 if scene.boundary is None else scene.boundary.num_particles,
        "steps": args.steps,
        "dt": scene.config.dt,
        "wall_time_s": wall,
        "steps_per_s": args.steps / wall if wall > 0 else None,
        "config": {k: v for k, v in vars(scene.config).items()},
        "final": history[-1] if history else None,
        "wall_corrections_total": totals["wall_corrections"],
        "max_speed_over_run": totals["max_speed"],
        "history": history,
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    print(f"wrote {len(history)} frames to {frames} and {out / 'summary.json'}")
    if state is None:
        print(f"error: {error}", file=sys.stderr)
        return 2
    return 0


def cmd_bench(args) -> int:
    _setup(args)
    scene = _build_scene(args, args.scene)
    sim = scene.simulator()
    state = scene.state
    sim.validate_state(state)
    sim.fit_capacities(state)
    for _ in range(args.warmup):
        state, _ = sim(state)
    timer = StageTimer(args.device)
    step_times = []
    stacked = []
    for _ in range(args.steps):
        if args.device.startswith("cuda"):
            torch.cuda.synchronize()
        t = time.perf_counter()
        state, diag = sim(state, timer=timer if args.stages else None)
        if args.device.startswith("cuda"):
            torch.cuda.synchronize()
        step_times.append(time.perf_counter() - t)
        stacked.append(diag)
    from .simulator import StepDiagnostics

    d = StepDiagnostics.stack(stacked)
    median = float(np.median(step_times))
    result = {
        "scene": args.scene,
        "particles": scene.state.num_particles,
        "boundary_particles": 0 if scene.boundary is None else scene.boundary.num_particles,
        "steps": args.steps,
        "warmup_steps": args.warmup,
        "step_time_median_s": median,
        "steps_per_s": 1.0 / median,
        "density_error_mean": float(d["density_error_mean"].mean()),
        "pcisph_iterations_mean": float(d["pressure_iterations"].float().mean()),
        "max_speed": float(d["max_speed"][-1]),
        "particles_outside": int(d["particles_outside"][-1]),
        "wall_corrections_total": int(d["wall_corrections"].sum()),
        "neighbor_overflow_steps": int(d["neighbor_overflow"].sum()),
        "device": str(args.device),
        "dtype": args.dtype,
        "threads": torch.get_num_threads(),
        "neighbor_backend": resolve_backend(sim.fluid_search.backend, torch.device(args.device)),
        "stage_time_s": {k: v / args.steps for k, v in timer.totals.items()} if args.stages else None,
        "torch": torch.__version__,
    }
    if args.json:
        print(json.dumps(result))
    else:
        for k, v in result.items():
            print(f"{k}: {v}")
    return 0


def cmd_info(args) -> int:
    from .info import environment_info

    info = environment_info()
    print(json.dumps(info, indent=2) if args.json else "\n".join(f"{k}: {v}" for k, v in info.items()))
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="torchsph", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("simulate", help="run a scene and write frames and a summary")
    p.add_argument("scene", choices=sorted(SCENES))
    p.add_argument("--steps", type=int, default=500)
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--frame-every", type=int, default=10, help="steps between frames (and checks)")
    p.add_argument("--quiet", action="store_true")
    _scene_args(p)
    p.set_defaults(fn=cmd_simulate)

    p = sub.add_parser("bench", help="time steps of a scene; --json prints one JSON object")
    p.add_argument("--scene", default="dam_break", choices=sorted(SCENES))
    p.add_argument("--steps", type=int, default=20)
    p.add_argument("--warmup", type=int, default=3)
    p.add_argument("--json", action="store_true")
    p.add_argument("--no-stages", dest="stages", action="store_false", help="skip per-stage timing")
    _scene_args(p)
    p.set_defaults(fn=cmd_bench)

    p = sub.add_parser("info", help="versions, devices and backends")
    p.add_argument("--json", action="store_true")
    p.set_defaults(fn=cmd_info)
    return parser


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.fn(args)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
