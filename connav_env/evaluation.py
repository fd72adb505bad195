"""Deterministic evaluation of a team policy on a range of maps (paper, section IV-A).

`evaluate(policy, ...)` plays one episode on each of the maps ``0 .. n_maps-1`` of a map
range, all at once in one `VectorEnv`, and measures the paper's metrics:

* success rate: the team reached the zone (every robot inside) without a collision;
* connectivity rate: the communication graph stayed connected at every step of the
  episode (cost 0 throughout), whatever the outcome;
* travel time: mean episode duration in seconds over the successful episodes;

plus the connected-success rate (episodes that are both: the team reached the zone and
stayed connected throughout, the task as a whole; the trainer selects its best policy by
it), the collision and timeout rates, the disconnected-step rate (the steps with cost 1
over all steps played: the training constraint's J_c per team step, on these maps and for
the deterministic policy) and one row per episode. It needs only numpy, so the
scripted baseline is measured without torch; `connav_rl.evaluate` wraps it for trained
policies.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from connav_env.vector import VectorEnv

Policy = Callable[[np.ndarray], np.ndarray]
"""Maps observations ``float32[B, N, D]`` to actions ``[B, N, 2]``."""


def evaluate(policy: Policy, n_robots: int = 4, split: str = "test", map_seed: int | None = None,
             n_maps: int = 100, max_cycles: int | None = None, **env_kwargs) -> dict:
    """Play one deterministic episode per map and return the metrics.

    Args:
        policy: observations ``[B, N, D]`` -> actions ``[B, N, 2]`` (B = n_maps).
        n_robots: team size N.
        split: map split whose range is used when `map_seed` is None (default: "test").
        map_seed: first seed of a fresh range of maps.
        n_maps: number of maps (one episode each).
        max_cycles: episode length limit (default: the env's).
        **env_kwargs: further `EnvConfig` fields.

    Returns:
        ``{"success_rate", "connectivity_rate", "connected_success_rate", "travel_time",
        "collision_rate", "timeout_rate", "disconnected_step_rate", "n_episodes", "episodes":
        [per-episode dicts]}``; travel_time is
        NaN (JSON null) when no episode succeeds.
    """
    kwargs = dict(n_robots=n_robots, split=split, map_seed=map_seed, n_maps=n_maps, **env_kwargs)
    if max_cycles is not None:
        kwargs["max_cycles"] = max_cycles
    venv = VectorEnv(n_maps, **kwargs)
    obs, infos = venv.reset(seed=0, options={"map_index": np.arange(n_maps)})
    seeds = infos["map_seed"].copy()
    running = np.ones(n_maps, dtype=bool)
    connected = infos["cost"] == 0
    min_lambda2 = infos["lambda2"].copy()
    outcome = np.full(n_maps, "", dtype=object)
    length = np.zeros(n_maps, dtype=np.int64)
    ep_return = np.zeros(n_maps)
    disconnected = np.zeros(n_maps, dtype=np.int64)
    while running.any():
        actions = np.asarray(policy(obs), dtype=np.float64)
        obs, reward, cost, terminated, truncated, infos = venv.step(actions)
        live = running
        ep_return[live] += reward[live].mean(axis=1)
        connected[live] &= cost[live] == 0
        disconnected[live] += cost[live] != 0
        min_lambda2[live] = np.minimum(min_lambda2[live], infos["lambda2"][live])
        done = live & (terminated | truncated)
        collided = infos["collided"].any(axis=1)
        success = infos["in_goal"].all(axis=1) & ~collided
        outcome[done & collided] = "collision"
        outcome[done & ~collided & success] = "success"
        outcome[done & ~collided & ~success] = "timeout"
        length[done] = infos["episode_length"][done]
        running = running & ~done
    dt = venv.cfg.dt
    episodes = [
        {"map_seed": int(seeds[k]), "outcome": str(outcome[k]), "steps": int(length[k]),
         "time": float(length[k] * dt), "connected": bool(connected[k]),
         "disconnected_steps": int(disconnected[k]), "min_lambda2": float(min_lambda2[k]),
         "return": float(ep_return[k])}
        for k in range(n_maps)
    ]
    success = outcome == "success"
    return {
        "success_rate": float(success.mean()),
        "connectivity_rate": float(connected.mean()),
        "connected_success_rate": float((success & connected).mean()),
        "travel_time": float(length[success].mean() * dt) if success.any() else float("nan"),
        "collision_rate": float((outcome == "collision").mean()),
        "timeout_rate": float((outcome == "timeout").mean()),
        "disconnected_step_rate": float(disconnected.sum() / max(int(length.sum()), 1)),
        "n_episodes": n_maps,
        "episodes": episodes,
    }
