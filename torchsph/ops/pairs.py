"""Fused SPH pair sums as custom ops (``torch.library``): ``torchsph::density_fluid`` and friends.

Each op is one sum over the rows of a neighbour table: the compiled kernel
(``torchsph/csrc/pairs/``: C++ on CPU tensors, CUDA on CUDA tensors; the per-row code is
shared in ``sph_kernels.h``) loops over each row to ``min(count, K)``, computes the
displacement (minimum image on periodic axes), the distance and the kernel values in
registers and stores nothing per pair. Every op has a fake (meta) implementation, and an
analytic backward that is itself a custom op over the same rows: deterministic, no atomics.
Autograd saves the inputs only (positions, per-particle values and the table): O(N) besides
the table the caller already holds.

The pure-torch references are :mod:`torchsph.sph.pairsum`, which also decides when these
ops run (through :mod:`torchsph.ops.backends`). The kernel normalisations are arguments
(the caller takes them from :mod:`torchsph.sph.kernels`), so this layer knows the kernel
shapes but no SPH configuration.

Common arguments (units follow the inputs; SI in the simulator):
    x: ``(N, dim)`` positions in m, float32 or float64, ``dim`` 2 or 3 (queries; for the
        ``*_fluid`` ops, viscosity and the concentration gradient also the sources).
    x_boundary: ``(Nb, dim)`` static source positions in m (``*_boundary`` ops).
    index: ``(N, K)`` int64 neighbour indices into the sources, padded with the number of
        sources (:class:`torchsph.spatial.NeighborTable`).
    count: ``(N,)`` int64 true neighbour counts; slots ``>= min(count, K)`` are ignored.
    h: support radius in m.
    periods: ``dim`` periods in m (``PeriodicBox.lengths``; 0 = open axis).

Symmetry: the backward of the fluid ops (queries = sources) uses that ``j`` is in row ``i``
exactly when ``i`` is in row ``j``, as in every fluid-fluid table of a search with the same
active set for queries and sources (an overflowed table, which must be rebuilt anyway, is
not). Their forward needs no symmetry.

Boundary ops: the boundary positions and masses are static buffers; their gradients are not
supported (the backward raises when they are requested; :mod:`torchsph.sph.pairsum` runs the
torch reference instead when they require grad). Double backward is not supported.
"""

from __future__ import annotations

import torch
from torch import Tensor

from . import backends

# Op codes of sph_kernels.h.
DENSITY_FLUID, DENSITY_BOUNDARY, VISCOSITY, PRESSURE_FLUID, PRESSURE_BOUNDARY, SHIFTING = 0, 1, 2, 3, 4, 5
BACKWARD = 10
#: Density kernels by code: the spiky value from squared distances, and poly6.
DENSITY_KERNEL_CODES = {"spiky": 0, "poly6": 1}


def _params(
    h: float,
    c_density: float = 0.0,
    c_spiky: float = 0.0,
    c_visc: float = 0.0,
    kernel: int = 0,
    w_dx: float = 1.0,
    tensile_r: float = 0.0,
    tensile_n: int = 0,
) -> list[float]:
    h = float(h)
    return [h, h * h, float(c_density), float(c_spiky), float(c_visc), float(kernel), float(w_dx), float(tensile_r),
            float(tensile_n)]  # fmt: skip


def _launch(op: int, xq: Tensor, xs: Tensor, index: Tensor, count: Tensor, params: list[float], periods, **values):
    """Run op ``op`` of the compiled extension for ``xq``'s device; returns its list of outputs."""
    ext = backends.extension_for(xq.device)
    if ext is None:
        raise RuntimeError(
            f"the compiled pair kernels are not available on {xq.device.type} (torchsph.ops.backends.backend_for "
            "says why); torchsph.sph.pairsum falls back to the pure-torch sums"
        )
    lib = getattr(torch.ops, ext.__name__)
    args = (
        op,
        xq,
        xs,
        index,
        count,
        values.get("m"),
        values.get("q"),
        values.get("v"),
        values.get("vol"),
        values.get("g"),
        params,
        [float(p) for p in periods],
    )
    if xq.device.type == "cpu":
        return lib.pair_sum_cpu(*args)
    with torch.cuda.device(xq.device):
        return lib.pair_sum_cuda(*args, torch.cuda.current_stream().cuda_stream)


def _vec(x: Tensor) -> Tensor:
    return x.new_empty(x.shape)


def _scalar(x: Tensor) -> Tensor:
    return x.new_empty(x.shape[:1])


def _no_boundary_grad(ctx, name: str, *positions: int) -> None:
    if any(ctx.needs_input_grad[p] for p in positions):
        raise NotImplementedError(
            f"torchsph::{name}: gradients with respect to the boundary positions or masses are not supported "
            "(static buffers); torchsph.sph.pairsum uses the torch reference when they require grad"
        )


# ---------------------------------------------------------------------------- density


@torch.library.custom_op("torchsph::density_fluid", mutates_args=())
def density_fluid(
    x: Tensor, index: Tensor, count: Tensor, mass: Tensor, h: float, kernel: int, c_kernel: float, periods: list[float]
) -> Tensor:
    """``(N,)`` ``rho_i = sum_j m_j W(r_ij)`` in kg/m^dim, sources = queries (self included in the table).

    ``mass``: ``(N,)`` kg; ``kernel``: :data:`DENSITY_KERNEL_CODES` (0 spiky ``c (h - r)^3``,
    1 poly6 ``c (h^2 - r^2)^3``); ``c_kernel``: its normalisation (``spiky_constant`` or
    ``poly6_constant`` of :mod:`torchsph.sph.kernels`). Differentiable in ``x`` and ``mass``.
    """
    p = _params(h, c_density=c_kernel, kernel=kernel)
    return _launch(DENSITY_FLUID, x, x, index, count, p, periods, m=mass)[0]


@density_fluid.register_fake
def _(x, index, count, mass, h, kernel, c_kernel, periods):
    return _scalar(x)


@torch.library.custom_op("torchsph::density_fluid_backward", mutates_args=())
def density_fluid_backward(
    grad: Tensor,
    x: Tensor,
    index: Tensor,
    count: Tensor,
    mass: Tensor,
    h: float,
    kernel: int,
    c_kernel: float,
    periods: list[float],
) -> tuple[Tensor, Tensor]:
    """``(grad_x (N, dim), grad_mass (N,))`` of ``sum_i grad_i rho_i`` (``grad``: ``(N,)``)."""
    p = _params(h, c_density=c_kernel, kernel=kernel)
    gx, gm = _launch(DENSITY_FLUID + BACKWARD, x, x, index, count, p, periods, m=mass, g=grad)
    return gx, gm


@density_fluid_backward.register_fake
def _(grad, x, index, count, mass, h, kernel, c_kernel, periods):
    return _vec(x), _scalar(x)


def _density_fluid_setup(ctx, inputs, output):
    x, index, count, mass, h, kernel, c_kernel, periods = inputs
    ctx.save_for_backward(x, index, count, mass)
    ctx.args = (h, kernel, c_kernel, periods)


def _density_fluid_grad(ctx, grad):
    x, index, count, mass = ctx.saved_tensors
    gx, gm = density_fluid_backward(grad, x, index, count, mass, *ctx.args)
    return gx, None, None, gm, None, None, None, None


density_fluid.register_autograd(_density_fluid_grad, setup_context=_density_fluid_setup)


@torch.library.custom_op("torchsph::density_boundary", mutates_args=())
def density_boundary(
    x: Tensor,
    x_boundary: Tensor,
    index: Tensor,
    count: Tensor,
    boundary_mass: Tensor,
    h: float,
    kernel: int,
    c_kernel: float,
    periods: list[float],
) -> Tensor:
    """``(N,)`` ``sum_b Psi_b W(r_ib)`` in kg/m^dim over static sources ``x_boundary`` ``(Nb, dim)``.

    ``boundary_mass``: ``(Nb,)`` Akinci ``Psi_b`` in kg; ``kernel``, ``c_kernel`` as
    :func:`density_fluid`. Differentiable in ``x`` only (see the module docstring).
    """
    p = _params(h, c_density=c_kernel, kernel=kernel)
    return _launch(DENSITY_BOUNDARY, x, x_boundary, index, count, p, periods, m=boundary_mass)[0]


@density_boundary.register_fake
def _(x, x_boundary, index, count, boundary_mass, h, kernel, c_kernel, periods):
    return _scalar(x)


@torch.library.custom_op("torchsph::density_boundary_backward", mutates_args=())
def density_boundary_backward(
    grad: Tensor,
    x: Tensor,
    x_boundary: Tensor,
    index: Tensor,
    count: Tensor,
    boundary_mass: Tensor,
    h: float,
    kernel: int,
    c_kernel: float,
    periods: list[float],
) -> Tensor:
    """``grad_x`` ``(N, dim)`` of ``sum_i grad_i rho_i`` for :func:`density_boundary`."""
    p = _params(h, c_density=c_kernel, kernel=kernel)
    return _launch(DENSITY_BOUNDARY + BACKWARD, x, x_boundary, index, count, p, periods, m=boundary_mass, g=grad)[0]


@density_boundary_backward.register_fake
def _(grad, x, x_boundary, index, count, boundary_mass, h, kernel, c_kernel, periods):
    return _vec(x)


def _density_boundary_setup(ctx, inputs, output):
    x, x_boundary, index, count, boundary_mass, h, kernel, c_kernel, periods = inputs
    ctx.save_for_backward(x, x_boundary, index, count, boundary_mass)
    ctx.args = (h, kernel, c_kernel, periods)


def _density_boundary_grad(ctx, grad):
    _no_boundary_grad(ctx, "density_boundary", 1, 4)
    x, xb, index, count, mb = ctx.saved_tensors
    gx = density_boundary_backward(grad, x, xb, index, count, mb, *ctx.args) if ctx.needs_input_grad[0] else None
    return gx, None, None, None, None, None, None, None, None


density_boundary.register_autograd(_density_boundary_grad, setup_context=_density_boundary_setup)


# -------------------------------------------------------------------------- viscosity


@torch.library.custom_op("torchsph::viscosity", mutates_args=())
def viscosity(
    x: Tensor, index: Tensor, count: Tensor, velocity: Tensor, volume: Tensor, h: float, c_visc: float,
    periods: list[float],
) -> Tensor:  # fmt: skip
    """``(N, dim)`` ``sum_j V_j (v_j - v_i) c_v (h - r_ij)`` in 1/s (times ``nu``: m/s^2).

    ``velocity``: ``(N, dim)`` m/s; ``volume``: ``(N,)`` ``m / rho`` in m^dim; ``c_visc``:
    ``viscosity_laplacian_constant``. Differentiable in ``x``, ``velocity`` and ``volume``.
    """
    p = _params(h, c_visc=c_visc)
    return _launch(VISCOSITY, x, x, index, count, p, periods, v=velocity, vol=volume)[0]


@viscosity.register_fake
def _(x, index, count, velocity, volume, h, c_visc, periods):
    return _vec(x)


@torch.library.custom_op("torchsph::viscosity_backward", mutates_args=())
def viscosity_backward(
    grad: Tensor, x: Tensor, index: Tensor, count: Tensor, velocity: Tensor, volume: Tensor, h: float,
    c_visc: float, periods: list[float],
) -> tuple[Tensor, Tensor, Tensor]:  # fmt: skip
    """``(grad_x (N, dim), grad_velocity (N, dim), grad_volume (N,))`` for :func:`viscosity`."""
    p = _params(h, c_visc=c_visc)
    gx, gv, gvol = _launch(VISCOSITY + BACKWARD, x, x, index, count, p, periods, v=velocity, vol=volume, g=grad)
    return gx, gv, gvol


@viscosity_backward.register_fake
def _(grad, x, index, count, velocity, volume, h, c_visc, periods):
    return _vec(x), _vec(x), _scalar(x)


def _viscosity_setup(ctx, inputs, output):
    x, index, count, velocity, volume, h, c_visc, periods = inputs
    ctx.save_for_backward(x, index, count, velocity, volume)
    ctx.args = (h, c_visc, periods)


def _viscosity_grad(ctx, grad):
    x, index, count, velocity, volume = ctx.saved_tensors
    gx, gv, gvol = viscosity_backward(grad, x, index, count, velocity, volume, *ctx.args)
    return gx, None, None, gv, gvol, None, None, None


viscosity.register_autograd(_viscosity_grad, setup_context=_viscosity_setup)


# --------------------------------------------------------------------------- pressure


@torch.library.custom_op("torchsph::pressure_fluid", mutates_args=())
def pressure_fluid(
    x: Tensor, index: Tensor, count: Tensor, mass: Tensor, q: Tensor, h: float, c_spiky: float, periods: list[float]
) -> Tensor:
    """``(N, dim)`` ``-sum_j m_j (q_i + q_j) grad_i W_ij`` in m/s^2 (spiky gradient), sources = queries.

    ``mass``: ``(N,)`` kg; ``q``: ``(N,)`` ``p / rho^2``; ``c_spiky``: ``spiky_constant``.
    Differentiable in ``x``, ``mass`` and ``q``.
    """
    p = _params(h, c_spiky=c_spiky)
    return _launch(PRESSURE_FLUID, x, x, index, count, p, periods, m=mass, q=q)[0]


@pressure_fluid.register_fake
def _(x, index, count, mass, q, h, c_spiky, periods):
    return _vec(x)


@torch.library.custom_op("torchsph::pressure_fluid_backward", mutates_args=())
def pressure_fluid_backward(
    grad: Tensor, x: Tensor, index: Tensor, count: Tensor, mass: Tensor, q: Tensor, h: float, c_spiky: float,
    periods: list[float],
) -> tuple[Tensor, Tensor, Tensor]:  # fmt: skip
    """``(grad_x (N, dim), grad_q (N,), grad_mass (N,))`` for :func:`pressure_fluid`."""
    p = _params(h, c_spiky=c_spiky)
    gx, gq, gm = _launch(PRESSURE_FLUID + BACKWARD, x, x, index, count, p, periods, m=mass, q=q, g=grad)
    return gx, gq, gm


@pressure_fluid_backward.register_fake
def _(grad, x, index, count, mass, q, h, c_spiky, periods):
    return _vec(x), _scalar(x), _scalar(x)


def _pressure_fluid_setup(ctx, inputs, output):
    x, index, count, mass, q, h, c_spiky, periods = inputs
    ctx.save_for_backward(x, index, count, mass, q)
    ctx.args = (h, c_spiky, periods)


def _pressure_fluid_grad(ctx, grad):
    x, index, count, mass, q = ctx.saved_tensors
    gx, gq, gm = pressure_fluid_backward(grad, x, index, count, mass, q, *ctx.args)
    return gx, None, None, gm, gq, None, None, None


pressure_fluid.register_autograd(_pressure_fluid_grad, setup_context=_pressure_fluid_setup)


@torch.library.custom_op("torchsph::pressure_boundary", mutates_args=())
def pressure_boundary(
    x: Tensor, x_boundary: Tensor, index: Tensor, count: Tensor, boundary_mass: Tensor, q: Tensor, h: float,
    c_spiky: float, periods: list[float],
) -> Tensor:  # fmt: skip
    """``(N, dim)`` ``-q_i sum_b Psi_b grad_i W_ib`` in m/s^2: the Akinci boundary pressure term.

    ``boundary_mass``: ``(Nb,)`` ``Psi_b`` in kg; ``q``: ``(N,)`` ``p_i / rho_i^2`` of the
    queries. Differentiable in ``x`` and ``q`` (see the module docstring).
    """
    p = _params(h, c_spiky=c_spiky)
    return _launch(PRESSURE_BOUNDARY, x, x_boundary, index, count, p, periods, m=boundary_mass, q=q)[0]


@pressure_boundary.register_fake
def _(x, x_boundary, index, count, boundary_mass, q, h, c_spiky, periods):
    return _vec(x)


@torch.library.custom_op("torchsph::pressure_boundary_backward", mutates_args=())
def pressure_boundary_backward(
    grad: Tensor, x: Tensor, x_boundary: Tensor, index: Tensor, count: Tensor, boundary_mass: Tensor, q: Tensor,
    h: float, c_spiky: float, periods: list[float],
) -> tuple[Tensor, Tensor]:  # fmt: skip
    """``(grad_x (N, dim), grad_q (N,))`` for :func:`pressure_boundary`."""
    p = _params(h, c_spiky=c_spiky)
    gx, gq = _launch(
        PRESSURE_BOUNDARY + BACKWARD, x, x_boundary, index, count, p, periods, m=boundary_mass, q=q, g=grad
    )
    return gx, gq


@pressure_boundary_backward.register_fake
def _(grad, x, x_boundary, index, count, boundary_mass, q, h, c_spiky, periods):
    return _vec(x), _scalar(x)


def _pressure_boundary_setup(ctx, inputs, output):
    x, x_boundary, index, count, boundary_mass, q, h, c_spiky, periods = inputs
    ctx.save_for_backward(x, x_boundary, index, count, boundary_mass, q)
    ctx.args = (h, c_spiky, periods)


def _pressure_boundary_grad(ctx, grad):
    _no_boundary_grad(ctx, "pressure_boundary", 1, 4)
    x, xb, index, count, mb, q = ctx.saved_tensors
    gx, gq = pressure_boundary_backward(grad, x, xb, index, count, mb, q, *ctx.args)
    return gx, None, None, None, None, gq, None, None, None


pressure_boundary.register_autograd(_pressure_boundary_grad, setup_context=_pressure_boundary_setup)


# ------------------------------------------------------------- concentration gradient


@torch.library.custom_op("torchsph::concentration_gradient", mutates_args=())
def concentration_gradient(
    x: Tensor, index: Tensor, count: Tensor, volume: Tensor, h: float, c_spiky: float, w_dx: float,
    tensile_r: float, tensile_n: int, periods: list[float],
) -> Tensor:  # fmt: skip
    """``(N, dim)`` ``sum_j V_j (1 + R (W_ij / W(dx))^n) grad_i W_ij`` in 1/m (Lind et al. 2012 shifting).

    ``volume``: ``(N,)`` m^dim; ``w_dx``: spiky ``W`` at the initial spacing (1/m^dim);
    ``tensile_r``, ``tensile_n``: ``R`` and ``n >= 0``. Differentiable in ``x`` and ``volume``.
    """
    if tensile_n < 0:
        raise ValueError(f"tensile_n must be >= 0, got {tensile_n}")
    p = _params(h, c_spiky=c_spiky, w_dx=w_dx, tensile_r=tensile_r, tensile_n=tensile_n)
    return _launch(SHIFTING, x, x, index, count, p, periods, vol=volume)[0]


@concentration_gradient.register_fake
def _(x, index, count, volume, h, c_spiky, w_dx, tensile_r, tensile_n, periods):
    return _vec(x)


@torch.library.custom_op("torchsph::concentration_gradient_backward", mutates_args=())
def concentration_gradient_backward(
    grad: Tensor, x: Tensor, index: Tensor, count: Tensor, volume: Tensor, h: float, c_spiky: float, w_dx: float,
    tensile_r: float, tensile_n: int, periods: list[float],
) -> tuple[Tensor, Tensor]:  # fmt: skip
    """``(grad_x (N, dim), grad_volume (N,))`` for :func:`concentration_gradient`."""
    p = _params(h, c_spiky=c_spiky, w_dx=w_dx, tensile_r=tensile_r, tensile_n=tensile_n)
    gx, gvol = _launch(SHIFTING + BACKWARD, x, x, index, count, p, periods, vol=volume, g=grad)
    return gx, gvol


@concentration_gradient_backward.register_fake
def _(grad, x, index, count, volume, h, c_spiky, w_dx, tensile_r, tensile_n, periods):
    return _vec(x), _scalar(x)


def _shifting_setup(ctx, inputs, output):
    x, index, count, volume, h, c_spiky, w_dx, tensile_r, tensile_n, periods = inputs
    ctx.save_for_backward(x, index, count, volume)
    ctx.args = (h, c_spiky, w_dx, tensile_r, tensile_n, periods)


def _shifting_grad(ctx, grad):
    x, index, count, volume = ctx.saved_tensors
    gx, gvol = concentration_gradient_backward(grad, x, index, count, volume, *ctx.args)
    return gx, None, None, gvol, None, None, None, None, None, None


concentration_gradient.register_autograd(_shifting_grad, setup_context=_shifting_setup)
