"""Learned simulators (GNS, Sanchez-Gonzalez et al. 2020) trained on torchsph datasets.

This layer imports only :mod:`torchsph.data` and the neighbour search (in :mod:`.graph`),
never the solver. Modules: :mod:`.features` (inputs, normalisation, noise, integration),
:mod:`.graph` (radius graphs), :mod:`.model` (encoder-processor-decoder),
:mod:`.data` (dataset folders in the three formats), :mod:`.rollout` (rollouts and
baselines), :mod:`.metrics` (LagrangeBench metrics), :mod:`.plots` (pictures),
:mod:`.config` (TOML configs), :mod:`.train` (training), :mod:`.distributed` (DDP),
:mod:`.checkpoints`, :mod:`.evaluate` (rollouts and metrics over a split);
the ``train`` and ``rollout`` commands are :mod:`torchsph.cli.train`.
"""

from .config import load as load_config
from .data import GNS, LAGRANGEBENCH, DatasetFolder, collate
from .evaluate import rollout_from_checkpoint
from .features import Geometry, Normalization
from .graph import RadiusGraph
from .model import EncodeProcessDecode, LearnedSimulator, ModelConfig
from .train import Trainer, train_from_config

__all__ = [
    "GNS",
    "LAGRANGEBENCH",
    "DatasetFolder",
    "EncodeProcessDecode",
    "Geometry",
    "LearnedSimulator",
    "ModelConfig",
    "Normalization",
    "RadiusGraph",
    "Trainer",
    "collate",
    "load_config",
    "rollout_from_checkpoint",
    "train_from_config",
]
