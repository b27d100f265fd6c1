"""GNS features, normalisation, noise and integration against hand computations."""

import math

import pytest
import torch

from torchsph.learn import features as F

NORM = F.Normalization(
    vel_mean=[0.001, -0.002], vel_std=[0.01, 0.02], acc_mean=[0.0, -0.0001], acc_std=[0.0003, 0.0004], noise_std=0.0004
)
GEOM = F.Geometry(bounds=[[0.0, 1.0], [0.0, 2.0]], periodic=[False, False], radius=0.1)


def _sequence():
    # two particles, 6 frames; particle 0 moves +x by 0.01 per frame, particle 1 accelerates in y
    t = torch.arange(6, dtype=torch.float64)
    p0 = torch.stack([0.05 + 0.01 * t, torch.full_like(t, 1.0)], -1)
    p1 = torch.stack([torch.full_like(t, 0.5), 1.96 + 0.001 * t**2], -1)
    return torch.stack([p0, p1])  # (2, 6, 2)


def test_node_features_match_hand_computation():
    x = _sequence()
    feats = F.node_features(x, NORM, GEOM)
    assert feats.shape == (2, 5 * 2 + 4) == (2, F.node_feature_size(6, GEOM))
    svx = math.sqrt(0.01**2 + 0.0004**2)
    svy = math.sqrt(0.02**2 + 0.0004**2)
    # particle 0: v = (0.01, 0) every step
    expect0 = [(0.01 - 0.001) / svx, (0.0 + 0.002) / svy] * 5
    # last position (0.10, 1.0): distances lower (1.0, 10 -> clip 1), upper (9 -> 1, 10 -> 1)
    expect0 += [1.0, 1.0, 1.0, 1.0]
    # particle 1: v_y[k] = 0.001 * ((k+1)^2 - k^2) = 0.001 * (2k + 1)
    expect1 = []
    for k in range(5):
        expect1 += [(0.0 - 0.001) / svx, (0.001 * (2 * k + 1) + 0.002) / svy]
    # last position (0.5, 1.985): lower 0.5/0.1 -> 1, 1.985/0.1 -> 1; upper 0.5/0.1 -> 1, 0.015/0.1 = 0.15
    expect1 += [1.0, 1.0, 1.0, (2.0 - 1.985) / 0.1]
    torch.testing.assert_close(feats[0], torch.tensor(expect0, dtype=torch.float64))
    torch.testing.assert_close(feats[1], torch.tensor(expect1, dtype=torch.float64))


def test_boundary_distance_is_clipped_negative_outside():
    x = _sequence()
    x[1, -1] = torch.tensor([1.05, 1.0], dtype=torch.float64)  # 0.05 m beyond the upper x bound
    feats = F.node_features(x, NORM, GEOM)
    assert feats[1, 10].item() == pytest.approx(1.0)  # lower x: 10.5 -> clipped
    assert feats[1, 12].item() == pytest.approx(-0.5)  # upper x: (1 - 1.05) / 0.1


def test_periodic_axes_use_minimum_image_and_have_no_wall_features():
    geom = F.Geometry(bounds=[[0.0, 1.0], [0.0, 1.0]], periodic=[True, False], radius=0.1)
    x = torch.zeros(1, 6, 2, dtype=torch.float64)
    x[0, :, 0] = torch.tensor([0.97, 0.99, 0.01, 0.03, 0.05, 0.07])  # crosses the seam at +0.02 per frame
    x[0, :, 1] = 0.5
    feats = F.node_features(x, NORM, geom)
    assert feats.shape == (1, 10 + 2)
    svx = math.sqrt(0.01**2 + 0.0004**2)
    torch.testing.assert_close(
        feats[0, 0:10:2], torch.full((5,), (0.02 - 0.001) / svx, dtype=torch.float64), rtol=1e-5, atol=1e-9
    )  # 0.97 etc. are not exact in binary
    torch.testing.assert_close(feats[0, 10:], torch.tensor([1.0, 1.0], dtype=torch.float64))
    # edge across the seam: sender at 0.98, receiver at 0.02 -> displacement -0.04 (not 0.96)
    last = torch.tensor([[0.02, 0.5], [0.98, 0.5]], dtype=torch.float64)
    e = F.edge_features(last, torch.tensor([1]), torch.tensor([0]), geom)
    torch.testing.assert_close(e, torch.tensor([[0.04 / 0.1 * -1, 0.0, 0.4]], dtype=torch.float64))


def test_edge_features_hand_computation():
    last = torch.tensor([[0.1, 0.2], [0.13, 0.24]], dtype=torch.float64)
    e = F.edge_features(last, torch.tensor([0, 1]), torch.tensor([1, 0]), GEOM)
    expect = torch.tensor([[-0.3, -0.4, 0.5], [0.3, 0.4, 0.5]], dtype=torch.float64)
    torch.testing.assert_close(e, expect)


def test_acceleration_normalisation_combines_noise():
    acc = torch.tensor([[0.0003, 0.0003]], dtype=torch.float64)
    n = F.normalize_acceleration(acc, NORM)
    expect = torch.tensor(
        [[0.0003 / math.sqrt(0.0003**2 + 0.0004**2), 0.0004 / math.sqrt(0.0004**2 + 0.0004**2)]], dtype=torch.float64
    )
    torch.testing.assert_close(n, expect)
    torch.testing.assert_close(F.denormalize_acceleration(n, NORM), acc)


def test_integrate_inverts_target_acceleration():
    x = _sequence()
    nxt = torch.tensor([[0.111, 1.002], [0.49, 1.99]], dtype=torch.float64)
    a = F.target_acceleration(nxt, x, GEOM)
    # hand: particle 0: next v = (0.011, 0.002), last v = (0.01, 0) -> a = (0.001, 0.002)
    torch.testing.assert_close(a[0], torch.tensor([0.001, 0.002], dtype=torch.float64))
    torch.testing.assert_close(F.integrate(x, a, GEOM), nxt)


def test_random_walk_noise_statistics():
    g = torch.Generator().manual_seed(0)
    noise = F.random_walk_noise((20000, 6, 2), 0.01, g, dtype=torch.float64)
    assert torch.equal(noise[:, 0], torch.zeros(20000, 2, dtype=torch.float64))
    v = noise[:, 1:] - noise[:, :-1]
    # the last velocity's noise has std noise_std; the first 1/sqrt(5) of it
    assert v[:, -1].std().item() == pytest.approx(0.01, rel=0.03)
    assert v[:, 0].std().item() == pytest.approx(0.01 / math.sqrt(5), rel=0.03)
    # increments are independent: velocity noise is a random walk
    inc = v[:, 1:] - v[:, :-1]
    assert abs(torch.corrcoef(torch.stack([inc[:, 0, 0], inc[:, 1, 0]]))[0, 1].item()) < 0.03


def test_normalization_errors_name_the_key():
    with pytest.raises(ValueError, match="acc_std"):
        F.Normalization([0, 0], [1, 1], [0, 0], [1, 0])
    with pytest.raises(ValueError, match="vel_std"):
        F.Normalization.from_metadata({"vel_mean": [0], "acc_mean": [0], "acc_std": [1]})
    with pytest.raises(ValueError, match="radius"):
        F.Geometry([[0, 1], [0, 1]], [False, False], 0.0)
