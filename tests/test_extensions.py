"""Build behaviour of the optional compiled kernels."""

import shutil
import subprocess
import sys
import sysconfig
from pathlib import Path

import pytest

from torchsph import _extensions


def test_backend_env_var_is_validated(monkeypatch):
    monkeypatch.setenv(_extensions.BACKEND_ENV, "fast")
    with pytest.raises(ValueError, match="TORCHSPH_NEIGHBOR_BACKEND must be one of"):
        _extensions.requested_backend()


def test_torch_backend_never_builds(monkeypatch):
    monkeypatch.setenv(_extensions.BACKEND_ENV, "torch")
    import torch

    assert _extensions.backend_for(torch.device("cpu")) == "torch"


def test_missing_compiler_falls_back_with_one_warning(tmp_path):
    # A fresh interpreter with no compiler on PATH and an empty cache: import works,
    # the first compiled request warns once and the pure-torch path runs.
    code = (
        "import warnings, torch, torchsph\n"
        "from torchsph.neighbors import find_neighbors\n"
        "x = torch.rand(50, 3)\n"
        "with warnings.catch_warnings(record=True) as w:\n"
        "    warnings.simplefilter('always')\n"
        "    a = find_neighbors(x, x, 0.3, 64, 512)\n"
        "    b = find_neighbors(x, x, 0.3, 64, 512)\n"
        "msgs = [str(m.message) for m in w if 'neighbour search unavailable' in str(m.message)]\n"
        "assert len(msgs) == 1, msgs\n"
        "assert torch.equal(a.index, b.index)\n"
        "print('fallback ok')\n"
    )
    env = {"PATH": str(tmp_path), "TORCHSPH_CACHE_DIR": str(tmp_path / "cache"), "HOME": str(tmp_path)}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
    assert out.returncode == 0, out.stderr
    assert "fallback ok" in out.stdout


@pytest.mark.slow
@pytest.mark.skipif(shutil.which("nvcc") is None, reason="nvcc not installed")
def test_cuda_source_compiles(tmp_path):
    """The CUDA kernel compiles with nvcc against this torch's headers (runs only on a GPU)."""
    from torch.utils.cpp_extension import include_paths

    src = Path(_extensions.__file__).parent / "csrc" / "neighbors_cuda.cu"
    inc = [f"-I{p}" for p in include_paths() + [sysconfig.get_paths()["include"]]]
    cmd = ["nvcc", "-std=c++17", "-O1", "-c", str(src), "-o", str(tmp_path / "n.o"), "-Xcompiler", "-fPIC"]
    cmd += inc + ["-DTORCH_EXTENSION_NAME=torchsph_cuda_check", "-D_GLIBCXX_USE_CXX11_ABI=1"]
    out = subprocess.run(cmd, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr[-3000:]
    assert (tmp_path / "n.o").stat().st_size > 0
