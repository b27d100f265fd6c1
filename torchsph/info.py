"""Environment report for ``torchsph info``: versions, devices and backends."""

from __future__ import annotations

import platform

import torch

from . import __version__
from .neighbors import available_backends

#: What has actually been run on a GPU. Update only after a real run (README, CHANGELOG).
CUDA_VERIFIED = False


def environment_info() -> dict:
    """A JSON-serialisable description of this installation."""
    devices = ["cpu"] + [f"cuda:{i} ({torch.cuda.get_device_name(i)})" for i in range(torch.cuda.device_count())]
    try:
        import torch_scatter  # noqa: F401

        scatter = "available"
    except ImportError:
        scatter = "not installed (native torch path)"
    return {
        "torchsph": __version__,
        "python": platform.python_version(),
        "torch": torch.__version__,
        "torch_cuda": torch.version.cuda,
        "cuda_available": torch.cuda.is_available(),
        "devices": devices,
        "threads": torch.get_num_threads(),
        "neighbor_backends": {"available": available_backends(), "cpu": "torch", "cuda": "torch"},
        "cuda_status": "verified on a GPU" if CUDA_VERIFIED else "unverified: never run on a GPU",
        "torch_scatter": scatter,
    }
