"""`torchrun --nproc_per_node=2 -m torchsph generate` equals a single-process run byte for byte."""

import json
import os
import subprocess
import sys

import pytest
from test_data_generate import OUTPUTS, TINY, _bytes, _run


@pytest.mark.slow
def test_two_ranks_equal_one(tmp_path):
    spec = tmp_path / "tiny.toml"
    spec.write_text(TINY)
    assert _run(spec, tmp_path / "one") == 0
    env = dict(os.environ, OMP_NUM_THREADS="1")
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2", "-m", "torchsph",
           "generate", str(spec), "--out", str(tmp_path / "two"), "--quiet", "--threads", "1"]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert _bytes(tmp_path / "two") == _bytes(tmp_path / "one")
    summary = json.loads((tmp_path / "two" / "summary.json").read_text())
    assert summary["world_size"] == 2 and summary["trajectories_generated_now"] == 5
    # each rank wrote its own shards: groups 0 and 2 (rank 0) and 1 and 3 (rank 1) all present
    assert all((tmp_path / "two" / "shards" / s / f"{i:05d}.json").is_file()
               for s, i in (("train", 0), ("train", 1), ("train", 2), ("valid", 0), ("test", 0)))
    assert set(OUTPUTS) <= {p.name for p in (tmp_path / "two").iterdir()}
