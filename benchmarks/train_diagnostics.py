"""Diagnostics of the learned-simulator acceptance benchmark (``benchmarks/train.py``): why a dataset is hard to learn.

    python benchmarks/train_diagnostics.py energy --data DATA
    python benchmarks/train_diagnostics.py overfit --data DATA [--window 500] [--steps 200]
    python benchmarks/train_diagnostics.py checkpoints RUN [--data DATA]
    python benchmarks/train_diagnostics.py clean-vs-noisy RUN [--data DATA]
    python benchmarks/train_diagnostics.py mlp --data DATA [--batch window|iid] [--particles 430] [--steps 3000]
    python benchmarks/train_diagnostics.py smoothness --data DATA

``DATA`` is a dataset folder of ``datasets/water_drop_bench_2d.toml``; ``RUN`` a run folder of
``benchmarks/train.py`` (its ``config.json`` and ``checkpoints/``). One thread throughout.

* ``energy``: where the one-step target lives. Per split, the mean squared normalised
  acceleration (the loss of predicting the mean), the share of it in the top 0.1 % / 1 % of
  particle-frames and in particles within one connectivity radius of the bounds, and per
  trajectory the first frame whose mean squared normalised acceleration exceeds 0.1 (the
  first wall impact; frames before it are free fall). Then the particle-frames whose centre
  lies beyond a wall face (within half a spacing of the bounds, which are the wall faces grown
  by half a spacing: inside the first wall particle layer, where the ground truth's wall jet
  runs, docs/walls.md), their share of the loss and the fastest of them (m/s).
* ``overfit``: the benchmark config without noise trained on one training window (every
  step the same); prints the training loss every 50 steps (it must fall towards 0).
* ``checkpoints``: the validation loss ratio (model / mean predictor, every validation window,
  no noise) of every checkpoint of a run.
* ``clean-vs-noisy``: on free-falling test windows, the mean normalised acceleration predicted
  from clean inputs and from inputs with the run's training noise, against the targets.
* ``mlp``: a per-particle MLP (the node features only, no graph; 2 hidden layers of 64, Adam,
  the benchmark's learning-rate schedule) trained on the same number of particle samples per
  step as the benchmark's GNS: ``--batch window`` takes every particle of one training window
  per step (what the GNS sees at ``train.batch_size = 1``), ``--batch iid`` draws
  ``--particles`` particle-frames at random from all windows. Prints the validation loss ratio.
* ``smoothness``: how much of the one-step target a model could predict from the target's own
  history, per split, as fractions of the mean predictor's loss: predicting the previous
  frame's acceleration, the best global linear combination of the previous 4 (least squares,
  per split) and the part the centred 5-frame mean leaves (the variance on time scales of
  one or two frames: wall impacts, splash and pressure jitter). A model that learns only the
  smooth part of the target cannot get its loss ratio below the last figure.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import torch  # noqa: E402

from torchsph.learn import features as F  # noqa: E402
from torchsph.learn.data import DatasetFolder, collate  # noqa: E402


def _targets(folder: DatasetFolder, split: str, noise_std: float):
    """Per window: node features ``(N, F)``, normalised targets ``(N, dim)``, distance to the bounds ``(N,)`` (m),
    speed ``(N,)`` (m/s; NaN when the dataset records no frame time)."""
    norm, geo = folder.normalization(noise_std), folder.geometry()
    lo = torch.tensor([b[0] for b in geo.bounds])
    hi = torch.tensor([b[1] for b in geo.bounds])
    out = []
    trajectories = folder.trajectories(split)
    for k in range(len(trajectories)):
        x = trajectories[k]["positions"]  # (T, N, dim)
        rows = []
        for t in range(5, x.shape[0] - 1):
            seq = x[t - 5 : t + 1].transpose(0, 1)
            y = F.normalize_acceleration(F.target_acceleration(x[t + 1], seq, geo), norm)
            wall = torch.minimum((seq[:, -1] - lo).min(-1).values, (hi - seq[:, -1]).min(-1).values)
            speed = (seq[:, -1] - seq[:, -2]).norm(dim=-1) / (folder.frame_dt or float("nan"))
            rows.append((F.node_features(seq, norm, geo), y, wall, speed))
        out.append(rows)
    return out, geo


def energy(args) -> None:
    folder = DatasetFolder(args.data)
    half_dx = 0.5 * (folder.dx or 0.0)
    for split in ("train", "valid", "test"):
        windows, geo = _targets(folder, split, args.noise_std)
        e = torch.cat([(y**2).sum(-1) for rows in windows for _, y, _, _ in rows]).double()
        dist = torch.cat([w for rows in windows for _, _, w, _ in rows])
        speed = torch.cat([s for rows in windows for _, _, _, s in rows])
        wall = dist < geo.radius
        top = e.sort(descending=True).values.cumsum(0) / e.sum()
        firsts = []
        for rows in windows:
            per_frame = [float((y**2).sum(-1).mean()) for _, y, _, _ in rows]
            firsts.append(next((i + 5 for i, v in enumerate(per_frame) if v > 0.1), None))
        print(f"{split}: mean-predictor loss {float(e.mean()):.4f}; top 0.1 % of particle-frames hold "
              f"{float(top[int(1e-3 * len(e))]):.2f} of it, top 1 % {float(top[int(1e-2 * len(e))]):.2f}; "
              f"particles within one radius of the bounds: {float(wall.double().mean()):.4f} of the particle-frames, "
              f"{float(e[wall].sum() / e.sum()):.2f} of the loss; first impact frame per trajectory {firsts}")
        beyond = dist < half_dx
        fastest = float(speed[beyond].max()) if bool(beyond.any()) else float("nan")
        print(f"{split}: centres beyond a wall face (within dx/2 = {half_dx:g} m of the bounds): "
              f"{float(beyond.double().mean()):.4f} of the particle-frames, "
              f"{float(e[beyond].sum() / e.sum()):.2f} of the loss, fastest {fastest:.2f} m/s "
              f"(all particles: {float(speed.max()):.2f} m/s)")


def overfit(args) -> None:
    import shutil
    import tempfile

    from torchsph.learn import config as C
    from torchsph.learn.train import Trainer

    out = Path(tempfile.mkdtemp(prefix="overfit_"))
    cfg = C.load(ROOT / "train" / "configs" / "gns_5_64_water_drop_bench.toml",
                 [f'data.path="{args.data}"', f'log.out="{out}"', "data.noise_std=0", "train.threads=1"])
    trainer = Trainer(cfg, resume=False)
    trainer.sampler.batch = lambda step: [args.window] * cfg["train"]["batch_size"]
    try:
        for step in range(args.steps):
            loss = trainer.train_step()
            if step % 50 == 0 or step == args.steps - 1:
                print(f"step {step}: loss {loss:.4f} (window {args.window}, no noise)", flush=True)
    finally:
        trainer.close()
        shutil.rmtree(out, ignore_errors=True)


def _trainer(run: Path, data: str | None):
    from torchsph.learn.train import Trainer

    cfg = json.loads((run / "config.json").read_text())
    cfg["log"].update(tensorboard=False, progress=False, out=str(run / "diagnostics_scratch"))
    if data:
        cfg["data"]["path"] = data
    return Trainer(cfg, resume=False), cfg


def checkpoints(args) -> None:
    from torchsph.learn.checkpoints import load_checkpoint

    trainer, _ = _trainer(Path(args.run), args.data)
    for ckpt in sorted((Path(args.run) / "checkpoints").glob("step_*.pt")):
        trainer.model.load_state_dict(load_checkpoint(ckpt)["model"])
        v = trainer.validation_loss(windows=10**9)
        print(f"{ckpt.name}: validation loss {v['loss']:.4f}, mean predictor {v['loss_mean_predictor']:.4f}, "
              f"ratio {v['loss_ratio']:.3f}")


@torch.no_grad()
def clean_vs_noisy(args) -> None:
    from torchsph.learn.checkpoints import find_checkpoint, load_checkpoint

    trainer, cfg = _trainer(Path(args.run), args.data)
    trainer.model.load_state_dict(load_checkpoint(find_checkpoint(Path(args.run)))["model"])
    model = trainer.model.eval()
    windows = trainer.folder.windows("test", model.config.input_length)
    g = torch.Generator().manual_seed(1)
    for i in (0, 10, 20):
        b = collate([windows[i]])
        pos, types = b["positions"], b["particle_type"]
        target = model.target_normalized_acceleration(b["target"], pos)
        clean = model(pos, types, b["batch"])
        pred, tgt = [], []
        for _ in range(8):
            n = F.random_walk_noise(tuple(pos.shape), cfg["data"]["noise_std"], g)
            pred.append(model(pos + n, types, b["batch"]).mean(0))
            tgt.append(model.target_normalized_acceleration(b["target"] + n[:, -1], pos + n).mean(0))
        fmt = lambda t: "[" + ", ".join(f"{float(v):+.3f}" for v in t) + "]"  # noqa: E731
        print(f"test window {i}: target {fmt(target.mean(0))} (spread {float(target.std(0).max()):.3f}); clean inputs "
              f"predict {fmt(clean.mean(0))} (spread {float(clean.std(0).max()):.3f}); noisy inputs predict "
              f"{fmt(torch.stack(pred).mean(0))} for targets {fmt(torch.stack(tgt).mean(0))}")


def mlp(args) -> None:
    torch.manual_seed(0)
    folder = DatasetFolder(args.data)
    train, _ = _targets(folder, "train", args.noise_std)
    valid, _ = _targets(folder, "valid", args.noise_std)
    windows = [(x, y) for rows in train for x, y, _, _ in rows]
    xt = torch.cat([x for x, _ in windows])
    yt = torch.cat([y for _, y in windows])
    xv = torch.cat([x for rows in valid for x, _, _, _ in rows])
    yv = torch.cat([y for rows in valid for _, y, _, _ in rows])
    base = float((yv**2).sum(-1).mean())
    net = torch.nn.Sequential(torch.nn.Linear(xt.shape[1], 64), torch.nn.ReLU(), torch.nn.Linear(64, 64),
                              torch.nn.ReLU(), torch.nn.Linear(64, yt.shape[1]))
    opt = torch.optim.Adam(net.parameters(), 1e-3)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: (1e-5 + (1e-3 - 1e-5) * 0.1 ** (s / 3000)) / 1e-3)
    g = torch.Generator().manual_seed(0)
    for step in range(1, args.steps + 1):
        if args.batch == "window":
            x, y = windows[int(torch.randint(len(windows), (1,), generator=g))]
        else:
            i = torch.randint(xt.shape[0], (args.particles,), generator=g)
            x, y = xt[i], yt[i]
        loss = ((net(x) - y) ** 2).sum(-1).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        if step % 1000 == 0 or step == args.steps:
            with torch.no_grad():
                ratio = float(((net(xv) - yv) ** 2).sum(-1).mean()) / base
            print(f"step {step}: validation loss ratio {ratio:.3f} ({args.batch} batches)", flush=True)


def smoothness(args) -> None:
    folder = DatasetFolder(args.data)
    for split in ("train", "valid", "test"):
        try:
            windows, _ = _targets(folder, split, args.noise_std)
        except FileNotFoundError:  # a dataset without this split
            continue
        series = [torch.stack([y for _, y, _, _ in rows]).double() for rows in windows if len(rows) >= 9]
        if not series:
            continue
        total = sum(float((a[4:] ** 2).sum()) for a in series)  # (T, N, dim); frames from the 5th on
        previous = sum(float(((a[4:] - a[3:-1]) ** 2).sum()) for a in series)
        lags = torch.cat([torch.stack([a[4 - k : a.shape[0] - k] for k in range(1, 5)], -1).reshape(-1, 4)
                          for a in series])
        now = torch.cat([a[4:].reshape(-1) for a in series])
        coef = torch.linalg.lstsq(lags, now[:, None]).solution
        linear = float(((lags @ coef)[:, 0] - now).square().sum())
        high = 0.0
        for a in series:
            box = sum(a[k : a.shape[0] - 4 + k] for k in range(5)) / 5  # centred on frames 2 .. T-3
            high += float(((a[2:-2] - box) ** 2)[2:].sum())
        high_total = sum(float((a[4:-2] ** 2).sum()) for a in series)
        print(f"{split}: mean-predictor loss {total / sum(a[4:].numel() / a.shape[-1] for a in series):.4f}; "
              f"as fractions of it: previous acceleration {previous / total:.3f}, best linear in the last 4 "
              f"{linear / total:.3f} (coefficients {[round(float(c), 3) for c in coef[:, 0]]}), left by the "
              f"centred 5-frame mean {high / high_total:.3f}")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="what", required=True)
    for name, fn in (("energy", energy), ("overfit", overfit), ("checkpoints", checkpoints),
                     ("clean-vs-noisy", clean_vs_noisy), ("mlp", mlp), ("smoothness", smoothness)):
        s = sub.add_parser(name)
        s.set_defaults(fn=fn)
        if name in ("checkpoints", "clean-vs-noisy"):
            s.add_argument("run")
        s.add_argument("--data", required=name in ("energy", "overfit", "mlp", "smoothness"), default=None)
        if name in ("energy", "mlp", "smoothness"):
            s.add_argument("--noise-std", type=float, default=3e-4,
                           help="m per frame, only in the normalisation (as the benchmark config)")
        if name == "overfit":
            s.add_argument("--window", type=int, default=500)
            s.add_argument("--steps", type=int, default=200)
        if name == "mlp":
            s.add_argument("--batch", choices=("window", "iid"), default="window")
            s.add_argument("--particles", type=int, default=430)
            s.add_argument("--steps", type=int, default=3000)
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    args.fn(args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
