"""An experimental dense upper bound of the connectivity cost (not the paper's; off by default).

The paper's cost (Eq. 5) is 1 exactly when the communication graph is disconnected: a
sparse signal, and the end of a drift that began many steps earlier. The *bottleneck
distance* ``beta`` of a team is the smallest range at which its graph would be connected:
the longest edge of a minimum spanning tree of the robots' positions (the minimax path
length between the two robots furthest apart in that sense). The graph at range R_c is
connected exactly when ``beta <= R_c``. The stretch cost

    c~ = clip((beta - (R_c - m)) / m, 0, 1)

with margin m > 0 is 0 while every spanning-tree link is shorter than R_c - m, grows
linearly as the weakest link stretches towards R_c, and is 1 once the team is disconnected.
So ``c~ >= c`` at every step, and a policy that meets ``E[sum gamma_c^t c~] <= d`` meets the
paper's constraint too; the difference is that pulling a link taut costs at once.

`connav_rl.train` uses it (``algo.cost_margin=m``, m in metres; 0 = the paper's cost) in
place of the env's cost in the update (J_c and cost advantages); the logged
``train/episode_cost`` and every evaluation stay the paper's cost.
"""

from __future__ import annotations

import torch


def bottleneck_distance(points: torch.Tensor) -> torch.Tensor:
    """Longest edge of a minimum spanning tree of each point set (minimax path closure).

    ``D_ij <- min(D_ij, max(D_ik, D_kj))`` for every k (Floyd-Warshall on the (min, max)
    semiring) turns pairwise distances into minimax path lengths; their maximum is the
    bottleneck.

    Args:
        points: ``[*, N, 2]`` positions (N >= 1).

    Returns:
        ``[*]`` bottleneck distances (0 for a single point).
    """
    dist = torch.linalg.vector_norm(points.unsqueeze(-2) - points.unsqueeze(-3), dim=-1)  # [*, N, N]
    for k in range(points.shape[-2]):
        dist = torch.minimum(dist, torch.maximum(dist[..., :, k : k + 1], dist[..., k : k + 1, :]))
    return dist.flatten(-2).amax(-1)


def stretch_cost(teammates: torch.Tensor, comm_range: float, margin: float) -> torch.Tensor:
    """The dense cost ``c~ = clip((beta - (R_c - m)) / m, 0, 1)`` of a team (see the module docstring).

    Args:
        teammates: ``[*, N-1, 2]`` positions of the other robots relative to one robot (its
            o_p, in metres).
        comm_range: R_c in metres.
        margin: m in metres, in (0, R_c].

    Returns:
        ``[*]`` costs in [0, 1]: 1 whenever the team is disconnected (beta > R_c), so never
        below the paper's cost.
    """
    if not 0 < margin <= comm_range:
        raise ValueError(f"margin must be in (0, comm_range = {comm_range}], got {margin}")
    origin = torch.zeros_like(teammates[..., :1, :])
    beta = bottleneck_distance(torch.cat([origin, teammates], dim=-2))
    return ((beta - (comm_range - margin)) / margin).clamp(0.0, 1.0)


def team_stretch_cost(observation: torch.Tensor, teammates: slice, comm_range: float,
                      margin: float) -> torch.Tensor:
    """`stretch_cost` of each team from its robots' raw observations (robot 0's o_p).

    Args:
        observation: ``[*, N, D]`` raw observations (o_p in metres, as the env gives them).
        teammates: the o_p slice of D (`connav_env.config.obs_layout`).
        comm_range: R_c in metres.
        margin: m in metres.

    Returns:
        ``[*, 1]`` costs, shaped like the env's team cost entry.
    """
    rel = observation[..., 0, teammates]
    rel = rel.reshape(*rel.shape[:-1], -1, 2)
    return stretch_cost(rel, comm_range, margin).unsqueeze(-1)
