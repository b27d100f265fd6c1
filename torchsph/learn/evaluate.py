"""Evaluation of learned simulators: full rollouts over a split against ground truth and the
constant-velocity and constant-acceleration baselines, with LagrangeBench's metrics."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import torch

from . import metrics as M
from .checkpoints import find_checkpoint, load_checkpoint, model_from_checkpoint
from .data import DatasetFolder
from .model import LearnedSimulator
from .rollout import baseline_rollout, model_rollout, write_rollout

BASELINES = ("constant_velocity", "constant_acceleration")


# --------------------------------------------------------------------------- evaluation
def evaluate_rollouts(
    model: LearnedSimulator,
    folder: DatasetFolder,
    split: str,
    limit: int | None = None,
    steps: int | None = None,
    stride: int = 10,
    write: Path | None = None,
    baselines=BASELINES,
) -> dict:
    """Roll out ``model`` and ``baselines`` over the trajectories of ``split``.

    Returns ``{"methods": {name: averaged metrics}, "per_trajectory": {name: [metrics]},
    "last": {"predicted", "truth", "kinematic"}}``. Model metrics also hold ``nan_free``
    (1.0 when no rollout produced a non-finite position) and ``inside_min`` /
    ``inside_mean`` (the smallest / mean fraction of particles within ``bounds`` over all
    frames of all rollouts).
    """
    model.eval()
    ds = folder.trajectories(split)
    n = len(ds) if limit is None else min(limit, len(ds))
    L = model.config.input_length
    geometry = model.geometry
    lengths = geometry.box.lengths if geometry.box is not None else None
    per = {"gns": []}
    per.update({b: [] for b in baselines})
    inside, finite, last = [], True, None
    for i in range(n):
        item = ds[i]
        pos, types, kin = item["positions"], item["particle_type"], item["kinematic"]
        pred = model_rollout(model, pos, types, kin, steps)
        truth = pos[L : L + pred.shape[0]]
        ok = bool(torch.isfinite(pred).all())
        finite &= ok
        frac = geometry.inside(torch.nan_to_num(pred, nan=float("inf"))).to(torch.float64).mean(1)
        inside.append(frac.numpy())
        kw = {"frame_dt": folder.frame_dt, "dx": folder.dx, "stride": stride, "lengths": lengths}
        pn, tn = pred.numpy(), truth.numpy()
        per["gns"].append(M.rollout_metrics(np.nan_to_num(pn, nan=1e6), tn, **kw))
        for b in baselines:
            bp = baseline_rollout(b, pos, kin, L, geometry, steps)
            per[b].append(M.rollout_metrics(bp.numpy(), tn, **kw))
        if write is not None:
            write_rollout(
                write,
                f"{split}_{i:03d}",
                pn,
                tn,
                pos[:L].numpy(),
                types.numpy(),
                folder.metadata,
                extra={"metrics": per["gns"][-1]},
            )
        last = {"predicted": pn, "truth": tn, "kinematic": kin.numpy()}
    methods = {name: M.average(rows) for name, rows in per.items()}
    all_inside = np.concatenate(inside) if inside else np.ones(1)
    methods["gns"].update(
        nan_free=1.0 if finite else 0.0, inside_min=float(all_inside.min()), inside_mean=float(all_inside.mean())
    )
    return {"methods": methods, "per_trajectory": per, "last": last, "trajectories": n}


def evaluate_split(model, folder: DatasetFolder, split: str, out: Path, cfg: dict, quiet: bool = False) -> dict:
    """Full evaluation of ``split``: rollouts to ``out/rollouts/<split>/``, ``out/metrics_<split>.json``,
    the table printed unless ``quiet``."""
    out = Path(out)
    res = evaluate_rollouts(
        model,
        folder,
        split,
        steps=cfg["eval"]["rollout_steps"] or None,
        stride=cfg["eval"]["metrics_stride"],
        write=out / "rollouts" / split,
    )
    report = {
        "split": split,
        "trajectories": res["trajectories"],
        "methods": res["methods"],
        "per_trajectory": res["per_trajectory"],
        "sinkhorn": M.sinkhorn_available(),
    }
    (out / f"metrics_{split}.json").write_text(json.dumps(report, indent=2, sort_keys=True))
    if not quiet:
        print(f"{split}: {res['trajectories']} rollouts (metrics in m^2; e_kin in (m^{folder.dim + 2}/s^2)^2)")
        print(M.format_table(res["methods"]))
        if not M.sinkhorn_available():
            print("(sinkhorn not computed: install the optional 'pot' package)")
    return res


# --------------------------------------------------------------------------- entry points


def rollout_from_checkpoint(
    checkpoint: str | os.PathLike,
    split: str = "test",
    out: str | os.PathLike | None = None,
    data_path: str | os.PathLike | None = None,
    steps: int = 0,
    device: str = "cpu",
    quiet: bool = False,
) -> dict:
    """Roll a checkpoint (file or run folder) out over ``split`` of its dataset (or ``data_path``);
    write rollouts and metrics under ``out`` (default: the run folder)."""
    ckpt = find_checkpoint(checkpoint)
    if ckpt is None:
        raise FileNotFoundError(f"no checkpoint at {checkpoint} (a .pt file or a run folder with checkpoints/)")
    payload = load_checkpoint(ckpt)
    cfg = payload["config"]
    folder = DatasetFolder(data_path or cfg["data"]["path"], cfg["data"]["layout"])
    model = model_from_checkpoint(payload, device)
    cfg = dict(cfg, eval=dict(cfg["eval"], rollout_steps=steps or cfg["eval"]["rollout_steps"]))
    out = Path(out) if out is not None else (ckpt.parent.parent if ckpt.parent.name == "checkpoints" else ckpt.parent)
    return evaluate_split(model, folder, split, out, cfg, quiet=quiet)
