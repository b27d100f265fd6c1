"""Fused pair sums (torchsph.ops.pairs) vs the pure-torch reference sums, in the full step.

1. Time of one ``Simulator`` step of the reference dam break (44,649 particles, default
   config: PCISPH, 3 iterations), modes alternated round by round, median after warm-up:
   * ``fused``: the default (compiled neighbour search, fused pair sums);
   * ``reference sums``: compiled neighbour search, the torch reference pair sums
     (``torchsph.sph.pairsum.fused_available`` patched to ``False`` in this process);
   * ``all torch``: ``TORCHSPH_NEIGHBOR_BACKEND=torch`` (torch search and sums).
2. Bytes saved for backward (saved-tensor hooks, each storage counted once) per particle
   per step of a short differentiable rollout (positions require grad) of the 6,069-particle
   dam break (17 x 21 x 17), fused vs reference sums; then the backward runs.

    python benchmarks/pairs.py --threads 2 --rounds 5
    python benchmarks/pairs.py --threads 2 --rounds 3 --skip-torch --rollout 5
"""

from __future__ import annotations

import argparse
import contextlib
import os
import statistics
import time

import torch

from torchsph.ops import backends
from torchsph.scene.builtin import dam_break
from torchsph.sph import pairsum


@contextlib.contextmanager
def mode(name: str):
    """Run the block under pair-sum mode ``name`` (see the module docstring)."""
    old_env = os.environ.get(backends.BACKEND_ENV)
    old_fn = pairsum.fused_available
    try:
        if name == "reference sums":
            pairsum.fused_available = lambda *args, **kwargs: False
        elif name == "all torch":
            os.environ[backends.BACKEND_ENV] = "torch"
        yield
    finally:
        pairsum.fused_available = old_fn
        if old_env is None:
            os.environ.pop(backends.BACKEND_ENV, None)
        else:
            os.environ[backends.BACKEND_ENV] = old_env


def step_times(modes, rounds: int, warmup: int) -> dict[str, list[float]]:
    """Seconds per step of the 44,649 dam break for each mode, ``rounds`` alternated rounds."""
    scene = dam_break()
    sim = scene.simulator()
    state = scene.state
    sim.fit_capacities(state)
    times = {m: [] for m in modes}
    with torch.no_grad():
        for m in modes:
            with mode(m):
                for _ in range(warmup):
                    sim(state)
        for _ in range(rounds):
            for m in modes:
                with mode(m):
                    t0 = time.perf_counter()
                    sim(state)
                    times[m].append(time.perf_counter() - t0)
    return times


def saved_bytes(mode_name: str, steps: int) -> tuple[float, int, float]:
    """(bytes saved per particle per step, particles, backward seconds) of a ``steps``-step rollout."""
    scene = dam_break(particles=(17, 21, 17))
    sim = scene.simulator()
    state = scene.state
    sim.fit_capacities(state)
    storages: dict[int, int] = {}

    def pack(t):
        s = t.untyped_storage()
        storages[s.data_ptr()] = max(storages.get(s.data_ptr(), 0), s.nbytes())
        return t

    with mode(mode_name):
        x0 = state.positions.clone().requires_grad_(True)
        st = state.replace(positions=x0)
        with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
            for _ in range(steps):
                st, _ = sim(st)
        loss = (st.positions * st.positions).sum() + (st.velocities * st.velocities).sum()
        t0 = time.perf_counter()
        loss.backward()
        backward_s = time.perf_counter() - t0
    assert x0.grad is not None and torch.isfinite(x0.grad).all()
    n = state.positions.shape[0]
    return sum(storages.values()) / (n * steps), n, backward_s


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--warmup", type=int, default=1)
    p.add_argument("--rollout", type=int, default=5, help="steps of the saved-bytes rollout (0: skip)")
    p.add_argument("--skip-torch", action="store_true", help="leave out the all-torch mode")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    if backends.backend_for(torch.device("cpu")) != "compiled":
        raise SystemExit("the compiled kernels are not available: nothing to compare")
    modes = ["fused", "reference sums"] + ([] if args.skip_torch else ["all torch"])
    times = step_times(modes, args.rounds, args.warmup)
    base = statistics.median(times["fused"])
    print(f"44,649-particle dam break, one Simulator step, {args.threads} threads, median of {args.rounds}")
    print(f"{'mode':<16} {'s/step':>8} {'steps/s':>8} {'vs fused':>9}")
    for m in modes:
        t = statistics.median(times[m])
        print(f"{m:<16} {t:8.3f} {1 / t:8.2f} {t / base:8.2f}x")
    if args.rollout > 0:
        print(f"\nsaved for backward, {args.rollout}-step rollout, positions require grad")
        print(f"{'mode':<16} {'particles':>9} {'bytes/particle/step':>20} {'backward s':>11}")
        for m in ("fused", "reference sums"):
            per, n, bw = saved_bytes(m, args.rollout)
            print(f"{m:<16} {n:9d} {per:20.0f} {bw:11.2f}")


if __name__ == "__main__":
    main()
