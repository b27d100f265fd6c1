"""Neighbour-table build time: pure torch vs the compiled kernel (median of runs, with warm-up).

The clouds are the dam-break block (spacing 0.05 m, radius 0.1 m) scaled to the requested
particle counts, with a small jitter so that no point sits exactly on a cell face.

    python benchmarks/neighbors.py --threads 2 --sizes 44649 180000 720000 --json
    python benchmarks/neighbors.py --device cuda --sizes 44649 1000000
    python benchmarks/neighbors.py --threads 2 --boundary   # + fluid-vs-wall: per-step hashing vs hashed once
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import statistics
import time

import torch

from torchsph.spatial.hashing import SortedCellTable
from torchsph.spatial.search import find_neighbors, query_cell_table


def block(n: int, device, spacing=0.05) -> torch.Tensor:
    """About ``n`` lattice points in a 33 : 41 : 33 block, trimmed to exactly ``n``."""
    s = (n / (33 * 41 * 33)) ** (1 / 3)
    counts = [math.ceil(33 * s), math.ceil(41 * s), math.ceil(33 * s)]
    axes = [(torch.arange(c, dtype=torch.float32) + 0.5) * spacing for c in counts]
    x = torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)[:n]
    g = torch.Generator().manual_seed(0)
    x = x + 0.002 * (torch.rand(x.shape, generator=g) - 0.5)
    return x.to(device)


def median_time(fn, repeats, warmup, device):
    """Median wall time of ``fn()`` in s after ``warmup`` calls; returns ``(time, last result)``."""
    sync = torch.cuda.synchronize if torch.device(device).type == "cuda" else (lambda: None)
    out = None
    for _ in range(warmup):
        out = fn()
    times = []
    for _ in range(repeats):
        sync()
        t0 = time.perf_counter()
        out = fn()
        sync()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), out


def time_backend(x, backend, repeats, warmup, capacity=64, candidates=640):
    t, table = median_time(lambda: find_neighbors(x, x, 0.1, capacity, candidates, backend=backend), repeats,
                           max(1, warmup), x.device)  # fmt: skip
    assert not bool(table.overflow)
    return t, table


def boundary_rows(args) -> list[dict]:
    """Reference dam break: 44,649 fluid particles against its wall particles, per backend:
    the sources hashed on every call (``find_neighbors``) vs hashed once (``query_cell_table``)."""
    import torchsph

    scene = torchsph.dam_break(device=args.device)
    x, walls = scene.state.positions, scene.boundary.positions
    h = scene.config.support_radius
    rows = []
    for backend in ("compiled", "torch"):
        repeats = args.repeats if backend == "compiled" else args.torch_repeats
        dynamic = functools.partial(find_neighbors, x, walls, h, 64, 640, backend=backend)
        t_dyn, a = median_time(dynamic, repeats, 1, args.device)
        t_build, table = median_time(functools.partial(SortedCellTable.build, walls, h), 1, 0, args.device)
        static = functools.partial(query_cell_table, table, x, 64, 640, backend=backend)
        t_static, b = median_time(static, repeats, 1, args.device)
        same = torch.equal(a.index, b.index) and torch.equal(a.count, b.count)
        rows.append(
            {
                "boundary_particles": walls.shape[0],
                "fluid_particles": x.shape[0],
                "backend": backend,
                "hashed_every_call_ms": 1e3 * t_dyn,
                "hashed_once_query_ms": 1e3 * t_static,
                "one_time_build_ms": 1e3 * t_build,
                "identical_tables": same,
            }
        )
    return rows


def main():
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--sizes", type=int, nargs="+", default=[44649, 180000, 720000])
    p.add_argument("--device", default="cpu")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--warmup", type=int, default=1)
    p.add_argument("--torch-repeats", type=int, default=3, help="repeats for the (slow) pure-torch path")
    p.add_argument("--torch-max", type=int, default=10**9, help="skip pure torch above this many particles")
    p.add_argument("--json", action="store_true")
    p.add_argument("--boundary", action="store_true", help="also time the dam break's fluid-vs-wall search")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    rows = []
    for n in args.sizes:
        x = block(n, args.device)
        t_c, tab_c = time_backend(x, "compiled", args.repeats, args.warmup)
        if n <= args.torch_max:
            t_t, tab_t = time_backend(x, "torch", args.torch_repeats, args.warmup)
            same = torch.equal(tab_c.index, tab_t.index) and torch.equal(tab_c.count, tab_t.count)
        else:
            t_t, same = float("nan"), None
        rows.append(
            {
                "particles": n,
                "device": args.device,
                "threads": torch.get_num_threads(),
                "compiled_ms": 1e3 * t_c,
                "torch_ms": 1e3 * t_t,
                "speedup": t_t / t_c,
                "identical_tables": same,
            }
        )
        if not args.json:
            r = rows[-1]
            print(
                f"{n:>9} particles  compiled {r['compiled_ms']:9.2f} ms  torch {r['torch_ms']:9.1f} ms  "
                f"x{r['speedup']:.1f}  identical={same}",
                flush=True,
            )
    if args.boundary:
        for r in boundary_rows(args):
            rows.append(r)
            if not args.json:
                print(
                    f"walls {r['boundary_particles']} vs fluid {r['fluid_particles']} ({r['backend']}): hashed every "
                    f"call {r['hashed_every_call_ms']:.2f} ms, hashed once {r['hashed_once_query_ms']:.2f} ms "
                    f"(+{r['one_time_build_ms']:.1f} ms once)  identical={r['identical_tables']}",
                    flush=True,
                )
    if args.json:
        print(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
