"""How often the walls needed the safety projection: wall corrections per built-in scene (issue 15).

Runs each built-in scene with walls (``dam_break``, ``hydrostatic_column``, ``pour``,
``stream``; 2D and 3D) at its defaults for ``--seconds`` of simulated time and prints, per
scene, the particles, the wall corrections (particles the projection of ``enforce_domain`` put
back into the tank, summed over the steps), the steps that needed any, the first such step,
the largest count still outside the tank after a step's projection, and the peak speed. A
clean run has 0 corrections.

    python benchmarks/wall_corrections.py --threads 2                       # every scene, 1 s
    python benchmarks/wall_corrections.py --scenes dam_break:2 pour:2 --seconds 1
    python benchmarks/wall_corrections.py --scenes dam_break:2 --set boundary_pressure=mirror

``--set key=value`` passes a scene argument or :class:`~torchsph.SPHConfig` field to every scene
(numbers and ``true``/``false`` are parsed; a scene refuses a spacing its default particle
counts do not fit). The default 3D scenes are large: the dam break has 44,649 particles, about
11 minutes per simulated second on 2 cores.
"""

from __future__ import annotations

import argparse
import math
import time

import torch

from torchsph.scene.builtin import make_scene

SCENES = ["dam_break:2", "hydrostatic_column:2", "pour:2", "stream:2", "dam_break:3", "pour:3", "stream:3"]


def parse_value(text: str):
    """``"0.1"`` -> 0.1, ``"3"`` -> 3, ``"true"`` -> True; other text stays a string."""
    low = text.strip().lower()
    if low in ("true", "false"):
        return low == "true"
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return text


def count_corrections(name: str, dim: int, seconds: float, overrides: dict) -> dict:
    """Run scene ``name`` in ``dim`` dimensions for ``seconds``; returns its wall-correction record."""
    scene = make_scene(name, dim=dim, **overrides)
    sim = scene.simulator()
    steps = math.ceil(seconds / scene.config.dt)
    record = {"corrections": 0, "steps_with": 0, "first": None, "outside_max": 0, "peak_speed": 0.0}

    def on_chunk(done, state, stacked):
        per_step = stacked["wall_corrections"].reshape(stacked["wall_corrections"].shape[0], -1).sum(1)
        record["corrections"] += int(per_step.sum())
        hit = torch.nonzero(per_step > 0).flatten()
        record["steps_with"] += int(hit.numel())
        if record["first"] is None and hit.numel() > 0:
            record["first"] = done - per_step.shape[0] + int(hit[0]) + 1
        record["outside_max"] = max(record["outside_max"], int(stacked["particles_outside"].max()))
        record["peak_speed"] = max(record["peak_speed"], float(stacked["max_speed"].max()))

    t0 = time.perf_counter()
    state = sim.run(scene.state, steps, check_every=10, callback=on_chunk)
    record.update(scene=f"{name} {dim}D", particles=int(state.active.sum()), steps=steps,
                  seconds=time.perf_counter() - t0)  # fmt: skip
    return record


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenes", nargs="+", default=SCENES, metavar="NAME:DIM")
    p.add_argument("--seconds", type=float, default=1.0, help="simulated time per scene (s)")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--set", action="append", default=[], metavar="key=value")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    overrides = {}
    for item in args.set:
        key, sep, value = item.partition("=")
        if not sep or not key:
            p.error(f"--set takes key=value, got {item!r}")
        overrides[key.strip()] = parse_value(value)
    print(f"{'scene':<22} {'particles':>9} {'steps':>6} {'corrections':>11} {'steps with':>10} {'first':>6} "
          f"{'outside':>11} {'peak m/s':>8} {'wall s':>7}")  # fmt: skip
    dirty = 0
    for item in args.scenes:
        name, _, dim = item.partition(":")
        r = count_corrections(name, int(dim or 3), args.seconds, overrides)
        dirty += r["corrections"] > 0
        print(f"{r['scene']:<22} {r['particles']:>9} {r['steps']:>6} {r['corrections']:>11} {r['steps_with']:>10} "
              f"{r['first'] or '-':>6} {r['outside_max']:>11} {r['peak_speed']:>8.2f} {r['seconds']:>7.1f}",
              flush=True)  # fmt: skip
    print(f"{dirty} of {len(args.scenes)} scenes needed the projection" + (f" ({overrides})" if overrides else ""))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
