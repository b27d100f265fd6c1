"""GNS .npz / LagrangeBench .h5 / metadata.json writers, checked with plain numpy and h5py."""

import json
import time
import zipfile

import h5py
import numpy as np
import pytest

from torchsph.data import formats
from torchsph.data.io import atomic_path, sha256_file, write_npz
from torchsph.state import ParticleType


def _trajs(n=3, t=5, dim=2, seed=0):
    rng = np.random.default_rng(seed)
    return [
        (rng.random((t, 4 + i, dim)).astype(np.float32), np.full(4 + i, 5, dtype=np.int64)) for i in range(n)
    ]


def test_gns_layout_plain_numpy(tmp_path):
    trajs = _trajs()
    path = tmp_path / "train.npz"
    formats.write_gns(path, trajs)
    with np.load(path, allow_pickle=True) as z:
        assert z.files == ["gns_data"]
        data = z["gns_data"]
    assert data.dtype == object and data.shape == (3,)
    for (pos, typ), item in zip(trajs, data):
        assert isinstance(item, tuple) and len(item) == 2
        assert item[0].dtype == np.float32 and item[0].shape == pos.shape
        assert item[1].dtype == np.int64 and item[1].shape == (pos.shape[1],)
        np.testing.assert_array_equal(item[0], pos)
        np.testing.assert_array_equal(item[1], typ)


def test_gns_same_particle_count_is_still_object_array(tmp_path):
    # the numpy-2 trap in reverse: equal shapes must not collapse into one 4-D array
    rng = np.random.default_rng(1)
    trajs = [(rng.random((4, 3, 2)).astype(np.float32), np.full(3, 5)) for _ in range(2)]
    formats.write_gns(tmp_path / "a.npz", trajs)
    with np.load(tmp_path / "a.npz", allow_pickle=True) as z:
        assert z["gns_data"].shape == (2,) and z["gns_data"].dtype == object


def test_read_gns_old_layout_with_material(tmp_path):
    rng = np.random.default_rng(2)
    a = np.empty(3, dtype=object)
    a[0], a[1], a[2] = rng.random((6, 5, 2)).astype(np.float32), np.full(5, 6), np.float64(0.5)
    b = np.empty(2, dtype=object)
    b[0], b[1] = rng.random((6, 3, 2)).astype(np.float32), np.full(3, 5)
    np.savez_compressed(tmp_path / "old.npz", simulation_0=a, simulation_1=b)
    out = formats.read_gns(tmp_path / "old.npz")
    assert [p.shape for p, _ in out] == [(6, 5, 2), (6, 3, 2)]
    np.testing.assert_array_equal(out[0][1], np.full(5, 6))
    assert out[1][1].dtype == np.int64


def test_lagrangebench_layout_plain_h5py(tmp_path):
    trajs = [(p, formats.to_lagrangebench_types(np.zeros(p.shape[1], dtype=np.int64))) for p, _ in _trajs(t=6)]
    n_max = max(p.shape[1] for p, _ in trajs)
    padded = [formats.pad_trajectory(p, t, n_max, [-1.0, -2.0]) for p, t in trajs]
    path = tmp_path / "valid.h5"
    formats.write_lagrangebench(path, padded)
    with h5py.File(path, "r") as f:
        assert sorted(f.keys()) == ["00000", "00001", "00002"]
        for k, (pos, _) in enumerate(trajs):
            g = f[f"{k:05d}"]
            assert set(g.keys()) == {"position", "particle_type"}
            assert g["position"].dtype == np.float32 and g["position"].shape == (6, n_max, 2)
            assert g["position"].compression == "gzip"
            assert np.issubdtype(g["particle_type"].dtype, np.integer)
            typ = g["particle_type"][()]
            n = pos.shape[1]
            assert (typ[:n] == 0).all() and (typ[n:] == -1).all()
            np.testing.assert_array_equal(g["position"][:, :n], pos)
            np.testing.assert_array_equal(g["position"][:, n:], np.broadcast_to([-1.0, -2.0], (6, n_max - n, 2)))


def test_lagrangebench_rejects_unequal_lengths(tmp_path):
    a, b = _trajs(n=1, t=5)[0], _trajs(n=1, t=6)[0]
    with pytest.raises(ValueError, match="frames"):
        formats.write_lagrangebench(tmp_path / "x.h5", [a, b])
    assert not (tmp_path / "x.h5").exists() and list(tmp_path.iterdir()) == []  # atomic: no partial file


def test_outputs_are_byte_deterministic(tmp_path):
    trajs = _trajs()
    hashes = []
    for k in range(2):
        formats.write_gns(tmp_path / f"{k}.npz", trajs)
        formats.write_lagrangebench(tmp_path / f"{k}.h5", trajs)
        hashes.append((sha256_file(tmp_path / f"{k}.npz"), sha256_file(tmp_path / f"{k}.h5")))
        time.sleep(1.1)  # zip and HDF5 timestamps have one-second resolution
    assert hashes[0] == hashes[1]
    with zipfile.ZipFile(tmp_path / "0.npz") as zf:
        assert all(i.date_time == (1980, 1, 1, 0, 0, 0) for i in zf.infolist())


def test_type_maps():
    t = np.array([ParticleType.FLUID, ParticleType.BOUNDARY, ParticleType.MOVING_BOUNDARY, ParticleType.FLUID])
    np.testing.assert_array_equal(formats.to_gns_types(t), [5, 3, 3, 5])
    np.testing.assert_array_equal(formats.to_lagrangebench_types(t), [0, 1, 2, 0])
    with pytest.raises(ValueError, match="7"):
        formats.to_gns_types(np.array([0, 7]))


def _meta(**over):
    kw = dict(
        bounds=[[0, 1], [0, 2]],
        dim=2,
        dt=0.001,
        write_every=5,
        sequence_length=100,
        connectivity_radius=0.05,
        stats={"vel_mean": [0, 1], "vel_std": [1, 2], "acc_mean": [0, 0], "acc_std": [1, 1]},
        num_particles_max=7,
        dx=0.01,
    )
    kw.update(over)
    return formats.build_metadata(**kw)


def test_metadata_fields(tmp_path):
    meta = _meta(extra={"version": "x"})
    formats.write_metadata(tmp_path / "metadata.json", meta)
    m = json.loads((tmp_path / "metadata.json").read_text())
    for key in ("bounds", "dim", "dt", "write_every", "sequence_length", "default_connectivity_radius",
                "vel_mean", "vel_std", "acc_mean", "acc_std", "periodic_boundary_conditions",
                "num_particles_max", "dx", "torchsph"):
        assert key in m, key
    assert "train" not in m and "rollout" not in m
    assert m["bounds"] == [[0.0, 1.0], [0.0, 2.0]] and m["periodic_boundary_conditions"] == [False, False]
    assert m["vel_std"] == [1.0, 2.0] and m["sequence_length"] == 100 and m["write_every"] == 5


def test_metadata_rejects_bad_input(tmp_path):
    with pytest.raises(ValueError, match="vel_mean"):
        _meta(stats={"vel_mean": [0], "vel_std": [1, 2], "acc_mean": [0, 0], "acc_std": [1, 1]})
    with pytest.raises(ValueError, match="train"):
        formats.write_metadata(tmp_path / "m.json", {"train": {}, "dim": 2})


def test_atomic_path_keeps_old_file_on_error(tmp_path):
    target = tmp_path / "f.npz"
    write_npz(target, {"a": np.arange(3)})
    before = target.read_bytes()
    with pytest.raises(RuntimeError), atomic_path(target) as tmp:
        tmp.write_bytes(b"partial")
        raise RuntimeError("crash")
    assert target.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["f.npz"]


class _RunsCode:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        import os

        return (os.system, (f"touch {self.marker}",))


def test_a_crafted_gns_npz_runs_no_code(tmp_path):
    """A ``train.npz`` whose object array pickles a callable is refused, and nothing runs;
    ``trusted=True`` is the documented opt-in to numpy's full loader."""
    import numpy as np

    marker = tmp_path / "pwned"
    arr = np.empty(1, dtype=object)
    arr[0] = (_RunsCode(marker), np.zeros(3, dtype=np.int64))
    np.savez(tmp_path / "train.npz", gns_data=arr)
    with pytest.raises(ValueError, match="refusing to load"):
        formats.read_gns(tmp_path / "train.npz")
    assert not marker.exists()
    # a genuine file written by numpy's own savez (as the GNS tools write them) still reads
    good = np.empty(1, dtype=object)
    good[0] = (np.random.rand(4, 3, 2).astype(np.float32), np.full(3, 5, dtype=np.int64))
    np.savez(tmp_path / "good.npz", gns_data=good)
    (pos, typ), = formats.read_gns(tmp_path / "good.npz")
    assert pos.shape == (4, 3, 2) and np.array_equal(pos, good[0][0]) and typ.tolist() == [5, 5, 5]
    (pos2, _), = formats.read_gns(tmp_path / "good.npz", trusted=True)
    assert np.array_equal(pos2, pos)
