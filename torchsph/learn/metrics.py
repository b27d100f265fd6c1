"""Rollout metrics as LagrangeBench defines them.

For a predicted rollout ``p`` and the ground truth ``g`` (both ``(S, N, dim)`` in m, the
``S`` frames after the input window):

* per-step error ``e[s] = mean over particles and components of (p[s] - g[s])^2`` (m^2;
  minimum image in periodic boxes); ``mse{n}`` is the mean of ``e`` over the first ``n``
  steps (reported only when the rollout has more than ``n`` steps, as LagrangeBench does)
  and ``mse`` over all of them ("full");
* ``e_kin``: kinetic energy per frame ``dx^dim * sum_i |v_i / frame_dt|^2`` with
  ``v = x[k+1] - x[k]`` taken at every ``stride``-th frame (J per kg of unit density, i.e.
  m^(dim+2) / s^2); the metric is the MSE between the predicted and the true curves;
* ``sinkhorn``: Sinkhorn divergence between the particle clouds of every ``stride``-th
  frame (squared Euclidean cost, uniform weights, entropic regularisation 0.1), averaged;
  only where the optional ``pot`` package is installed (:func:`sinkhorn_available`).

Kinematic particles are included (they follow the ground truth, so their error is 0), as
in LagrangeBench. Metrics of several trajectories are averaged over trajectories.
"""

from __future__ import annotations

import importlib.util

import numpy as np

HORIZONS = (5, 20)


def sinkhorn_available() -> bool:
    """Whether the optional Sinkhorn dependency (``pot``, module ``ot``) is importable."""
    return importlib.util.find_spec("ot") is not None


def _min_image(d: np.ndarray, lengths) -> np.ndarray:
    if lengths is None or not any(lengths):
        return d
    out = d.copy()
    for a, length in enumerate(lengths):
        if length > 0:
            out[..., a] -= length * np.round(out[..., a] / length)
    return out


def step_errors(pred: np.ndarray, truth: np.ndarray, lengths=None) -> np.ndarray:
    """``(S,)`` mean squared position error per step (m^2) of ``(S, N, dim)`` rollouts."""
    if pred.shape != truth.shape:
        raise ValueError(f"predicted rollout {pred.shape} and ground truth {truth.shape} differ in shape")
    d = _min_image(np.asarray(pred, np.float64) - np.asarray(truth, np.float64), lengths)
    return (d**2).mean(axis=(1, 2))


def kinetic_energy(rollout: np.ndarray, frame_dt: float, dx: float, stride: int = 10, lengths=None) -> np.ndarray:
    """``dx^dim * sum |(x[k+1] - x[k]) / frame_dt|^2`` at frames ``k = 0, stride, 2 stride, ...``
    of ``rollout`` ``(S, N, dim)`` (m); returns ``(ceil((S - 1) / stride),)``."""
    x = np.asarray(rollout, np.float64)
    v = _min_image(x[1::stride] - x[0:-1:stride], lengths) / frame_dt
    return dx ** x.shape[-1] * (v**2).sum(axis=(1, 2))


def sinkhorn_divergence(a: np.ndarray, b: np.ndarray, reg: float = 0.1) -> float:
    """Sinkhorn divergence between point clouds ``(N, dim)`` and ``(M, dim)`` (needs ``pot``)."""
    import ot

    def cost(x, y):
        return ((x[:, None, :] - y[None, :, :]) ** 2).sum(-1)

    wa = np.full(a.shape[0], 1.0 / a.shape[0])
    wb = np.full(b.shape[0], 1.0 / b.shape[0])
    ab = float(ot.sinkhorn2(wa, wb, cost(a, b), reg, numItermax=500, stopThr=1e-5))
    aa = float(ot.sinkhorn2(wa, wa, cost(a, a), reg, numItermax=500, stopThr=1e-5))
    bb = float(ot.sinkhorn2(wb, wb, cost(b, b), reg, numItermax=500, stopThr=1e-5))
    return max(ab - 0.5 * (aa + bb), 0.0)


def rollout_metrics(
    pred: np.ndarray,
    truth: np.ndarray,
    frame_dt: float | None = None,
    dx: float | None = None,
    stride: int = 10,
    lengths=None,
    horizons=HORIZONS,
    sinkhorn: bool | None = None,
) -> dict[str, float]:
    """Metrics of one rollout ``(S, N, dim)`` (module docstring): ``mse{n}`` for ``n`` in
    ``horizons`` (when ``S > n``), ``mse`` (full), ``e_kin`` (when ``frame_dt`` and ``dx`` are
    known and ``S >= 2``), ``sinkhorn`` (when ``sinkhorn`` is true, or ``None`` and ``pot``
    is installed)."""
    e = step_errors(pred, truth, lengths)
    out = {}
    for n in horizons:
        if e.shape[0] > n:
            out[f"mse{n}"] = float(e[:n].mean())
    out["mse"] = float(e.mean())
    if frame_dt is not None and dx is not None and pred.shape[0] >= 2:
        ek_p = kinetic_energy(pred, frame_dt, dx, stride, lengths)
        ek_t = kinetic_energy(truth, frame_dt, dx, stride, lengths)
        out["e_kin"] = float(((ek_p - ek_t) ** 2).mean())
    if sinkhorn is None:
        sinkhorn = sinkhorn_available()
    if sinkhorn:
        frames = range(0, pred.shape[0] - 1, stride) if pred.shape[0] > 1 else [0]
        out["sinkhorn"] = float(np.mean([sinkhorn_divergence(pred[k], truth[k]) for k in frames]))
    return out


def average(per_trajectory: list[dict[str, float]]) -> dict[str, float]:
    """Mean over trajectories of each metric every trajectory has."""
    if not per_trajectory:
        return {}
    keys = [k for k in per_trajectory[0] if all(k in m for m in per_trajectory)]
    return {k: float(np.mean([m[k] for m in per_trajectory])) for k in keys}


def format_table(rows: dict[str, dict[str, float]]) -> str:
    """Plain-text table: one row per method (``{"gns": {...}, "constant_velocity": {...}}``)."""
    cols = []
    for metrics in rows.values():
        for k in metrics:
            if k not in cols:
                cols.append(k)
    width = max(len(n) for n in rows) + 2
    lines = ["method".ljust(width) + "".join(c.rjust(13) for c in cols)]
    for name, metrics in rows.items():
        cells = "".join((f"{metrics[c]:13.4e}" if c in metrics else "-".rjust(13)) for c in cols)
        lines.append(name.ljust(width) + cells)
    return "\n".join(lines)
