"""The experimental dense cost `connav_rl.costs`: brute-force spanning trees, the env's graph, hand cases."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch

from connav_env.graph import connected as graph_connected
from connav_rl.costs import bottleneck_distance, stretch_cost, team_stretch_cost
from tests.env.test_maps import connected as bfs_connected


def _bottleneck_brute_force(points: np.ndarray) -> float:
    """Float64: the smallest range at which the points' graph is connected, over all candidate ranges."""
    n = len(points)
    if n == 1:
        return 0.0
    dist = np.linalg.norm(points[:, None] - points[None], axis=-1)
    for r in sorted(dist[i, j] for i, j in itertools.combinations(range(n), 2)):
        if bfs_connected(points, r):  # the maps tests' breadth-first search
            return float(r)
    raise AssertionError("unreachable")


def test_bottleneck_by_hand():
    line = torch.tensor([[0.0, 0.0], [1.0, 0.0], [3.0, 0.0]])  # links 1 and 2: the MST's longest is 2
    assert bottleneck_distance(line).item() == pytest.approx(2.0)
    square = torch.tensor([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    assert bottleneck_distance(square).item() == pytest.approx(1.0)  # not the diagonal
    assert bottleneck_distance(torch.zeros(1, 2)).item() == 0.0


@pytest.mark.parametrize("n", [2, 3, 4, 5, 7])
def test_bottleneck_matches_a_brute_force_search_of_ranges(n):
    rng = np.random.default_rng(n)
    pts = rng.uniform(0, 3, size=(64, n, 2))
    got = bottleneck_distance(torch.as_tensor(pts)).numpy()
    np.testing.assert_allclose(got, [_bottleneck_brute_force(p) for p in pts], rtol=1e-12)


def test_stretch_cost_is_one_when_disconnected_zero_when_slack_and_linear_between():
    rng = np.random.default_rng(0)
    rc, m = 1.2, 0.3
    pos = rng.uniform(0, 2.0, size=(500, 4, 2))  # many connected and disconnected teams
    cost = stretch_cost(torch.as_tensor(pos[:, 1:] - pos[:, :1]), rc, m).numpy()
    connected = graph_connected(pos, rc)
    assert 0 < connected.mean() < 1
    assert np.all(cost[~connected] == 1.0)  # never below the paper's cost (Eq. 5)
    assert np.all((cost >= 0) & (cost <= 1))
    beta = np.array([_bottleneck_brute_force(p) for p in pos])
    np.testing.assert_allclose(cost, np.clip((beta - (rc - m)) / m, 0, 1), rtol=1e-9, atol=1e-12)
    pair = torch.tensor([[[1.05, 0.0]]])  # two robots 1.05 m apart: (1.05 - 0.9) / 0.3 = 0.5
    assert stretch_cost(pair, rc, m).item() == pytest.approx(0.5)
    with pytest.raises(ValueError, match="margin"):
        stretch_cost(pair, rc, 0.0)


def test_team_stretch_cost_reads_robot_0s_teammate_block():
    from connav_env.config import obs_layout

    layout = obs_layout(3, 4)
    obs = torch.zeros(2, 5, 3, 4 + 2 + 2 + 4)  # [B, T, N, D] with a 4-beam lidar
    obs[..., 0, layout["teammates"]] = torch.tensor([1.0, 0.0, 2.1, 0.0])  # robot 0's o_p: 1 m, 2.1 m
    obs[..., 1, layout["teammates"]] = 99.0  # other robots' blocks are not read
    cost = team_stretch_cost(obs, layout["teammates"], 1.2, 0.3)
    assert cost.shape == (2, 5, 1)
    # points 0, 1 and 2.1 m on a line: the spanning tree links 1.0 and 1.1 m, so (1.1 - 0.9) / 0.3
    torch.testing.assert_close(cost, torch.full((2, 5, 1), 2 / 3))
