"""Dataset folders for training: torchsph, GNS .npz and LagrangeBench .h5 layouts."""

import json

import h5py
import numpy as np
import pytest
import torch

from torchsph.learn.data import GNS, LAGRANGEBENCH, DatasetFolder, collate
from torchsph.learn.synthetic import write_synthetic


@pytest.fixture(scope="module")
def folders(tmp_path_factory):
    root = tmp_path_factory.mktemp("learn_data")
    out = {}
    for layout in ("torchsph", "gns", "lagrangebench"):
        write_synthetic(root / layout, layout, frames=10, seed=5)
        out[layout] = root / layout
    return out


def test_three_layouts_give_the_same_windows(folders):
    ref = DatasetFolder(folders["torchsph"]).windows("train")
    assert DatasetFolder(folders["torchsph"]).convention("train") is GNS  # .npz preferred
    h5 = DatasetFolder(folders["torchsph"], layout="h5")
    assert h5.convention("train") is LAGRANGEBENCH
    others = [
        DatasetFolder(folders["gns"]).windows("train"),
        DatasetFolder(folders["lagrangebench"]).windows("train"),
        h5.windows("train"),
    ]
    assert len(ref) == 3 * (10 - 6)
    for ds in others:
        assert len(ds) == len(ref)
        for k in (0, 5, len(ref) - 1):
            a, b = ref[k], ds[k]
            # LagrangeBench padding (type -1) is removed, so the arrays agree particle by particle
            assert torch.equal(a["positions"], b["positions"])
            assert torch.equal(a["target"], b["target"])
            assert torch.equal(a["kinematic"], b["kinematic"])
            assert a["kinematic"].any() and not a["kinematic"].all()


def test_type_conventions_of_the_files(folders):
    raw = np.load(folders["gns"] / "train.npz", allow_pickle=True)["gns_data"]
    assert set(np.unique(raw[0][1]).tolist()) == {3, 5}
    item = DatasetFolder(folders["gns"]).windows("train")[0]
    assert torch.equal(item["kinematic"], item["particle_type"] == 3)
    with h5py.File(folders["lagrangebench"] / "train.h5") as f:
        types = [set(np.unique(f[g]["particle_type"][()]).tolist()) for g in sorted(f)]
        n_total = f["00000"]["position"].shape[1]
    assert any(-1 in t for t in types), "the synthetic data should exercise padding"
    lb = DatasetFolder(folders["lagrangebench"])
    counts = [lb.trajectories("train")[i]["particle_type"].shape[0] for i in range(3)]
    assert max(counts) <= n_total and min(counts) < n_total
    item = lb.windows("train")[0]
    assert set(item["particle_type"].tolist()) <= {0, 1}
    assert torch.equal(item["kinematic"], item["particle_type"] == 1)


def test_sequence_length_conventions(folders, tmp_path):
    assert json.loads((folders["gns"] / "metadata.json").read_text())["sequence_length"] == 9
    assert json.loads((folders["torchsph"] / "metadata.json").read_text())["sequence_length"] == 10
    DatasetFolder(folders["gns"]).trajectories("test")  # frames - 1 accepted
    bad = tmp_path / "bad"
    write_synthetic(bad, "gns", frames=10)
    meta = json.loads((bad / "metadata.json").read_text())
    meta["sequence_length"] = 20
    (bad / "metadata.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="sequence_length=20"):
        DatasetFolder(bad).windows("train")


def test_collate_batches_different_particle_counts(folders):
    ds = DatasetFolder(folders["torchsph"]).windows("train")
    items = [ds[0], ds[len(ds) - 1]]
    b = collate(items)
    n0, n1 = items[0]["particle_type"].shape[0], items[1]["particle_type"].shape[0]
    assert b["positions"].shape == (n0 + n1, 6, 2)
    assert torch.equal(b["positions"][:n0], items[0]["positions"].transpose(0, 1))
    assert b["batch"].tolist() == [0] * n0 + [1] * n1
    assert b["counts"] == [n0, n1]


def test_pushforward_windows_are_longer(folders):
    ds = DatasetFolder(folders["torchsph"]).windows("train", 6, extra=2)
    assert len(ds) == 3 * (10 - 8)
    assert ds[0]["positions"].shape[0] == 8


def test_folder_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="data.path"):
        DatasetFolder(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="metadata.json"):
        DatasetFolder(tmp_path / "empty")
    write_synthetic(tmp_path / "x", "gns", splits={"train": 1}, frames=8)
    with pytest.raises(ValueError, match="data.layout"):
        DatasetFolder(tmp_path / "x", layout="zarr")
    with pytest.raises(FileNotFoundError, match="test"):
        DatasetFolder(tmp_path / "x").windows("test")
