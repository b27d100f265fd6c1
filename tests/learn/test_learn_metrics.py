"""Rollout metrics (LagrangeBench definitions), baselines and model rollouts."""

import numpy as np
import pytest
import torch

from torchsph.learn import metrics as M
from torchsph.learn.features import Geometry, Normalization
from torchsph.learn.model import LearnedSimulator, ModelConfig
from torchsph.learn.rollout import baseline_rollout, model_rollout

GEOM = Geometry([[0.0, 10.0], [0.0, 10.0]], [False, False], 0.5)


def test_step_errors_and_horizons_by_hand():
    truth = np.zeros((25, 3, 2))
    pred = np.zeros((25, 3, 2))
    pred[:, 0, 0] = np.arange(25) * 0.1  # error of particle 0 grows by 0.1 per step
    e = M.step_errors(pred, truth)
    np.testing.assert_allclose(e, (np.arange(25) * 0.1) ** 2 / 6)  # mean over 3 particles x 2 components
    m = M.rollout_metrics(pred, truth, sinkhorn=False)
    assert m["mse5"] == pytest.approx(e[:5].mean())
    assert m["mse20"] == pytest.approx(e[:20].mean())
    assert m["mse"] == pytest.approx(e.mean())
    short = M.rollout_metrics(pred[:15], truth[:15], sinkhorn=False)
    assert "mse20" not in short and "mse5" in short  # horizons only when the rollout is longer


def test_periodic_errors_use_the_minimum_image():
    truth = np.full((2, 1, 2), 0.05)
    pred = truth.copy()
    pred[:, 0, 0] = 0.95  # 0.1 m across the seam of a 1 m box
    np.testing.assert_allclose(M.step_errors(pred, truth, [1.0, 0.0]), [0.01 / 2, 0.01 / 2])


def test_kinetic_energy_by_hand():
    x = np.zeros((21, 2, 2))
    x[:, 0, 0] = np.arange(21) * 0.01  # 0.01 m per frame
    x[:, 1, 1] = (np.arange(21) * 0.01) ** 2 * 10
    ek = M.kinetic_energy(x, frame_dt=0.1, dx=0.5, stride=10)
    # frames 0 and 10: v0 = (0.1, 0) m/s; v1 = (0, 10 * ((k+1)^2 - k^2) * 1e-4 / 0.1) m/s
    v1 = lambda k: 10 * ((k + 1) ** 2 - k**2) * 1e-4 / 0.1  # noqa: E731
    expect = [0.25 * (0.1**2 + v1(0) ** 2), 0.25 * (0.1**2 + v1(10) ** 2)]
    np.testing.assert_allclose(ek, expect)
    m = M.rollout_metrics(x, np.zeros_like(x), frame_dt=0.1, dx=0.5, stride=10, sinkhorn=False)
    assert m["e_kin"] == pytest.approx(np.mean(np.square(expect)))


def _ballistic(frames=30, n=4):
    t = torch.arange(frames, dtype=torch.float64)[:, None, None]
    x0 = torch.tensor([[1.0, 5.0], [2.0, 6.0], [3.0, 7.0], [4.0, 8.0]], dtype=torch.float64)[:n]
    v = torch.tensor([0.02, 0.01], dtype=torch.float64)
    a = torch.tensor([0.0, -0.001], dtype=torch.float64)
    return x0 + v * t + 0.5 * a * t**2, a


def test_baselines_on_constant_acceleration_motion():
    x, a = _ballistic()
    kin = torch.tensor([False, False, False, True])
    x[:, 3] = torch.tensor([9.0, 9.0], dtype=torch.float64) + 0.001 * torch.arange(30)[:, None]  # kinematic path
    ca = baseline_rollout("constant_acceleration", x, kin, 6, GEOM)
    cv = baseline_rollout("constant_velocity", x, kin, 6, GEOM)
    truth = x[6:]
    torch.testing.assert_close(ca, truth)  # exact for constant acceleration
    k = torch.arange(1, 25, dtype=torch.float64)[:, None]
    torch.testing.assert_close((truth - cv)[:, :3], (a * k * (k + 1) / 2)[:, None, :].expand(-1, 3, -1))
    torch.testing.assert_close(cv[:, 3], truth[:, 3])  # kinematic particles follow the ground truth
    with pytest.raises(ValueError, match="baseline"):
        baseline_rollout("linear", x, kin, 6, GEOM)


def test_model_predicting_the_mean_acceleration_rolls_out_constant_velocity():
    x, _ = _ballistic()
    x = x.float()
    kin = torch.tensor([False, False, True, False])
    norm = Normalization([0.0, 0.0], [0.01, 0.01], [0.0, 0.0], [0.001, 0.001], noise_std=0.0)
    model = LearnedSimulator(
        ModelConfig(latent_size=8, hidden_size=8, hidden_layers=1, message_passing_steps=1, embedding_size=2),
        norm,
        GEOM,
        graph_backend="torch",
    )
    last = model.network.decoder[-1]
    with torch.no_grad():
        last.weight.zero_()
        last.bias.zero_()
    types = torch.tensor([5, 5, 3, 5])
    pred = model_rollout(model, x, types, kin)
    cv = baseline_rollout("constant_velocity", x, kin, 6, GEOM)
    assert pred.shape == (24, 4, 2)
    torch.testing.assert_close(pred, cv, rtol=0, atol=1e-5)
    torch.testing.assert_close(pred[:, 2], x[6:, 2])


def test_sinkhorn_only_with_the_optional_dependency():
    a = np.random.default_rng(0).random((3, 10, 2))
    m = M.rollout_metrics(a, a)
    assert ("sinkhorn" in m) == M.sinkhorn_available()
    if M.sinkhorn_available():
        assert m["sinkhorn"] == pytest.approx(0.0, abs=1e-6)
        b = a + 0.3
        assert M.rollout_metrics(b, a)["sinkhorn"] > 0.01


def test_average_and_table():
    rows = [{"mse": 1.0, "mse5": 2.0}, {"mse": 3.0}]
    assert M.average(rows) == {"mse": 2.0}
    table = M.format_table({"gns": {"mse": 1e-3}, "constant_velocity": {"mse": 2e-3, "e_kin": 4.0}})
    assert "constant_velocity" in table and "e_kin" in table and "1.0000e-03" in table
