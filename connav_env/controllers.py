"""Scripted controllers that act from the observation alone (NumPy only).

`go_to_goal` is the ``scripted`` baseline of the evaluation and drives the demo. Each
robot, from its own observation ``[o_l, o_v, o_g, o_p]`` (see `connav_env.config.obs_layout`):

1. **Heads for the goal.** It moves along o_g if the straight corridor of half-width
   ``R_r + margin`` towards the goal (up to ``lookahead`` metres) holds no lidar hit;
   otherwise along the free beam direction closest to o_g (a "follow-the-gap" step, so
   that a wall ahead turns the robot instead of stopping it). Hits on a teammate's disc
   (known from o_p) and hits beyond the goal do not block a corridor. The speed is
   v_max, falling linearly inside ``slow_radius`` of the goal.
2. **Is pushed away from close hits.** Every beam whose gap to the robot's surface is
   below ``repulse_gap`` pushes along the opposite of its direction, weighted by
   ``1 - gap / repulse_gap``; the push has the direction of the weighted sum and the
   size ``repulsion * v_max * (largest weight)``, so it does not depend on beam count.
   Inside the target zone the gap kept from teammates shrinks linearly to 0 at the goal,
   so that the team can pack into the zone.
3. **Is pulled, weakly, towards far teammates.** Each teammate beyond
   ``cohesion_start * R_c`` pulls along o_p in proportion to the excess distance
   (1 at R_c); the sum is capped at ``cohesion * v_max``, so the team tends to stay
   connected without the pack holding back its front.
4. **Brakes.** After rescaling the sum to norm <= v_max, the velocity is limited so that
   along no beam it closes more than ``brake`` of the gap (less ``margin``) in one
   control period: the excess along the worst beams is removed (the robot slides along
   the obstacle), then the whole velocity is scaled down if needed. Two robots closing
   in on each other thus never close more than ``2 * brake`` of their gap in a step.

The controller is stateless, decentralised and ignores o_v. It does not plan: it can
get stuck in dead ends and does not guarantee connectivity. On the 100 test maps
(``connav_env.evaluation.evaluate(lambda o: go_to_goal(o, cfg), n_robots=N)``) it
reached success / connectivity rates of 1.00 / 1.00 for N = 1, 0.96 / 0.87 for N = 4
and 0.96 / 0.90 for N = 6 when written (with R_g = 0.8 m), without a collision; with
R_g = 1.0 m, ``make results`` gives 0.98 / 0.91 for N = 4
(``results/eval/reference/scripted_n4.json``). For N >= 8 it mostly times
out with one or two robots left outside the zone, as the robots must then pack into
R_g - R_r almost touching.
"""

from __future__ import annotations

import numpy as np

from .config import EnvConfig, obs_layout

_CHUNK = 256
"""Robots per block in the corridor test (bounds its ``[chunk, n_beams, n_beams]`` temporaries)."""


def _unit(v: np.ndarray, eps: float = 1e-9) -> tuple[np.ndarray, np.ndarray]:
    """Unit vectors and norms of ``[..., 2]`` vectors (zero vectors stay zero)."""
    norm = np.linalg.norm(v, axis=-1)
    return v / np.maximum(norm, eps)[..., None], norm


def _blocking_range(cos_d: np.ndarray, sin_d: np.ndarray, length: float,
                    half_width: float) -> np.ndarray:
    """How close a hit must be to block a straight corridor from the robot.

    A hit at distance r whose beam makes angle delta with the corridor lies inside the
    corridor (half-width w, length `length` + w) when ``0 < r cos(delta) < length + w``
    and ``r |sin(delta)| < w``, i.e. when ``r < min(w / |sin|, (length + w) / cos)``
    with ``cos > 0``.

    Args:
        cos_d: ``[..., K, B]`` cosines of the angles between K corridors and B beams.
        sin_d: ``[..., K, B]`` sines of the same angles.
        length: corridor length in metres.
        half_width: corridor half-width in metres.

    Returns:
        ``[..., K, B]`` distances: beam j blocks corridor k iff its hit is closer.
    """
    sin_d = np.abs(sin_d)
    with np.errstate(divide="ignore"):
        across = np.where(sin_d > 1e-12, half_width / sin_d, np.inf)
        along = np.where(cos_d > 1e-12, (length + half_width) / cos_d, 0.0)
    return np.minimum(across, along)


def go_to_goal(
    obs: np.ndarray,
    cfg: EnvConfig,
    *,
    lookahead: float = 1.5,
    margin: float = 0.05,
    slow_radius: float = 0.4,
    repulse_gap: float = 0.25,
    repulsion: float = 1.0,
    cohesion: float = 0.5,
    cohesion_start: float = 0.7,
    brake: float = 0.4,
) -> np.ndarray:
    """Scripted go-to-goal velocities from observations (see the module docstring).

    Args:
        obs: ``[..., N, D]`` observations, D = ``cfg.obs_dim``, laid out as
            `connav_env.config.obs_layout` says (N = ``cfg.n_robots``).
        cfg: the environment config (radii, ranges, v_max, beams).
        lookahead: length in metres of the corridor checked towards the goal.
        margin: extra clearance in metres beyond R_r on each side of the corridor.
        slow_radius: distance to the goal in metres below which the speed drops linearly.
        repulse_gap: gap in metres between the robot's surface and a hit below which
            the hit pushes the robot away.
        repulsion: size of the push, as a fraction of v_max, at zero gap.
        cohesion: cap of the teammates' summed pull, as a fraction of v_max (one
            teammate at distance R_c pulls with this size).
        cohesion_start: the pull starts at this fraction of R_c.
        brake: the largest fraction of a beam's gap (less `margin`) that the robot may
            close in one control period.

    Returns:
        ``[..., N, 2]`` float64 velocities ``(vx, vy)`` in m/s with norm <= v_max.

    Raises:
        ValueError: obs does not have shape ``[..., N, D]`` for this config, or holds
            NaN or inf.
    """
    obs = np.asarray(obs, dtype=np.float64)
    n, d = cfg.n_robots, cfg.obs_dim
    if obs.ndim < 2 or obs.shape[-2:] != (n, d):
        raise ValueError(f"obs must have shape [..., N, D] = [..., {n}, {d}], got {obs.shape}")
    if not np.all(np.isfinite(obs)):
        raise ValueError("obs must be finite")
    layout = obs_layout(n, cfg.n_beams)
    flat = obs.reshape(-1, d)
    m = flat.shape[0]
    v_max, r_r = cfg.max_speed, cfg.robot_radius

    angles = 2.0 * np.pi * np.arange(cfg.n_beams) / cfg.n_beams
    beam_dirs = np.stack([np.cos(angles), np.sin(angles)], axis=-1)  # [B, 2]
    lidar = np.clip(flat[:, layout["lidar"]], 0.0, 1.0)
    dist = lidar * cfg.lidar_range  # [M, B]
    hits = dist[..., None] * beam_dirs  # [M, B, 2]
    mates = flat[:, layout["teammates"]].reshape(m, n - 1, 2)  # [M, N-1, 2]
    goal = flat[:, layout["goal"]]
    u_goal, d_goal = _unit(goal)

    # 1. heading: the goal direction if its corridor is free, else the closest free beam.
    # Hits on a teammate's disc and hits beyond the goal do not block.
    obstacle = lidar < 1.0
    if n > 1:
        dx = hits[:, :, None, 0] - mates[:, None, :, 0]  # [M, B, N-1]
        dy = hits[:, :, None, 1] - mates[:, None, :, 1]
        obstacle &= ~np.any(dx * dx + dy * dy < (r_r + 0.02) ** 2, axis=-1)
    half_width = r_r + margin
    blocking = obstacle & (dist < d_goal[:, None] + half_width)
    dist_blocking = np.where(blocking, dist, np.inf).astype(np.float32)
    cos_g = u_goal @ beam_dirs.T  # [M, B]
    sin_g = u_goal[:, :1] * beam_dirs[:, 1] - u_goal[:, 1:] * beam_dirs[:, 0]
    goal_free = ~np.any(dist_blocking < _blocking_range(cos_g, sin_g, lookahead, half_width), -1)
    delta = angles[None, :] - angles[:, None]  # [corridor k, beam j]
    reach = _blocking_range(np.cos(delta), np.sin(delta), lookahead, half_width).astype(np.float32)
    beam_free = np.empty((m, cfg.n_beams), dtype=bool)
    for lo in range(0, m, _CHUNK):
        rows = slice(lo, lo + _CHUNK)
        beam_free[rows] = ~np.any(dist_blocking[rows, None, :] < reach, axis=-1)
    score = np.where(beam_free, u_goal @ beam_dirs.T, -np.inf)
    best = np.argmax(score, axis=-1)
    heading = np.where((goal_free | ~np.any(beam_free, axis=-1))[:, None], u_goal,
                       beam_dirs[best])
    speed = v_max * np.minimum(1.0, d_goal / slow_radius)
    vel = heading * speed[:, None]

    # 2. repulsion from close hits; inside the zone, teammates may come closer.
    near_goal = np.clip(d_goal / cfg.goal_radius, 0.0, 1.0)[:, None]
    keep_away = repulse_gap * np.where(obstacle, 1.0, near_goal)  # [M, B]
    gap = dist - r_r
    with np.errstate(divide="ignore", invalid="ignore"):
        weight = np.where((lidar < 1.0) & (gap < keep_away),
                          np.clip(1.0 - gap / keep_away, 0.0, 1.0), 0.0)
    push, _ = _unit(-np.einsum("mb,bd->md", weight, beam_dirs))
    vel += repulsion * v_max * weight.max(axis=-1, initial=0.0)[:, None] * push

    # 3. cohesion towards teammates beyond cohesion_start * R_c.
    if n > 1:
        u_mate, d_mate = _unit(mates)
        start = cohesion_start * cfg.comm_range
        pull = np.clip(d_mate - start, 0.0, None) / ((1.0 - cohesion_start) * cfg.comm_range)
        coh = np.einsum("mj,mjd->md", pull, u_mate)
        coh_dir, coh_norm = _unit(coh)
        vel += cohesion * v_max * np.minimum(coh_norm, 1.0)[:, None] * coh_dir

    norm = np.linalg.norm(vel, axis=-1, keepdims=True)
    vel *= np.minimum(1.0, v_max / np.maximum(norm, 1e-12))

    # 4. brake: along no beam close more than `brake` of the gap (less `margin`) in a step.
    # Removing the excess along the worst beam slides the robot along the obstacle and
    # never raises the norm; the final scaling enforces what the slides left over.
    allowed = np.where(lidar < 1.0, brake * np.clip(dist - r_r - margin, 0.0, None) / cfg.dt,
                       np.inf)
    rows = np.arange(m)
    for _ in range(3):
        excess = vel @ beam_dirs.T - allowed
        worst = np.argmax(excess, axis=-1)
        vel -= np.clip(excess[rows, worst], 0.0, None)[:, None] * beam_dirs[worst]
    closing = vel @ beam_dirs.T
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(closing > 1e-12, allowed / closing, np.inf)
    vel *= np.minimum(1.0, ratio.min(axis=-1))[:, None]
    return vel.reshape(obs.shape[:-1] + (2,))
