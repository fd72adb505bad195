"""experiments/diagnostics/{cost_value_probe,critic_drift}.py: their helpers against brute force and by hand."""

from __future__ import annotations

import importlib.util
import itertools
from pathlib import Path

import numpy as np
import pytest
import torch

from connav_env.config import EnvConfig
from connav_env.graph import adjacency, component_labels
from connav_rl.models import ValueNet

DIAGNOSTICS = Path(__file__).resolve().parents[2] / "experiments" / "diagnostics"


def _load(name: str):
    spec = importlib.util.spec_from_file_location(name, DIAGNOSTICS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def probe():
    return _load("cost_value_probe")


@pytest.fixture(scope="module")
def drift():
    return _load("critic_drift")


def test_bottleneck_distance_by_hand(probe):
    line = np.array([[0.0, 0.0], [1.0, 0.0], [3.0, 0.0]])  # links 1 and 2 connect it; 3 is not needed
    assert probe.bottleneck_distance(line) == pytest.approx(2.0)
    square = np.array([[0.0, 0.0], [0.0, 1.0], [1.0, 1.0], [1.0, 0.0]])
    assert probe.bottleneck_distance(square) == pytest.approx(1.0)
    assert probe.bottleneck_distance(np.zeros((1, 2))) == 0.0


def test_bottleneck_distance_is_the_smallest_range_that_connects_the_team(probe):
    """Brute force: the smallest pair distance r at which the R_c = r graph has one component."""
    rng = np.random.default_rng(0)
    pos = rng.uniform(-2, 2, size=(200, 5, 2))
    got = probe.bottleneck_distance(pos)
    for team, value in zip(pos, got):
        lengths = sorted(np.linalg.norm(a - b) for a, b in itertools.combinations(team, 2))
        smallest = next(r for r in lengths if len(set(component_labels(adjacency(team, r)))) == 1)
        assert value == pytest.approx(smallest, rel=1e-12)


def test_margin_features_mark_the_disconnected_team(probe):
    cfg = EnvConfig(n_robots=3)
    obs = np.zeros((2, cfg.obs_dim))
    mates = slice(cfg.obs_dim - 4, cfg.obs_dim)
    obs[0, mates] = [0.5, 0.0, 1.0, 0.0]  # a chain of 0.5 m links: m = 0.5 / R_c
    obs[1, mates] = [0.5, 0.0, 2.5, 0.0]  # its last robot 2 m away: disconnected
    feats = probe.margin_features(obs, cfg)
    m = np.array([0.5, 2.0]) / cfg.comm_range
    np.testing.assert_allclose(feats[:, 1], m)
    np.testing.assert_allclose(feats[:, 5], [0.0, 1.0])
    assert feats[0, 6] > 0 and feats[1, 6] == 0  # lambda2 of the weighted graph: 0 when disconnected


def test_hidden_stats_by_hand(drift):
    torch.manual_seed(0)
    cfg = EnvConfig(n_robots=3)
    net = ValueNet(cfg)
    obs = torch.rand(40, cfg.obs_dim)
    net.centre_inputs(obs + 1)
    stats = drift.hidden_stats(net, obs)
    with torch.no_grad():  # the two hidden layers' pre-activations, by hand through the Sequential
        z1 = net.mlp[0](net.scaler(obs) - net.centre0)
        z2 = net.mlp[2](torch.tanh(z1) - net.centre1)
    assert len(stats) == 2
    for stat, z in zip(stats, (z1, z2)):
        assert stat["saturated"] == pytest.approx(float((torch.tanh(z).abs() > 0.99).double().mean()))
        assert stat["offset"] == pytest.approx(float(z.mean(0).abs().mean()), rel=1e-6)
        assert stat["spread"] == pytest.approx(float(z.std(0).mean()), rel=1e-6)
    # a layer driven far from 0 saturates: every unit-sample of the first layer
    with torch.no_grad():
        net.mlp[0].bias.fill_(50.0)
    assert drift.hidden_stats(net, obs)[0]["saturated"] == 1.0


@pytest.mark.parametrize("held_out", [0, 4, -1])
def test_a_split_without_batches_on_one_side_is_refused_before_any_collection(held_out):
    trained_run = _load("trained_run")
    with pytest.raises(ValueError, match=rf"^held_out must be in 1\.\.3 \(n_batches = 4\), got {held_out}$"):
        trained_run.fit_and_held_out(None, None, None, n_batches=4, held_out=held_out)
