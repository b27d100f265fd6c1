"""A dispatch mode that records host synchronisations, shared by the step tests of several folders.

``tests/`` is on ``sys.path`` (pytest inserts the folder of the root ``conftest.py``), so any
test imports it as ``from sync_detector import SyncDetector``.
"""

from torch.utils._python_dispatch import TorchDispatchMode


class SyncDetector(TorchDispatchMode):
    """Records ATen ops that copy a tensor value to the host (what .item()/bool() do), and
    tensors made from Python data (``torch.tensor(...)``: ``lift_fresh``), which on a GPU
    are host-to-device copies that synchronise the stream and cannot be graph-captured."""

    SYNC_OPS = {"_local_scalar_dense", "is_nonzero", "equal", "nonzero", "item", "lift_fresh", "lift_fresh_copy"}

    def __init__(self):
        super().__init__()
        self.syncs = []

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        name = func.overloadpacket.__name__
        if name in self.SYNC_OPS:
            self.syncs.append(name)
        return func(*args, **(kwargs or {}))
