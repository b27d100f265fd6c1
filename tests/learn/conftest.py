import pytest
import torch


@pytest.fixture(autouse=True)
def _one_thread():
    """Tiny graphs run as fast on one thread, and one thread cannot oversubscribe a shared 2-core machine."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)
