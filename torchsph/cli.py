"""Command line: ``torchsph simulate``, ``torchsph bench`` and ``torchsph info``."""

from __future__ import annotations

import argparse
import dataclasses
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


def _number_tuple(cast, sep: str):
    """argparse type: ``"33x41x33"`` / ``"1.0,0.15"`` -> a tuple of ``cast`` values."""
    return lambda s: tuple(cast(v) for v in s.split(sep))


def _scene_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--dim", type=int, default=3, choices=(2, 3), help="spatial dimension")
    p.add_argument(
        "--particles",
        type=_number_tuple(int, "x"),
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
    v = p.add_argument_group("multi-level vorticity (Jang et al.)")
    v.add_argument("--vorticity", default="none", choices=("none", "multilevel"), help="vorticity confinement")
    v.add_argument("--vorticity-levels", type=int, default=None, help="grid levels n (default 3)")
    v.add_argument("--vorticity-ratio", type=int, default=None, help="cell-size / interval ratio r (default 2)")
    v.add_argument(
        "--vorticity-eps",
        type=_number_tuple(float, ","),
        default=None,
        help="confinement strength per level, finest first, m/s^2 (default 1.0,0.15,0.01)",
    )
    v.add_argument("--k-deform", type=float, default=None, help="deformation threshold (default 0.15, relative)")
    v.add_argument("--vorticity-form", default=None, choices=("paper", "splishsplash"), help="confinement form")


def _vorticity_config(args):
    """The :class:`VorticityConfig` the flags describe, or ``None`` for ``--vorticity none``."""
    flags = {
        "levels": args.vorticity_levels,
        "ratio": args.vorticity_ratio,
        "eps": args.vorticity_eps,
        "k_deform": args.k_deform,
        "form": args.vorticity_form,
    }
    if args.vorticity == "none":
        given = [k for k, val in flags.items() if val is not None]
        if given:
            raise ValueError(f"vorticity options {given} need --vorticity multilevel")
        return None
    from .vorticity import VorticityConfig

    return VorticityConfig(**{k: val for k, val in flags.items() if val is not None})


def _build_scene(args, name):
    kw = {"dim": args.dim, "device": args.device, "dtype": _DTYPES[args.dtype]}
    if args.particles is not None:
        kw["particles"] = args.particles
    for key in ("spacing", "dt", "viscosity", "pressure_iterations", "pressure_tolerance"):
        if getattr(args, key) is not None:
            kw[key] = getattr(args, key)
    vorticity = _vorticity_config(args)
    if vorticity is not None:
        kw["vorticity"] = vorticity
    return make_scene(name, **kw)


def _setup(args) -> None:
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    if args.device.startswith("cuda") and not torch.cuda.is_available():
        raise SystemExit("error: --device cuda requested but torch.cuda.is_available() is False")


#: ``torchsph simulate`` defaults for built-in scenes (scene files bring their own).
_SIMULATE_DEFAULTS = {
    "steps": 500, "frame_every": 10, "render_every": 1, "checkpoint_every": 10, "frame_format": "both",
    "surface_every": 0,
}  # fmt: skip
_SCENE_FILE_CONFLICTS = ("particles", "spacing", "dt", "viscosity", "pressure_iterations", "pressure_tolerance")


def _simulate_scene(args):
    """``(scene, defaults, tensorboard_default)`` of ``torchsph simulate``: a built-in name or a scene file."""
    if args.scene in SCENES:
        return _build_scene(args, args.scene), dict(_SIMULATE_DEFAULTS), True
    if Path(args.scene).suffix.lower() not in (".toml", ".json"):
        raise ValueError(f"scene must be one of {sorted(SCENES)} or a .toml / .json scene file, got {args.scene!r}")
    from .scenefile import load_scene_file

    given = [k for k in _SCENE_FILE_CONFLICTS if getattr(args, k) is not None]
    if given:
        raise ValueError(f"--{given[0].replace('_', '-')} cannot be combined with a scene file; set it in {args.scene}")
    spec = load_scene_file(args.scene)
    o = spec.output
    defaults = {
        "steps": spec.steps,
        "frame_every": o.frame_every,
        "render_every": o.render_every,
        "checkpoint_every": o.checkpoint_every,
        "surface_every": o.surface_every,
        "frame_format": "both" if len(set(o.formats)) == 2 else o.formats[0],
    }
    return spec.build(dtype=_DTYPES[args.dtype], device=args.device), defaults, o.tensorboard


def _recorder_options(args, out: Path, tensorboard_default: bool):
    from .recording import RecorderOptions

    formats = ("npz", "ply") if args.frame_format == "both" else (args.frame_format,)
    off = args.no_tensorboard or (not tensorboard_default and args.tensorboard is None)
    tb = None if off else (args.tensorboard or out / "tensorboard")
    return RecorderOptions(
        formats=formats,
        render_every=args.render_every,
        render_width=args.render_width,
        tensorboard=tb,
        mesh_every=args.tensorboard_mesh_every,
        surface_every=args.surface_every,
        surface_resolution=args.surface_resolution,
    )


def _json_default(value):
    """JSON for config values that are not plain numbers: dataclasses as dicts, anything else as text."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return dataclasses.asdict(value)
    return str(value)


def _hook_states(sim) -> list:
    return [h.checkpoint_state() if hasattr(h, "checkpoint_state") else None for h in sim.state_hooks]


def cmd_simulate(args) -> int:
    from .checkpoint import load_checkpoint, save_checkpoint
    from .monitor import ProgressBar
    from .recording import FrameRecorder

    _setup(args)
    scene, defaults, tensorboard_default = _simulate_scene(args)
    for name, value in defaults.items():
        if getattr(args, name) is None:
            setattr(args, name, value)
    for name in ("steps", "frame_every", "checkpoint_every", "render_every", "surface_every"):
        if getattr(args, name) < (1 if name == "frame_every" else 0):
            raise ValueError(f"--{name.replace('_', '-')} must be >= {1 if name == 'frame_every' else 0}")
    sim = scene.simulator()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    ckpt_path = out / "checkpoint.pt"
    state = scene.state
    history: list[dict] = []
    totals = {"wall_corrections": 0, "max_speed": 0.0}
    if args.resume:
        state, extra = load_checkpoint(ckpt_path, device=args.device, sim=sim)
        if extra.get("scene") != scene.name or state.num_particles != scene.state.num_particles:
            raise ValueError(
                f"--resume: {ckpt_path} holds scene {extra.get('scene')!r} with {state.num_particles} particles, "
                f"but the command builds {scene.name!r} with {scene.state.num_particles}"
            )
        history, totals = extra["history"], extra["totals"]
        for hook, saved in zip(sim.state_hooks, extra.get("hooks", [])):
            if saved is not None:
                hook.restore_checkpoint_state(saved)
    start = state.step
    remaining = max(0, args.steps - start)
    options = _recorder_options(args, out, tensorboard_default)
    recorder = FrameRecorder(out, scene, sim, options, resume_step=start if args.resume else None)
    settings = {"scene": scene.name, "particles": scene.state.num_particles, "steps": args.steps}
    settings |= dataclasses.asdict(scene.config)
    recorder.settings(settings, ["final/density_error_mean", "final/max_speed", "final/particles_outside"])
    progress = None if args.quiet else ProgressBar(args.steps, start=start)
    clock = {"t": time.perf_counter(), "frames": 0}
    t0 = clock["t"]

    def checkpoint(state):
        extra = {"scene": scene.name, "history": history, "totals": totals, "hooks": _hook_states(sim)}
        save_checkpoint(ckpt_path, state, sim, extra)

    def on_frame(_done, state, stacked):
        sim_time = time.perf_counter() - clock["t"]
        step = state.step
        totals["wall_corrections"] += int(stacked["wall_corrections"].sum())
        totals["max_speed"] = max(totals["max_speed"], float(stacked["max_speed"].max()))
        last = {k: float(v[-1]) if v.dim() == 1 else v[-1].tolist() for k, v in stacked.items() if v.dim() in (1, 2)}
        last["step"] = step
        last["time"] = step * scene.config.dt
        last["active_particles"] = int(state.active.sum())
        history.append(last)
        recorder.frame(step, state, stacked, sim_time / max(1, len(stacked["cfl"])))
        clock["frames"] += 1
        if args.checkpoint_every and clock["frames"] % args.checkpoint_every == 0:
            checkpoint(state)
        if progress is not None:
            progress.update(step, f"density_err={last['density_error_mean']:.4f} max_speed={last['max_speed']:.2f}")
        clock["t"] = time.perf_counter()

    status = "ok"
    error = None
    try:
        state = sim.run(state, remaining, check_every=args.frame_every, callback=on_frame)
    except SimulationDiverged as exc:
        status, error = "diverged", str(exc)
        state = None
    wall = time.perf_counter() - t0
    if state is not None and args.checkpoint_every:
        checkpoint(state)
    final = history[-1] if history else {}
    animation = recorder.finish(
        {f"final/{k}": final[k] for k in ("density_error_mean", "max_speed", "particles_outside") if k in final},
        final.get("step", 0),
    )
    summary = {
        "scene": scene.name,
        "status": status,
        "error": error,
        "particles": scene.state.num_particles,
        "boundary_particles": 0 if scene.boundary is None else scene.boundary.num_particles,
        "steps": args.steps,
        "resumed_from_step": start if args.resume else None,
        "dt": scene.config.dt,
        "wall_time_s": wall,
        "steps_per_s": remaining / wall if wall > 0 else None,
        "config": dataclasses.asdict(scene.config),
        "final": history[-1] if history else None,
        "wall_corrections_total": totals["wall_corrections"],
        "max_speed_over_run": totals["max_speed"],
        "hooks": [h.summary() for h in sim.state_hooks if hasattr(h, "summary")],
        "outputs": {
            "frames": str(recorder.frames_dir),
            "renders": str(recorder.renders_dir) if args.render_every else None,
            "animation": None if animation is None else str(animation),
            "tensorboard": None if recorder.options.tensorboard is None else str(recorder.options.tensorboard),
            "checkpoint": str(ckpt_path) if args.checkpoint_every else None,
            "surfaces": str(recorder.surfaces_dir) if recorder.surfaces_dir.is_dir() else None,
        },
        "history": history,
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2, default=_json_default))
    print(f"wrote {len(history)} frames to {recorder.frames_dir} and {out / 'summary.json'}")
    if animation is not None:
        print(f"animation: {animation}")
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
        "vorticity": args.vorticity,
        "vorticity_config": None if sim.vorticity is None else dataclasses.asdict(sim.vorticity.config),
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
    p.add_argument("scene", help=f"a built-in scene ({', '.join(sorted(SCENES))}) or a .toml / SPlisHSPlasH .json file")
    p.add_argument("--steps", type=int, default=None, help="total steps (default 500, or the scene file's duration)")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--frame-every", type=int, default=None, help="steps between frames and checks (default 10)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--frame-format", default=None, choices=("npz", "ply", "both"), help="frame files (default both)")
    p.add_argument("--render-every", type=int, default=None, help="frames between PNG renders (0: none; default 1)")
    p.add_argument("--render-width", type=int, default=640, help="render width in pixels")
    p.add_argument("--tensorboard", default=None, help="TensorBoard folder (default: <out>/tensorboard)")
    p.add_argument("--no-tensorboard", action="store_true", help="write no TensorBoard events")
    p.add_argument("--tensorboard-mesh-every", type=int, default=5, help="frames between point clouds")
    p.add_argument("--checkpoint-every", type=int, default=None, help="frames per checkpoint (0: none, default 10)")
    p.add_argument("--resume", action="store_true", help="continue from <out>/checkpoint.pt up to --steps")
    p.add_argument("--surface-every", type=int, default=None, help="frames per surface mesh (3D; 0: none, default)")
    p.add_argument("--surface-resolution", type=int, default=128, help="marching-cubes nodes along the longest axis")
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
    __import__(f"{__package__}.data.generate", fromlist=["register"]).register(sub)  # torchsph generate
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
