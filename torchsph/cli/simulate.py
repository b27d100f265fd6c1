"""``torchsph simulate``: run a scene and write frames, renders, checkpoints and a summary."""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from pathlib import Path

from ..errors import SimulationDiverged
from ..scene.builtin import SCENES
from .common import DTYPES, add_scene_args, build_scene, json_default, setup

#: ``torchsph simulate`` defaults for built-in scenes (scene files bring their own).
_SIMULATE_DEFAULTS = {
    "steps": 500, "frame_every": 10, "render_every": 1, "checkpoint_every": 10, "frame_format": "both",
    "surface_every": 0,
}  # fmt: skip
_SCENE_FILE_CONFLICTS = ("particles", "spacing", "dt", "viscosity", "pressure_iterations", "pressure_tolerance")


def _simulate_scene(args):
    """``(scene, defaults, tensorboard_default)`` of ``torchsph simulate``: a built-in name or a scene file."""
    if args.scene in SCENES:
        return build_scene(args, args.scene), dict(_SIMULATE_DEFAULTS), True
    if Path(args.scene).suffix.lower() not in (".toml", ".json"):
        raise ValueError(f"scene must be one of {sorted(SCENES)} or a .toml / .json scene file, got {args.scene!r}")
    from ..scene.file import load_scene_file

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
    return spec.build(dtype=DTYPES[args.dtype], device=args.device), defaults, o.tensorboard


def _recorder_options(args, out: Path, tensorboard_default: bool):
    from ..io.recording import RecorderOptions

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


def _hook_states(sim) -> list:
    return [h.checkpoint_state() if hasattr(h, "checkpoint_state") else None for h in sim.state_hooks]


def cmd_simulate(args) -> int:
    from ..io.checkpoint import load_checkpoint, save_checkpoint
    from ..io.monitor import ProgressBar
    from ..io.recording import FrameRecorder

    setup(args)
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
    (out / "summary.json").write_text(json.dumps(summary, indent=2, default=json_default))
    print(f"wrote {len(history)} frames to {recorder.frames_dir} and {out / 'summary.json'}")
    if animation is not None:
        print(f"animation: {animation}")
    if state is None:
        print(f"error: {error}", file=sys.stderr)
        return 2
    return 0



def register(sub) -> None:
    """Add the ``simulate`` command."""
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
    add_scene_args(p)
    p.set_defaults(fn=cmd_simulate)
