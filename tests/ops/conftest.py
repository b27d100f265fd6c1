"""Fixtures of the op tests: the compiled kernels on, and a way to run the torch reference."""

import pytest
import torch

from torchsph.ops import backends


@pytest.fixture
def compiled(monkeypatch, device):
    """The compiled kernels on ``device`` (the ``monkeypatch`` that switched them on): skips,
    with the reason, when the extension cannot be built or ``TORCHSPH_NEIGHBOR_BACKEND=torch``."""
    if backends.requested_backend() == "torch":
        pytest.skip("TORCHSPH_NEIGHBOR_BACKEND=torch: compiled kernels are off")
    monkeypatch.setenv(backends.BACKEND_ENV, "auto")
    try:
        ext = backends.extension_for(torch.device(device))
    except Exception as exc:  # pragma: no cover - depends on the machine
        pytest.skip(f"compiled extension unavailable: {exc}")
    if ext is None:
        pytest.skip(f"compiled extension unavailable on {device}")
    return monkeypatch


@pytest.fixture
def reference(compiled):
    """``reference(fn)``: ``fn()`` with the compiled kernels switched off (the torch reference runs)."""

    def run(fn):
        compiled.setenv(backends.BACKEND_ENV, "torch")
        try:
            return fn()
        finally:
            compiled.setenv(backends.BACKEND_ENV, "auto")

    return run
