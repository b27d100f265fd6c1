"""Data fit to learn from: `torchsph generate` refuses trajectories that move too far per frame;
a generated dataset loads into the learned-simulator pipeline."""

import numpy as np
import pytest
import torch

from torchsph.cli import main
from torchsph.data import generate as gen
from torchsph.data.spec import load_spec
from torchsph.data.stats import displacement_percentile
from torchsph.learn.data import DatasetFolder

SPEC = """
name = "fast"
family = "drops"
dim = 2
seed = 1
[splits]
train = 2
valid = 0
test = 1
[trajectory]
frames = 8
write_every = {write_every}
batch_size = 1
[box]
size = [0.4, 0.4]
[solver]
spacing = 0.02
dt = 0.002
viscosity = 0.01
[fluid]
count = 1
shapes = ["block"]
size = [[0.08, 0.08], [0.08, 0.08]]
velocity = [[2.0, 2.0], [0.0, 0.0]]
region = [[0.0, 0.2], [0.1, 0.3]]
[output]
formats = ["gns", "lagrangebench"]
connectivity_radius = 0.05
"""


def test_displacement_percentile_by_hand():
    x = np.zeros((3, 4, 2))
    x[1, :, 0] = [0.0, 0.1, 0.2, 0.3]  # frame 0 -> 1 displacements 0, 0.1, 0.2, 0.3
    x[2] = x[1]  # frame 1 -> 2 displacements 0
    mask = np.array([True, True, True, False])
    # fluid displacements: 0, 0.1, 0.2, 0, 0, 0 -> 99th percentile by linear interpolation
    expect = np.percentile([0, 0.1, 0.2, 0, 0, 0], 99)
    assert displacement_percentile(x, mask) == pytest.approx(expect)
    # periodic box of length 0.25: the 0.2 step is a -0.05 step
    assert displacement_percentile(x, mask, 100, [0.25, 1.0], [True, False]) == pytest.approx(0.1)


def test_generate_refuses_fast_frames_and_accepts_short_ones(tmp_path):
    fast = tmp_path / "fast.toml"
    fast.write_text(SPEC.format(write_every=10))  # 20 ms frames at 2 m/s: 40 mm = 0.8 radius
    out = tmp_path / "fast"
    assert main(["generate", str(fast), "--out", str(out), "--quiet", "--threads", "1", "--no-tensorboard"]) == 2
    assert not (out / "train.npz").exists() and not (out / "metadata.json").exists()
    with pytest.raises(gen.UnlearnableData, match=r"trajectory\.write_every \(now 10.*output\.connectivity_radius"):
        gen.generate(load_spec(fast), out, quiet=True, tensorboard=False)
    ok = tmp_path / "ok.toml"
    ok.write_text(SPEC.format(write_every=2))  # 4 ms frames: about 8 mm = 0.16 radius
    out = tmp_path / "ok"
    assert main(["generate", str(ok), "--out", str(out), "--quiet", "--threads", "1", "--no-tensorboard"]) == 0
    # the generated (torchsph) dataset feeds the learned simulator in both layouts
    for layout in ("npz", "h5"):
        folder = DatasetFolder(out, layout=layout)
        windows = folder.windows("train")
        assert len(windows) == 2 * (8 - 6)
        item = windows[1]
        shard = np.load(out / "shards" / "train" / "00000.npz")["positions"]
        assert torch.equal(item["positions"], torch.from_numpy(shard[1:7]))
        assert not item["kinematic"].any()  # walls are not written by this spec
    geom = DatasetFolder(out).geometry()
    assert geom.radius == 0.05 and geom.periodic == (False, False)


def test_benchmark_spec_parses():
    from torchsph.data.families import sample_trajectory
    from torchsph.data.spec import load_spec

    for small in (False, True):
        spec = load_spec("datasets/water_drop_bench_2d.toml", small=small)
        init = sample_trajectory(spec, "train", 0)
        assert spec.values["output"]["connectivity_radius"] == 0.045
        assert init.positions.shape[1] == 2
    full = load_spec("datasets/water_drop_bench_2d.toml")
    assert full.split_sizes() == {"train": 8, "valid": 2, "test": 2} and full.frames == 150


def test_benchmark_spec_drops_start_low_with_about_500_particles():
    """Issue 13's acceptance asks for about 500 fluid particles; the benchmark drops start at
    most 0.2 m above the floor and move downwards, so that most frames are impact and splash."""
    from torchsph.data.families import sample_trajectory
    from torchsph.data.spec import load_spec

    spec = load_spec("datasets/water_drop_bench_2d.toml")
    counts = []
    for split, n in spec.split_sizes().items():
        for i in range(n):
            init = sample_trajectory(spec, split, i)
            counts.append(init.positions.shape[0])
            assert float(init.positions[:, 1].min()) <= 0.2
            assert float(init.velocities[:, 1].max()) <= 0.0
    assert 350 <= min(counts) and max(counts) <= 650 and 430 <= sum(counts) / len(counts) <= 570
