import pytest
import torch

torch.set_num_threads(2)

DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
_CUDA_SKIP = pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")


def pytest_generate_tests(metafunc):
    if "device" in metafunc.fixturenames:
        params = [pytest.param("cpu"), pytest.param("cuda", marks=[pytest.mark.cuda, _CUDA_SKIP])]
        metafunc.parametrize("device", params)


@pytest.fixture(autouse=True)
def _restore_thread_count():
    """Library calls (``generate --threads 1``, ``simulate --threads``) may change torch's thread
    count; every test starts with the suite's 2 threads, whatever ran before it."""
    threads = torch.get_num_threads()
    yield
    if torch.get_num_threads() != threads:
        torch.set_num_threads(threads)


@pytest.fixture
def one_thread():
    """Run a test on one torch thread (small states run as fast on one, and one thread cannot
    oversubscribe a shared machine); ``_restore_thread_count`` restores the count after."""
    torch.set_num_threads(1)


def pytest_terminal_summary(terminalreporter):
    """Say how many CUDA tests this run skipped (they run only on a GPU: benchmarks/gpu.sh)."""
    skipped = terminalreporter.stats.get("skipped", [])
    cuda = [r for r in skipped if "cuda" in getattr(r, "keywords", {})]
    if cuda:
        terminalreporter.write_line(f"CUDA tests skipped (no CUDA device): {len(cuda)}; run benchmarks/gpu.sh on a GPU")
