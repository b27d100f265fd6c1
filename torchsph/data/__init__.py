"""Datasets for learned simulators: formats, statistics, PyTorch datasets and the generator.

Modules: :mod:`.formats` (GNS ``.npz``, LagrangeBench ``.h5``, ``metadata.json``),
:mod:`.stats` (per-frame velocity/acceleration statistics), :mod:`.datasets`
(``torch.utils.data`` views), :mod:`.spec` (TOML specs), :mod:`.families` (random
initial conditions), :mod:`.simulate` (batched runs), :mod:`.generate` (the
``torchsph generate`` command), :mod:`.io` (atomic deterministic writes),
:mod:`.report` (progress bar, TensorBoard).
"""

from .datasets import TrajectoryDataset, WindowDataset
from .formats import read_gns, read_lagrangebench, write_gns, write_lagrangebench
from .spec import DatasetSpec, load_spec, parse_spec
from .stats import RunningStats, trajectory_stats

__all__ = [
    "DatasetSpec",
    "RunningStats",
    "TrajectoryDataset",
    "WindowDataset",
    "load_spec",
    "parse_spec",
    "read_gns",
    "read_lagrangebench",
    "trajectory_stats",
    "write_gns",
    "write_lagrangebench",
]
