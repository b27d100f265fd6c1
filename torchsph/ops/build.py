"""Lazy, cached builds of the compiled kernels (``torch.utils.cpp_extension``).

Nothing is compiled at import. The first call that needs a compiled kernel builds it with
``torch.utils.cpp_extension.load`` (ninja) into a cache folder keyed by the torch version,
the CUDA version, the machine architecture and a hash of the sources, with at most as many
build jobs as the machine has cores. Which kernel a call gets, and what happens when a
build fails, is decided in :mod:`torchsph.ops.backends`.

Environment: ``TORCHSPH_CACHE_DIR``, the cache root (default ``~/.cache/torchsph``).
"""

from __future__ import annotations

import hashlib
import os
import platform
from pathlib import Path

import torch

SOURCE_DIR = Path(__file__).resolve().parent.parent / "csrc"
#: Sources of each extension: one folder per op under ``csrc/``, plus the shared headers.
CPU_SOURCES = [SOURCE_DIR / "neighbors" / "neighbors_cpu.cpp", SOURCE_DIR / "pairs" / "pairs_cpu.cpp"]
CUDA_SOURCES = [SOURCE_DIR / "neighbors" / "neighbors_cuda.cu", SOURCE_DIR / "pairs" / "pairs_cuda.cu"]
#: Compiler flags of each CPU instruction set (every AVX2 CPU also has POPCNT).
ISA_FLAGS = {"avx2": ["-mavx2", "-mpopcnt"], "baseline": []}


def _source_hash(paths) -> str:
    h = hashlib.sha256()
    for p in paths:
        h.update(p.read_bytes())
    for header in sorted(SOURCE_DIR.rglob("*.h")):  # a header change rebuilds every extension
        h.update(header.read_bytes())
    return h.hexdigest()[:12]


def cache_root() -> Path:
    """Root of the build cache (``TORCHSPH_CACHE_DIR`` or ``~/.cache/torchsph``)."""
    return Path(os.environ.get("TORCHSPH_CACHE_DIR", Path.home() / ".cache" / "torchsph"))


def build_directory(kind: str, sources) -> Path:
    """Cache folder for one build, keyed by torch, CUDA, architecture and sources."""
    key = f"{kind}-torch{torch.__version__}-cuda{torch.version.cuda}-{platform.machine()}-{_source_hash(sources)}"
    d = cache_root() / "extensions" / key.replace("+", "_")
    d.mkdir(parents=True, exist_ok=True)
    return d


def load(kind: str, sources, **kwargs):
    """Build (or load from the cache) the extension ``kind`` from ``sources``."""
    from torch.utils import cpp_extension

    os.environ.setdefault("MAX_JOBS", str(os.cpu_count() or 1))
    directory = build_directory(kind, sources)
    return cpp_extension.load(
        name=f"torchsph_{kind}_{_source_hash(sources)}",
        sources=[str(s) for s in sources],
        extra_include_paths=[str(SOURCE_DIR)],
        build_directory=str(directory),
        verbose=False,
        **kwargs,
    )


def load_cpu(isa: str):
    """Build the CPU extension for instruction set ``isa`` (a key of :data:`ISA_FLAGS`)."""
    if isa not in ISA_FLAGS:
        raise ValueError(f"isa must be one of {tuple(ISA_FLAGS)}, got {isa!r}")
    # std::thread parallelism (see neighbors_cpu.cpp for why not OpenMP); no fused multiply-add,
    # so that squared distances round exactly as torch's separate multiply and add.
    flags = ["-O3", "-pthread", "-ffp-contract=off"] + ISA_FLAGS[isa]
    return load(f"cpu_{isa}", CPU_SOURCES, extra_cflags=flags, extra_ldflags=["-pthread"])


def load_cuda():
    """Build the CUDA extension (``--fmad=false``: squared distances round as torch's)."""
    return load("cuda", CUDA_SOURCES, extra_cuda_cflags=["-O3", "--fmad=false"])
