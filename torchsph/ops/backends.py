"""The one place that decides what runs: compiled kernel or pure torch, the CPU instruction
set, and which optional dependencies are present.

Every layer asks here (never by importing an optional package itself):

* :func:`resolve_backend` / :func:`backend_for`: ``"compiled"`` or ``"torch"`` for a device;
* :func:`cpu_extension` / :func:`cuda_extension`: the built extension module, or ``None``;
  :func:`call_kernel` runs one of its entry points on a device;
* :func:`fused_allowed`: whether a family of fused ops runs on a device (compiled there, not
  pinned to the reference by :func:`implementation`, and past its self-check, see below);
* :func:`kernels_checked`: whether a family of compiled kernels passed its self-check on a
  device (see "Self-checks" below);
* :func:`torch_scatter_available`, :func:`h5py_available`: optional packages.

Environment:
    TORCHSPH_NEIGHBOR_BACKEND: ``auto`` (default: compiled where it builds, else torch),
        ``torch`` (never compile) or ``compiled`` (fail loudly when it cannot be built).
    TORCHSPH_CPU_ISA: instruction set of the CPU kernels: ``auto`` (default: ``avx2`` where
        torch reports an AVX2 or AVX-512 CPU, else ``baseline``), ``avx2`` or ``baseline``
        (the compiler's default target: SSE2 on x86-64). Each gets its own cached build.
    TORCHSPH_CACHE_DIR: build cache root, see :mod:`torchsph.ops.build`.

Where a compiled kernel comes from: the module built at install time (``TORCHSPH_BUILD_EXT=1``,
in ``torchsph/_ext/``) when its record matches this torch, machine, instruction set and
sources; otherwise the lazy build into the cache, after one warning that says why the
prebuilt module was not used (nothing is said when the install had none).
:func:`extension_origin` tells which one a kind came from.

When a build fails in ``auto`` mode, one warning names the reason and the pure-torch path
runs; in ``compiled`` mode the failure is raised.

Self-checks: on the device types of :data:`CHECKED_DEVICE_TYPES` (CUDA, whose kernels this
project's CI compiles but cannot run), a family of kernels (``"neighbors"``: the neighbour
search; ``"pair_sum"``: the fused SPH sums; ``"grid_transfer"``: the vorticity grids' transfers)
runs by default only after its check (registered with :func:`register_check` by the layer that
owns the reference: :mod:`torchsph.spatial.search_check`, :mod:`torchsph.sph.pair_check`,
:mod:`torchsph.vorticity.transfer_check`) compared it with the pure-torch reference on that
device and found no difference. The outcome is recorded in the cache (``<cache>/checks/``, one
JSON file per kernel build, family and GPU model), so the check runs once per build and GPU; a
failed check (a difference, or an exception inside it) warns once, names what differed and
leaves the family on the reference (``compiled`` mode raises instead). Delete the record to
check again.
"""

from __future__ import annotations

import contextlib
import datetime
import importlib.util
import json
import os
import platform
import warnings
from collections.abc import Callable, Iterator
from pathlib import Path

import torch

from . import build

BACKEND_ENV = "TORCHSPH_NEIGHBOR_BACKEND"
#: What a caller may ask for (and what ``TORCHSPH_NEIGHBOR_BACKEND`` may say).
BACKEND_CHOICES = ("auto", "torch", "compiled")
ISA_ENV = "TORCHSPH_CPU_ISA"
ISA_CHOICES = ("auto",) + tuple(build.ISA_FLAGS)
ISA_FLAGS = build.ISA_FLAGS

_cache: dict[str, object] = {}
_origin: dict[str, str] = {}
_warned: set[str] = set()

#: Device types whose compiled kernels run by default only after their self-check passed.
CHECKED_DEVICE_TYPES = ("cuda",)
#: family -> check(device) returning what differed from the reference (empty: passed).
_checks: dict[str, Callable[[torch.device], list[str]]] = {}
#: (family, device) -> outcome in this process.
_checked: dict[tuple[str, str], bool] = {}
#: family -> "reference" or "fused" while an :func:`implementation` block pins it.
_pinned: dict[str, str] = {}


def requested_backend() -> str:
    """``TORCHSPH_NEIGHBOR_BACKEND``, validated (default ``"auto"``)."""
    value = os.environ.get(BACKEND_ENV, "auto").strip().lower() or "auto"
    if value not in BACKEND_CHOICES:
        raise ValueError(f"{BACKEND_ENV} must be one of {BACKEND_CHOICES}, got {value!r}")
    return value


def cpu_isa() -> str:
    """Instruction set the CPU kernels are built for: ``"avx2"`` or ``"baseline"``."""
    value = os.environ.get(ISA_ENV, "auto").strip().lower() or "auto"
    if value not in ISA_CHOICES:
        raise ValueError(f"{ISA_ENV} must be one of {ISA_CHOICES}, got {value!r}")
    return build.native_isa() if value == "auto" else value


def _warn_once(key: str, message: str) -> None:
    if key not in _warned:
        _warned.add(key)
        warnings.warn(message, RuntimeWarning, stacklevel=4)


def _load(kind: str, lazy):
    """The module of ``kind``: the install-time build where it fits, else ``lazy()``."""
    path, reason = build.prebuilt(kind)
    if path is not None:
        try:
            module = build.import_prebuilt(kind, path)
        except ImportError as exc:
            reason = f"importing {path} failed: {exc}"
        else:
            _origin[kind] = f"prebuilt at install time: {path}"
            return module
    if reason is not None:
        _warn_once(
            f"prebuilt-{kind}",
            f"torchsph: the install-time build of the {kind} kernels is not used ({reason}); "
            "building them on first use instead. Reinstall with TORCHSPH_BUILD_EXT=1 (and TORCHSPH_BUILD_EXT_ISA=all "
            "for every instruction set) to prebuild for this torch and CPU, or run `torchsph build-ext`.",
        )
    module = lazy()
    library = build.cached_library(kind, build.sources_of(kind))
    _origin[kind] = f"built on first use, cached at {library}"
    return module


def _get(kind: str, loader):
    if kind in _cache:
        return _cache[kind]
    mode = requested_backend()
    module = None
    if mode != "torch":
        try:
            module = _load(kind, loader)
        except Exception as exc:  # compiler missing, build error, ...
            if mode == "compiled":
                raise RuntimeError(f"the compiled {kind} kernels could not be built: {exc}") from exc
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            _origin[kind] = f"unavailable ({first})"
            _warn_once(
                kind,
                f"torchsph: compiled {kind} kernels unavailable ({first}); using the pure-torch "
                f"implementation. Set {BACKEND_ENV}=torch to silence this.",
            )
    _cache[kind] = module
    return module


def extension_origin(kind: str) -> str | None:
    """Where the loaded module of ``kind`` (``cpu_<isa>`` or ``cuda``) came from: the
    install-time build, the lazy build's cache, or why it is unavailable; ``None`` before
    anything asked for it (or when ``TORCHSPH_NEIGHBOR_BACKEND=torch``)."""
    return _origin.get(kind)


def prebuilt_summary() -> str:
    """One line on the install-time build: what it holds and for which torch, or that there is none."""
    try:
        record = build.read_prebuilt_record()
    except (OSError, ValueError) as exc:
        return f"unreadable record in {build.PREBUILT_DIR} ({exc})"
    if record is None:
        return "none (kernels are built on first use; install with TORCHSPH_BUILD_EXT=1 to prebuild)"
    kinds = ", ".join(sorted(record.get("modules", {}))) or "nothing"
    return f"{kinds} for torch {record.get('torch')} (CUDA {record.get('cuda')}) in {build.PREBUILT_DIR}"


def cpu_extension(isa: str | None = None):
    """The compiled CPU module for ``isa`` (default :func:`cpu_isa`), or ``None`` (pure torch)."""
    isa = cpu_isa() if isa is None else isa
    if isa not in ISA_FLAGS:
        raise ValueError(f"isa must be one of {tuple(ISA_FLAGS)}, got {isa!r}")
    return _get(build.cpu_kind(isa), lambda: build.load_cpu(isa))


def cuda_extension():
    """The compiled CUDA module, or ``None`` (no CUDA, or it could not be built)."""
    if not torch.cuda.is_available():
        return None
    return _get("cuda", build.load_cuda)


def extension_for(device: torch.device):
    """The compiled module for ``device``'s type, or ``None``."""
    device = torch.device(device)
    if device.type == "cpu":
        return cpu_extension()
    return cuda_extension() if device.type == "cuda" else None


def call_kernel(device, name: str, *args, fallback: str):
    """Run the compiled entry point ``<name>_cpu`` or ``<name>_cuda`` (given the current CUDA
    stream as its last argument) of ``device``'s extension with ``args``.

    Raises ``RuntimeError`` naming ``name`` and ``fallback`` (what the caller's layer does
    instead) when no compiled extension exists for the device type.
    """
    device = torch.device(device)
    ext = extension_for(device)
    if ext is None:
        raise RuntimeError(
            f"the compiled {name} kernels are not available on {device.type} (torchsph.ops.backends.backend_for "
            f"says why); {fallback}"
        )
    lib = getattr(torch.ops, ext.__name__)
    if device.type == "cpu":
        return getattr(lib, f"{name}_cpu")(*args)
    with torch.cuda.device(device):
        return getattr(lib, f"{name}_cuda")(*args, torch.cuda.current_stream().cuda_stream)


def backend_for(device: torch.device) -> str:
    """Name of the backend that runs on ``device`` (builds the extension if needed)."""
    if requested_backend() == "torch":
        return "torch"
    return "compiled" if extension_for(torch.device(device)) is not None else "torch"


# torch.compile treats the decision as a constant of the traced graph (it is one for the
# process: the environment and the cached builds), so the step traces with fullgraph=True.
@torch.compiler.assume_constant_result
def resolve_backend(backend: str, device: torch.device) -> str:
    """``backend`` (one of :data:`BACKEND_CHOICES`) as what runs on ``device``.

    ``"auto"`` becomes ``"compiled"`` where it builds, else ``"torch"``; the environment
    variable ``TORCHSPH_NEIGHBOR_BACKEND=torch`` forces pure torch everywhere.
    """
    if backend not in BACKEND_CHOICES:
        raise ValueError(f"backend must be one of {list(BACKEND_CHOICES)}, got {backend!r}")
    if requested_backend() == "torch":
        return "torch"
    if backend == "auto":
        return backend_for(torch.device(device))
    return backend


@contextlib.contextmanager
def implementation(family: str, which: str) -> Iterator[None]:
    """Within the block, run kernel ``family``'s pure-torch ``"reference"`` everywhere, or its
    ``"fused"`` ops wherever they are compiled and fit the call, without waiting for the self-check
    (the check itself, tests, comparisons)."""
    if which not in ("reference", "fused"):
        raise ValueError(f"implementation must be 'reference' or 'fused', got {which!r}")
    before = _pinned.get(family)
    _pinned[family] = which
    try:
        yield
    finally:
        if before is None:
            _pinned.pop(family, None)
        else:
            _pinned[family] = before


def fused_allowed(family: str, device: torch.device) -> bool:
    """True when the fused ops of kernel ``family`` run on ``device`` (the caller has checked that
    the call fits them): compiled kernels for the device (:func:`resolve_backend`), no
    :func:`implementation` block pinning the reference, and the family's self-check passed there
    (:func:`kernels_checked`) unless a block pins the fused side."""
    pin = _pinned.get(family)
    if pin == "reference" or resolve_backend("auto", device) != "compiled":
        return False
    return pin == "fused" or kernels_checked(family, device)


#: (rtol, atol as a fraction of the largest reference magnitude) of the self-checks, per dtype.
CHECK_TOLERANCES = {torch.float64: (1e-9, 1e-9), torch.float32: (2e-5, 2e-5)}
#: The dtypes a self-check runs in, and whether it compares input gradients in each.
CHECK_DTYPES = {torch.float64: True, torch.float32: False}


def check_difference(got: torch.Tensor, want: torch.Tensor) -> str | None:
    """For a self-check: how far ``got`` is from the reference ``want`` when beyond
    :data:`CHECK_TOLERANCES` of its dtype (or not finite), else ``None``."""
    rtol, atol = CHECK_TOLERANCES[got.dtype]
    scale = float(want.abs().max()) if want.numel() else 0.0
    if not bool(torch.isfinite(got).all()):
        return "non-finite values"
    if bool(((got - want).abs() > atol * scale + rtol * want.abs()).any()):
        return f"max |difference| {float((got - want).abs().max()):.3g} (largest reference value {scale:.3g})"
    return None


def check_dtypes_and_dims(device, dims, check_case) -> list[str]:
    """A self-check's report: ``check_case(device, dtype, gradients, dim) -> [line, ...]`` over
    every dtype of :data:`CHECK_DTYPES` (``gradients``: whether to compare input gradients) and
    every dimension in ``dims``, concatenated."""
    device = torch.device(device)
    return [
        line for dtype, grads in CHECK_DTYPES.items() for dim in dims for line in check_case(device, dtype, grads, dim)
    ]


def check_lines(label: str, got, want, got_grads=(), want_grads=()) -> list[str]:
    """A self-check's report for one case: a line per output (``got`` / ``want``: a tensor or a
    tuple of tensors) and per input gradient (``(name, tensor)`` pairs) beyond the tolerance."""
    got, want = (got, want) if isinstance(got, tuple) else ((got,), (want,))
    lines = [f"{label}: values, {why}" for a, b in zip(got, want) if (why := check_difference(a, b)) is not None]
    for (name, a), (_, b) in zip(got_grads, want_grads):
        if (why := check_difference(a, b)) is not None:
            lines.append(f"{label}: d/d{name}, {why}")
    return lines


def register_check(family: str, check: Callable[[torch.device], list[str]]) -> None:
    """Register ``check(device) -> [difference, ...]`` as the self-check of kernel ``family``."""
    _checks[family] = check


def check_record_path(family: str, device: torch.device) -> Path:
    """Where the outcome of ``family``'s check on ``device`` is recorded: one file per kernel
    build (torch, CUDA, sources), family and device model."""
    device = torch.device(device)
    kind = "cuda" if device.type == "cuda" else build.cpu_kind(cpu_isa())
    model = torch.cuda.get_device_name(device) if device.type == "cuda" else platform.processor() or "cpu"
    model = "".join(c if c.isalnum() else "_" for c in model)
    build_key = f"torch{torch.__version__}-cuda{torch.version.cuda}-{build.module_name(kind, build.sources_of(kind))}"
    return build.cache_root() / "checks" / f"{family}-{build_key}-{model}.json".replace("+", "_")


def registered_checks() -> tuple[str, ...]:
    """The kernel families with a registered self-check, in registration order."""
    return tuple(_checks)


def _read_record(path: Path) -> dict | None:
    """A check's record, or ``None`` when there is none or it cannot be read (then it is run again)."""
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def _check_record(family: str, device: torch.device, fresh: bool = False) -> dict:
    """The record of ``family``'s check on ``device``: read from the cache, or (when there is
    none, or ``fresh``) made by running the check and written there."""
    path = check_record_path(family, device)
    record = None if fresh else _read_record(path)
    if record is not None:
        return record
    if family not in _checks:
        raise RuntimeError(f"no self-check is registered for the {family} kernels")
    try:  # with autograd on, even when the first fused call comes under no_grad or inference_mode
        with torch.inference_mode(False), torch.enable_grad():
            differences = [str(d) for d in _checks[family](device)]
    except Exception as exc:  # a kernel that raises has failed its check too
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
        differences = [f"the check raised {type(exc).__name__}: {first}"]
    record = {
        "family": family,
        "device": str(device),
        "record": path.name,
        "passed": not differences,
        "differences": differences,
        "torch": torch.__version__,
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_name(f"{path.name}.{os.getpid()}.tmp")  # concurrent processes never read half a record
    partial.write_text(json.dumps(record, indent=1))
    os.replace(partial, path)
    return record


def _run_check(family: str, device: torch.device) -> bool:
    """Whether ``family`` passed on ``device``; a failure warns once (raises in ``compiled`` mode)."""
    record = _check_record(family, device)
    if record.get("passed"):
        return True
    message = (
        f"torchsph: the compiled {family} kernels on {device} failed their check against the pure-torch "
        f"reference ({'; '.join(record.get('differences', [])) or 'no details'}; recorded in "
        f"{check_record_path(family, device)})"
    )
    if requested_backend() == "compiled":
        raise RuntimeError(message)
    _warn_once(f"check-{family}-{device}", message + "; using the reference. Delete the record to check again.")
    return False


def check_status(family: str, device: torch.device) -> str:
    """What the cache records of ``family``'s check on ``device``: ``"passed"``,
    ``"failed: <differences>"``, or ``"not checked yet"`` (read only; runs nothing)."""
    record = _read_record(check_record_path(family, device))
    if record is None:
        return "not checked yet"
    return "passed" if record.get("passed") else "failed: " + "; ".join(record.get("differences", []))


def recheck(family: str, device: torch.device) -> list[str]:
    """Run ``family``'s check on ``device`` again (replacing its record); returns the differences."""
    device = torch.device(device)
    _checked.pop((family, str(device)), None)
    return list(_check_record(family, device, fresh=True)["differences"])


# A constant of a traced graph, as resolve_backend: the outcome is fixed for the process.
@torch.compiler.assume_constant_result
def kernels_checked(family: str, device: torch.device) -> bool:
    """True when kernel ``family`` may run on ``device``: always on device types outside
    :data:`CHECKED_DEVICE_TYPES`; elsewhere once its self-check has passed (run on the first
    call per process and device unless the cache holds its record; see the module docstring).

    The check runs kernels and reads their results on the host: the first call on a CUDA
    device must come outside CUDA-graph capture (the simulator's warm-up steps make it)."""
    device = torch.device(device)
    if device.type not in CHECKED_DEVICE_TYPES:
        return True
    if device.type == "cuda" and device.index is None:
        device = torch.device("cuda", torch.cuda.current_device())
    key = (family, str(device))
    if key not in _checked:
        _checked[key] = _run_check(family, device)
    return _checked[key]


def available_backends() -> list[str]:
    """The backend names a caller may pass."""
    return list(BACKEND_CHOICES)


def torch_scatter_available() -> bool:
    """True when the optional ``torch_scatter`` package can be imported."""
    return importlib.util.find_spec("torch_scatter") is not None


def h5py_available() -> bool:
    """True when ``h5py`` (LagrangeBench ``.h5`` datasets) can be imported."""
    return importlib.util.find_spec("h5py") is not None
