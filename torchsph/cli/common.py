"""What several commands share: the scene flags, the scene they build, threads and devices."""

from __future__ import annotations

import argparse
import dataclasses

import torch

from ..scene.builtin import make_scene

DTYPES = {"float32": torch.float32, "float64": torch.float64}


def number_tuple(cast, sep: str):
    """argparse type: ``"33x41x33"`` / ``"1.0,0.15"`` -> a tuple of ``cast`` values."""
    return lambda s: tuple(cast(v) for v in s.split(sep))


def add_scene_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--dim", type=int, default=3, choices=(2, 3), help="spatial dimension")
    p.add_argument(
        "--particles",
        type=number_tuple(int, "x"),
        default=None,
        help="fluid block counts per axis, e.g. 33x41x33 (default: the scene's)",
    )
    p.add_argument("--spacing", type=float, default=None, help="particle spacing in m")
    p.add_argument("--dt", type=float, default=None, help="time step in s")
    p.add_argument("--viscosity", type=float, default=None, help="kinematic viscosity in m^2/s")
    p.add_argument("--pressure-iterations", type=int, default=None, help="fixed PCISPH iterations (default 3)")
    p.add_argument("--pressure-tolerance", type=float, default=None, help="tolerance mode: mean density error")
    p.add_argument("--device", default="cpu", help="torch device, e.g. cpu or cuda")
    p.add_argument("--dtype", default="float32", choices=sorted(DTYPES))
    p.add_argument("--threads", type=int, default=None, help="CPU threads (torch.set_num_threads)")
    v = p.add_argument_group("multi-level vorticity (Jang et al.)")
    v.add_argument("--vorticity", default="none", choices=("none", "multilevel"), help="vorticity confinement")
    v.add_argument("--vorticity-levels", type=int, default=None, help="grid levels n (default 3)")
    v.add_argument("--vorticity-ratio", type=int, default=None, help="cell-size / interval ratio r (default 2)")
    v.add_argument(
        "--vorticity-eps",
        type=number_tuple(float, ","),
        default=None,
        help="confinement strength per level, finest first, m/s^2 (default 1.0,0.15,0.01)",
    )
    v.add_argument("--k-deform", type=float, default=None, help="deformation threshold (default 0.15, relative)")
    v.add_argument("--vorticity-form", default=None, choices=("paper", "splishsplash"), help="confinement form")


def vorticity_config(args):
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
    from ..vorticity import VorticityConfig

    return VorticityConfig(**{k: val for k, val in flags.items() if val is not None})


def build_scene(args, name):
    kw = {"dim": args.dim, "device": args.device, "dtype": DTYPES[args.dtype]}
    if args.particles is not None:
        kw["particles"] = args.particles
    for key in ("spacing", "dt", "viscosity", "pressure_iterations", "pressure_tolerance"):
        if getattr(args, key) is not None:
            kw[key] = getattr(args, key)
    vorticity = vorticity_config(args)
    if vorticity is not None:
        kw["vorticity"] = vorticity
    return make_scene(name, **kw)


def setup(args) -> None:
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    if args.device.startswith("cuda") and not torch.cuda.is_available():
        raise SystemExit("error: --device cuda requested but torch.cuda.is_available() is False")




def json_default(value):
    """JSON for config values that are not plain numbers: dataclasses as dicts, anything else as text."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return dataclasses.asdict(value)
    return str(value)


