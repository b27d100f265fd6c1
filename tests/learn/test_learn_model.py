"""The GNS network: published structure, configurable sizes, batching, and the GNS-10-128 smoke test."""

import pytest
import torch
from torch import nn

from torchsph.learn import config as C
from torchsph.learn.features import Geometry, Normalization
from torchsph.learn.model import MLP, LearnedSimulator, ModelConfig
from torchsph.learn.synthetic import write_synthetic
from torchsph.learn.train import Trainer

NORM = Normalization([0.0, 0.0], [0.01, 0.01], [0.0, 0.0], [0.001, 0.001])
GEOM = Geometry([[0.0, 1.0], [0.0, 1.0]], [False, False], 0.1)


def test_gns_10_128_structure():
    m = LearnedSimulator(ModelConfig.gns_10_128(), NORM, GEOM)
    net = m.network
    assert len(net.processor) == 10
    blocks = {id(b.edge_mlp[0].weight) for b in net.processor}
    assert len(blocks) == 10  # unshared weights
    # encoders and processor MLPs: 2 hidden layers of 128 and LayerNorm; decoder without LayerNorm
    for mlp in (net.node_encoder, net.edge_encoder, net.processor[0].edge_mlp, net.processor[0].node_mlp):
        linears = [x for x in mlp if isinstance(x, nn.Linear)]
        assert [lin.out_features for lin in linears] == [128, 128, 128]
        assert isinstance(mlp[-1], nn.LayerNorm)
    assert not any(isinstance(x, nn.LayerNorm) for x in net.decoder)
    assert net.decoder[-1].out_features == 2
    # node input: 5 velocities x 2 + 4 wall distances + a 16-wide type embedding; edge input: dim + 1
    assert net.node_encoder[0].in_features == 10 + 4 + 16
    assert net.edge_encoder[0].in_features == 3
    assert net.processor[0].edge_mlp[0].in_features == 3 * 128
    assert net.processor[0].node_mlp[0].in_features == 2 * 128
    assert m.embedding.weight.shape == (9, 16)


def test_sizes_are_configurable():
    c = ModelConfig(
        latent_size=32, hidden_size=24, hidden_layers=3, message_passing_steps=4, embedding_size=0, input_length=4
    )
    m = LearnedSimulator(c, NORM, GEOM)
    assert m.embedding is None and len(m.network.processor) == 4
    assert [x.out_features for x in m.network.node_encoder if isinstance(x, nn.Linear)] == [24, 24, 24, 32]
    assert m.network.node_encoder[0].in_features == 3 * 2 + 4
    assert ModelConfig.gns_5_64().latent_size == 64 and ModelConfig.gns_5_64().message_passing_steps == 5
    with pytest.raises(ValueError, match="model.latent_size"):
        ModelConfig(latent_size=0)
    assert isinstance(MLP(3, 4, 0, 5)[0], nn.Linear)


def test_batched_prediction_equals_separate_predictions():
    torch.manual_seed(0)
    m = LearnedSimulator(
        ModelConfig(latent_size=16, hidden_size=16, message_passing_steps=2), NORM, GEOM, graph_backend="torch"
    )
    g = torch.Generator().manual_seed(3)
    a = 0.3 + 0.4 * torch.rand(30, 1, 2, generator=g) + 0.002 * torch.arange(6.0)[None, :, None]
    b = a[:20].clone()  # overlapping in space: must not connect across trajectories
    ta, tb = torch.full((30,), 5), torch.full((20,), 5)
    joint = m(torch.cat([a, b]), torch.cat([ta, tb]), torch.repeat_interleave(torch.arange(2), torch.tensor([30, 20])))
    torch.testing.assert_close(joint[:30], m(a, ta), rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(joint[30:], m(b, tb), rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="num_particle_types"):
        m(a, torch.full((30,), 9))
    with pytest.raises(ValueError, match="positions must have shape"):
        m(a[:, :5], ta)


def test_gns_10_128_ten_step_smoke(tmp_path):
    data = tmp_path / "data"
    write_synthetic(data, "torchsph", splits={"train": 2, "valid": 1, "test": 1}, frames=12, seed=4)
    cfg = C.resolve(
        {
            "data": {"path": str(data)},
            "model": {"preset": "gns-10-128", "graph_backend": "torch"},
            "train": {"steps": 10, "batch_size": 2},
            "eval": {"every": 0, "test_at_end": True, "val_windows": 8},
            "log": {"out": str(tmp_path / "run"), "checkpoint_every": 5, "tensorboard": False, "progress": False},
        }
    )
    trainer = Trainer(cfg)
    assert sum(p.numel() for p in trainer.model.parameters()) > 1_000_000
    summary = trainer.run()
    assert summary["step"] == 10 and len(trainer.history) == 10
    assert all(torch.isfinite(torch.tensor(v)) for _, v in trainer.history)
    assert summary["test"]["gns"]["nan_free"] == 1.0
    assert (tmp_path / "run" / "checkpoints" / "step_00000010.pt").is_file()
    assert (tmp_path / "run" / "metrics_test.json").is_file()
