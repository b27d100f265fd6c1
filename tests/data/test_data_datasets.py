"""Training-window and trajectory datasets over both layouts."""

import numpy as np
import pytest
import torch

from torchsph.data import TrajectoryDataset, WindowDataset, formats


@pytest.fixture()
def folder(tmp_path):
    rng = np.random.default_rng(0)
    trajs = [(rng.random((t, n, 2)).astype(np.float32), np.full(n, 5, dtype=np.int64)) for t, n in ((9, 4), (8, 6))]
    formats.write_gns(tmp_path / "train.npz", trajs)
    same_t = [(p[:8], t) for p, t in trajs]
    padded = [formats.pad_trajectory(p, np.zeros(p.shape[1], np.int64), 6, [0.0, 0.0]) for p, _ in same_t]
    formats.write_lagrangebench(tmp_path / "train.h5", padded)
    return tmp_path, trajs, padded


def test_windows_count_and_content_npz(folder):
    path, trajs, _ = folder
    ds = WindowDataset(path, "train", layout="npz")
    assert len(ds) == (9 - 6) + (8 - 6)
    assert ds.locate(0) == (0, 0) and ds.locate(2) == (0, 2) and ds.locate(3) == (1, 0) and ds.locate(4) == (1, 1)
    item = ds[4]
    pos = trajs[1][0]
    assert item["positions"].shape == (6, 6, 2) and item["positions"].dtype == torch.float32
    np.testing.assert_array_equal(item["positions"].numpy(), pos[1:7])
    np.testing.assert_array_equal(item["target"].numpy(), pos[7])
    assert item["particle_type"].dtype == torch.int64 and item["trajectory"] == 1 and item["time"] == 1
    with pytest.raises(IndexError):
        ds[5]


def test_windows_h5_and_dataloader(folder):
    path, _, padded = folder
    ds = WindowDataset(path / "train.h5")
    assert len(ds) == 2 * (8 - 6)
    item = ds[3]
    np.testing.assert_array_equal(item["positions"].numpy(), padded[1][0][1:7])
    np.testing.assert_array_equal(item["particle_type"].numpy(), padded[1][1])
    batch = next(iter(torch.utils.data.DataLoader(ds, batch_size=2, num_workers=0)))
    assert batch["positions"].shape == (2, 6, 6, 2)


def test_trajectory_dataset(folder):
    path, trajs, padded = folder
    ds = TrajectoryDataset(path, "train")
    assert len(ds) == 2
    np.testing.assert_array_equal(ds[-1]["positions"].numpy(), trajs[1][0])
    dh = TrajectoryDataset(path, "train", layout="h5")
    assert dh[0]["positions"].shape == (8, 6, 2)
    with pytest.raises(FileNotFoundError, match="valid"):
        TrajectoryDataset(path, "valid")
    with pytest.raises(ValueError, match="split"):
        TrajectoryDataset(path)
