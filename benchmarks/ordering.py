"""What the particles' memory order costs the step: lattice order, cell order and random order.

    python benchmarks/ordering.py --threads 2 --settle 500 --rounds 6

Runs the reference dam break (44,649 particles, plain PCISPH) for ``--settle`` steps, so the
particles have moved away from their initial lattice order, then times one step of the same
state in three memory orders, alternated round by round (median of ``--rounds``):

* ``as run``: the order the scene was built in (lattice order at step 0);
* ``cell order``: sorted by the flat key of support-radius cells (what a reordering step,
  issue 12, would keep the particles in);
* ``random order``: a random permutation (the worst case: inputs in no spatial order).

The physics is the same in all three (a permutation of the particles); only the memory
locality of the neighbour gathers differs. Also prints each order's mean ``|i - j|`` over the
fluid neighbour pairs (a locality measure). One line per order on stdout.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

import torchsph


def permuted(state, perm: torch.Tensor):
    """``state`` with its particles in the order ``perm`` ``(N,)`` (single scene, no vorticity)."""
    return state.replace(
        positions=state.positions[perm].contiguous(),
        velocities=state.velocities[perm].contiguous(),
        masses=state.masses[perm].contiguous(),
        particle_type=state.particle_type[perm],
        active=state.active[perm],
    )


def cell_order(positions: torch.Tensor, cell: float) -> torch.Tensor:
    """The permutation ``(N,)`` that sorts ``positions`` ``(N, dim)`` by flat cell key (cells of ``cell`` m)."""
    c = torch.floor(positions / cell).long()
    c = c - c.min(0).values
    key = c[:, 0]
    for a in range(1, c.shape[1]):
        key = key * (int(c[:, a].max()) + 1) + c[:, a]
    return torch.argsort(key, stable=True)


def pair_spread(sim, state) -> float:
    """Mean ``|i - j|`` over the fluid neighbour pairs of ``state``."""
    table, _ = sim._tables(state)
    i = torch.arange(state.num_particles)[:, None].expand_as(table.index)
    real = torch.arange(table.index.shape[1])[None] < table.count[:, None]
    return float((table.index[real].long() - i[real]).abs().double().mean())


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--settle", type=int, default=500, help="steps run before the timing (default 500 = 1 s)")
    p.add_argument("--rounds", type=int, default=6)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    scene = torchsph.dam_break()
    sim = scene.simulator(track_enstrophy=False)
    state = sim.run(scene.state, args.settle, check_every=50)
    g = torch.Generator().manual_seed(args.seed)
    orders = {
        "as run": state,
        "cell order": permuted(state, cell_order(state.positions, sim.config.support_radius)),
        "random order": permuted(state, torch.randperm(state.num_particles, generator=g)),
    }
    times = {name: [] for name in orders}
    for s in orders.values():  # warm-up
        sim(s)
    for _ in range(args.rounds):
        for name, s in orders.items():
            t0 = time.perf_counter()
            sim(s)
            times[name].append(time.perf_counter() - t0)
    base = statistics.median(times["as run"])
    print(f"dam break, {state.num_particles:,} particles after {args.settle} steps, {args.threads} threads, "
          f"median of {args.rounds} alternated rounds")
    for name, s in orders.items():
        t = statistics.median(times[name])
        print(f"{name:>13}: step {t:.3f} s ({t / base:.3f}x as run), mean |i - j| over fluid pairs "
              f"{pair_spread(sim, s):,.0f}")


if __name__ == "__main__":
    main()
