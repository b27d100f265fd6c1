"""Self-check of the fused SPH pair sums on one device against the pure-torch reference.

On a device whose compiled kernels this project's CI cannot run (CUDA), the fused sums of
:mod:`torchsph.sph.pairsum` run by default only after :func:`check_pair_sums` found them equal
to the reference there; :func:`torchsph.ops.backends.kernels_checked` runs it once per kernel
build and GPU model and records the outcome in the cache.

The check: two small random scenes on the device (3D, two batched scenes with 15 % inactive
particles; 2D, periodic on both axes), each with a fluid table and a boundary table from the
pure-torch neighbour search. The positions the sums see are the table's, moved by a tenth of
the support radius (as the PCISPH prediction does), so some slots lie beyond ``h``. Every
fused sum is compared in float64 (its values, and the gradients of a random projection of them
with respect to every differentiable input) and in float32 (values). It takes about a second.
"""

from __future__ import annotations

import torch

from ..ops import backends
from ..spatial import PeriodicBox, find_neighbors
from . import pairsum
from .context import pair_geometry
from .kernels import poly6, spiky_constant, spiky_from_squared

#: Support radius of the check scenes in m (positions are of order 0.1-1 m).
H = 0.1


def _scene(dim: int, device: torch.device, dtype: torch.dtype, n: int = 500, seed: int = 0) -> dict:
    """Positions, tables, box and per-particle values of one check scene (module docstring)."""
    g = torch.Generator().manual_seed(seed)
    side = (n * 0.059**3) ** (1.0 / 3.0) if dim == 3 else (n * 0.046**2) ** 0.5  # about 20 / 15 neighbours
    x = torch.rand(n, dim, generator=g, dtype=torch.float64) * side
    active = torch.rand(n, generator=g) > 0.15
    box = PeriodicBox((0.0,) * dim, (side,) * dim, (True,) * dim) if dim == 2 else None
    batch = (torch.rand(n, generator=g) > 0.5).long() if dim == 3 else None
    table = find_neighbors(x, x, H, 64, 256, backend="torch", query_batch=batch, source_batch=batch,
                           query_active=active, source_active=active, box=box)  # fmt: skip
    x = x + 0.01 * torch.randn(n, dim, generator=g, dtype=torch.float64)
    if box is not None:
        x = box.wrap(x)
    xb = torch.rand(n // 2, dim, generator=g, dtype=torch.float64) * side
    btable = find_neighbors(x, xb, H, 48, 256, backend="torch", query_active=active, box=box)
    to = {"device": device, "dtype": dtype}
    values = {
        "mass": 0.5 + torch.rand(n, generator=g, dtype=torch.float64),
        "q": torch.rand(n, generator=g, dtype=torch.float64) - 0.2,
        "v": torch.randn(n, dim, generator=g, dtype=torch.float64),
        "vol": 0.5 + torch.rand(n, generator=g, dtype=torch.float64),
    }
    return {
        "x": x.to(**to), "xb": xb.to(**to), "mb": (0.5 + torch.rand(n // 2, generator=g, dtype=torch.float64)).to(**to),
        "box": box, "table": table.to(device), "btable": btable.to(device),
        "values": {k: t.to(**to) for k, t in values.items()},
    }  # fmt: skip


def _cases(s: dict, x: torch.Tensor, v: dict):
    """name -> (differentiable inputs, f() returning (sum, its PairGeometry)) for one scene."""
    dim = x.shape[1]
    w_dx = 0.3 * spiky_constant(H, dim) * H**3

    def fluid(fn, *args):
        return lambda: (lambda p: (fn(p, *args), p))(pair_geometry(x, x, s["table"], H, s["box"]))

    def bound(fn, *args):
        return lambda: (lambda p: (fn(p, *args), p))(pair_geometry(x, s["xb"], s["btable"], H, s["box"]))

    def displacement(p, w):
        d, total = pairsum.weighted_displacement_sum(p, w)
        return torch.cat([d, total[:, None]], 1)

    return {
        "density_fluid (spiky)": (("x", "mass"), fluid(pairsum.density_sum, v["mass"], spiky_from_squared)),
        "density_fluid (poly6)": (("x", "mass"), fluid(pairsum.density_sum, v["mass"], poly6)),
        "density_boundary": (("x",), bound(pairsum.density_sum, s["mb"], spiky_from_squared)),
        "viscosity": (("x", "v", "vol"), fluid(pairsum.viscosity_sum, v["v"], v["vol"])),
        "pressure_fluid": (("x", "mass", "q"), fluid(pairsum.pressure_sum, v["q"], v["mass"], v["q"])),
        "pressure_boundary": (("x", "q"), bound(pairsum.pressure_sum, v["q"], s["mb"])),
        "concentration_gradient": (("x", "vol"), fluid(pairsum.concentration_gradient_sum, v["vol"], w_dx, 0.2, 4)),
        "field_gradient": (("x", "vol", "v"), fluid(pairsum.gradient_outer_sum, v["vol"], v["v"])),
        "weighted_displacement": (("x", "vol"), fluid(displacement, v["vol"])),
        "kernel_gradient": (("x", "vol"), fluid(pairsum.kernel_gradient_sum, v["vol"])),
    }


def _evaluate(s: dict, name: str, which: str, gradients: bool, weight: torch.Tensor | torch.Generator):
    """``(sum, gradients of (sum * weight).sum() or (), fused ran, weight)`` of case ``name`` run
    by ``which``; a generator as ``weight`` draws a standard normal one of the sum's shape."""
    v = {k: t.clone().requires_grad_(gradients) for k, t in s["values"].items()}
    x = s["x"].clone().requires_grad_(gradients)
    wrt, fn = _cases(s, x, v)[name]
    with pairsum.implementation(which), torch.set_grad_enabled(gradients):
        out, pairs = fn()
    fused_ran = not {"x_ij", "r", "r2", "grad_w"} & set(vars(pairs))
    if isinstance(weight, torch.Generator):
        weight = torch.randn(out.shape, generator=weight, dtype=torch.float64).to(out)
    if not gradients:
        return out.detach(), (), fused_ran, weight
    inputs = [x if k == "x" else v[k] for k in wrt]
    grads = torch.autograd.grad((out * weight).sum(), inputs)
    return out.detach(), tuple(zip(wrt, grads)), fused_ran, weight


def check_pair_sums(device: torch.device | str) -> list[str]:
    """Compare every fused pair sum with the reference on ``device`` (module docstring).

    Returns one line per difference beyond :data:`torchsph.ops.backends.CHECK_TOLERANCES` (empty
    when all agree), naming the sum, the scene, the dtype and the output or input gradient that
    differs; a sum that did not run fused (no compiled kernel for this device) is a difference too.
    """
    return backends.check_dtypes_and_dims(device, (3, 2), _check_scene)


def _check_scene(device: torch.device, dtype: torch.dtype, gradients: bool, dim: int) -> list[str]:
    """The differences of every fused sum on one check scene."""
    s = _scene(dim, device, dtype)
    where = f"{dim}D{' periodic' if s['box'] is not None else ''} {str(dtype).replace('torch.', '')}"
    g = torch.Generator().manual_seed(5)
    found = []
    for name in _cases(s, s["x"], s["values"]):
        ref, ref_grads, _, weight = _evaluate(s, name, "reference", gradients, g)
        got, got_grads, fused_ran, _ = _evaluate(s, name, "fused", gradients, weight)
        if not fused_ran:
            found.append(f"{name} ({where}): the fused op did not run on {device}")
            continue
        found += backends.check_lines(f"{name} ({where})", got, ref, got_grads, ref_grads)
    return found


backends.register_check(pairsum.CHECK_FAMILY, check_pair_sums)
