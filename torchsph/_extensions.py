"""Lazy, cached builds of the optional compiled neighbour-search kernels.

Nothing is compiled at import. The first call that asks for a compiled backend builds it
with ``torch.utils.cpp_extension.load`` (ninja), into a cache folder keyed by the torch
version, the CUDA version, the machine architecture and a hash of the sources, with at
most as many build jobs as the machine has cores. When no compiler is available (or the
build fails) a single warning says so and the pure-torch path is used.

Environment:
    TORCHSPH_NEIGHBOR_BACKEND: ``auto`` (default: compiled where it builds, else torch),
        ``torch`` (never compile) or ``compiled`` (fail loudly when it cannot be built).
    TORCHSPH_CPU_ISA: instruction set of the CPU kernel: ``auto`` (default: ``avx2`` where
        torch reports an AVX2 or AVX-512 CPU, else ``baseline``), ``avx2`` or ``baseline``
        (the compiler's default target: SSE2 on x86-64). Each gets its own cached build.
    TORCHSPH_CACHE_DIR: cache root (default ``~/.cache/torchsph``).
"""

from __future__ import annotations

import hashlib
import os
import platform
import warnings
from pathlib import Path

import torch

_SRC = Path(__file__).parent / "csrc"
_CPU_SOURCES = [_SRC / "neighbors_cpu.cpp"]
_CUDA_SOURCES = [_SRC / "neighbors_cuda.cu"]
_cache: dict[str, object] = {}
_warned: set[str] = set()

BACKEND_ENV = "TORCHSPH_NEIGHBOR_BACKEND"
BACKEND_CHOICES = ("auto", "torch", "compiled")
ISA_ENV = "TORCHSPH_CPU_ISA"
ISA_CHOICES = ("auto", "avx2", "baseline")
#: Compiler flags of each CPU instruction set (every AVX2 CPU also has POPCNT).
ISA_FLAGS = {"avx2": ["-mavx2", "-mpopcnt"], "baseline": []}


def requested_backend() -> str:
    value = os.environ.get(BACKEND_ENV, "auto").strip().lower() or "auto"
    if value not in BACKEND_CHOICES:
        raise ValueError(f"{BACKEND_ENV} must be one of {BACKEND_CHOICES}, got {value!r}")
    return value


def cpu_isa() -> str:
    """Instruction set the CPU kernel is built for: ``"avx2"`` or ``"baseline"``."""
    value = os.environ.get(ISA_ENV, "auto").strip().lower() or "auto"
    if value not in ISA_CHOICES:
        raise ValueError(f"{ISA_ENV} must be one of {ISA_CHOICES}, got {value!r}")
    if value != "auto":
        return value
    x86 = platform.machine().lower() in ("x86_64", "amd64")
    return "avx2" if x86 and torch.backends.cpu.get_cpu_capability() in ("AVX2", "AVX512") else "baseline"


def _source_hash(paths) -> str:
    h = hashlib.sha256()
    for p in paths:
        h.update(p.read_bytes())
    return h.hexdigest()[:12]


def build_directory(kind: str, sources) -> Path:
    """Cache folder for one build, keyed by torch, CUDA, architecture and sources."""
    root = Path(os.environ.get("TORCHSPH_CACHE_DIR", Path.home() / ".cache" / "torchsph"))
    key = f"{kind}-torch{torch.__version__}-cuda{torch.version.cuda}-{platform.machine()}-{_source_hash(sources)}"
    d = root / "extensions" / key.replace("+", "_")
    d.mkdir(parents=True, exist_ok=True)
    return d


def _load(kind: str, sources, **kwargs):
    from torch.utils import cpp_extension

    os.environ.setdefault("MAX_JOBS", str(os.cpu_count() or 1))
    directory = build_directory(kind, sources)
    return cpp_extension.load(
        name=f"torchsph_{kind}_{_source_hash(sources)}",
        sources=[str(s) for s in sources],
        build_directory=str(directory),
        verbose=False,
        **kwargs,
    )


def _get(kind: str, loader):
    if kind in _cache:
        return _cache[kind]
    mode = requested_backend()
    module = None
    if mode != "torch":
        try:
            module = loader()
        except Exception as exc:  # compiler missing, build error, ...
            if mode == "compiled":
                raise RuntimeError(f"the compiled {kind} neighbour kernel could not be built: {exc}") from exc
            if kind not in _warned:
                _warned.add(kind)
                first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
                warnings.warn(
                    f"torchsph: compiled {kind} neighbour search unavailable ({first}); using the pure-torch "
                    f"implementation. Set {BACKEND_ENV}=torch to silence this.",
                    RuntimeWarning,
                    stacklevel=3,
                )
    _cache[kind] = module
    return module


def cpu_extension(isa: str | None = None):
    """The compiled CPU module for ``isa`` (default :func:`cpu_isa`), or ``None`` (pure torch)."""
    isa = cpu_isa() if isa is None else isa
    if isa not in ISA_FLAGS:
        raise ValueError(f"isa must be one of {tuple(ISA_FLAGS)}, got {isa!r}")
    # std::thread parallelism (see neighbors_cpu.cpp for why not OpenMP); no fused multiply-add,
    # so that squared distances round exactly as torch's separate multiply and add.
    flags = ["-O3", "-pthread", "-ffp-contract=off"] + ISA_FLAGS[isa]
    kind = f"cpu_{isa}"
    return _get(kind, lambda: _load(kind, _CPU_SOURCES, extra_cflags=flags, extra_ldflags=["-pthread"]))


def cuda_extension():
    """The compiled CUDA module, or ``None`` (no CUDA, or it could not be built)."""
    if not torch.cuda.is_available():
        return None
    # --fmad=false: squared distances round as torch's separate multiply and add.
    return _get("cuda", lambda: _load("cuda", _CUDA_SOURCES, extra_cuda_cflags=["-O3", "--fmad=false"]))


def backend_for(device: torch.device) -> str:
    """Name of the neighbour backend that runs on ``device`` (builds it if needed)."""
    if requested_backend() == "torch":
        return "torch"
    ext = cpu_extension() if device.type == "cpu" else cuda_extension() if device.type == "cuda" else None
    return "compiled" if ext is not None else "torch"
