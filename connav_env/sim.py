"""The batched connav simulator: the state ``[B, N, ...]`` and one compiled step over all envs.

`Simulator` holds B environments of N disc robots each, all on maps of one `MapSet`
(indexed by ``map_id[b]``, never copied per reset), and advances them with a single numba
kernel that does the whole step of paper section III-A: action shrink, motion, collisions,
in-goal test, reward (Eqs. 2-4), exact connectivity and cost (Eq. 5), an exact 360-degree
lidar and the float32 observation (layout from `connav_env.config.obs_layout`). Every
paper equation is its own small ``@njit`` function below, named in the comment. The lidar
is exact (ray-segment and ray-circle intersections in float64) and fast: beam k points at
the fixed world angle ``2 pi k / n_beams``, so each segment, circle and teammate disc is
intersected only with the beams inside the angular span it subtends from the robot, and
obstacles farther than the lidar range are skipped. Two drivers share the per-env code: a
serial one (B small: threads cost more than they give) and a ``prange`` one over envs; from
`PARALLEL_MIN_ENVS` envs on, the simulator times both and runs the faster (`_DriverChoice`).
`tests/env/reference.py` is the slow float64 NumPy oracle this module is tested against.

The kernels are compiled on first use and cached on disk (``cache=True``). numba keys a
cache on this file only: after editing `connav_env.geometry`, whose functions are inlined
here, touch this file (or delete ``__pycache__``) so that the kernels are rebuilt.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numba
import numpy as np
from numba import njit, prange

from connav_env import graph
from connav_env.config import EnvConfig, obs_layout
from connav_env.geometry import (
    ATAN2_MAX_ERROR,
    approx_atan2,
    beam_directions,
    fan_disc_min,
    fan_segment_min,
    point_segment_sq_dist,
)
from connav_env.maps import MapSet

__all__ = [
    "PARALLEL_MIN_ENVS",
    "Simulator",
    "StepResult",
    "collision_reward",
    "connectivity_cost",
    "goal_reward",
    "shrink_action",
    "total_reward",
]

PARALLEL_MIN_ENVS = 16
"""From this many envs on, the ``prange`` driver is worth trying (when numba has > 1 thread)."""

PROBE_EVERY = 128
"""In ``parallel="auto"`` mode, every this many steps the slower driver is timed again."""

_SPAN_EPS = 10.0 * ATAN2_MAX_ERROR
"""Angular slack (rad) on each side of an obstacle's span, wider than the error of the
approximate atan2 that computes it (at most two calls per bound); the exact intersection
test filters the extra beams."""

_NEAR2 = 1e-12
"""Below this squared distance (1 um squared) an obstacle's angular span is ill-conditioned:
test every beam instead."""

# Order of the scalars in the ``params`` array handed to the kernel.
_PARAMS = ("robot_radius", "max_speed", "dt", "comm_range", "lidar_range", "goal_tolerance",
           "r_goal", "r_collision", "w_goal", "max_cycles")


# ----------------------------------------------------------------------------------------
# Paper equations, one small function each.
# ----------------------------------------------------------------------------------------


@njit(cache=True)
def shrink_action(ax, ay, v_max):
    """Rescale an action to norm <= v_max (paper, section III-A: ``||a|| <= v_max``).

    Args:
        ax: commanded x velocity (m/s).
        ay: commanded y velocity (m/s).
        v_max: maximum speed (m/s).

    Returns:
        ``(ax, ay)`` unchanged when its norm is <= v_max, else scaled to norm v_max. Any
        finite action keeps its direction: when ``ax * ax`` or ``ay * ay`` overflows (a
        component beyond about 1.3e154), the norm is taken of the action divided by its
        largest component, so 1e200 gives v_max and not a zero action.
    """
    norm = math.sqrt(ax * ax + ay * ay)
    if norm <= v_max:
        return ax, ay
    if norm < math.inf:
        scale = v_max / norm
        return ax * scale, ay * scale
    big = max(abs(ax), abs(ay))
    ux, uy = ax / big, ay / big  # in [-1, 1], one of them +-1: no overflow
    scale = v_max / math.sqrt(ux * ux + uy * uy)
    return ux * scale, uy * scale


@njit(cache=True)
def goal_reward(all_in_goal, dst_prev, dst_now, r_goal, w_goal):
    """Goal reward r_g of one robot (paper, Eq. 3).

    Args:
        all_in_goal: every robot of the team is inside the target zone.
        dst_prev: this robot's distance to the goal before the step, dst(i, t - 1).
        dst_now: its distance after the step, dst(i, t).
        r_goal: team success reward.
        w_goal: progress weight w_g.

    Returns:
        ``r_goal`` if ``all_in_goal`` else ``w_g (dst_prev - dst_now)``.
    """
    if all_in_goal:
        return r_goal
    return w_goal * (dst_prev - dst_now)


@njit(cache=True)
def collision_reward(collided, r_collision):
    """Collision reward r_c of one robot (paper, Eq. 4).

    Args:
        collided: the robot is closer than R_r to an obstacle or than 2 R_r to a teammate.
        r_collision: the (negative) collision reward.

    Returns:
        ``r_collision`` if collided else 0.
    """
    if collided:
        return r_collision
    return 0.0


@njit(cache=True)
def total_reward(r_g, r_c):
    """Reward of one robot, ``r = r_g + r_c`` (paper, Eq. 2)."""
    return r_g + r_c


@njit(cache=True)
def connectivity_cost(is_connected):
    """Shared cost (paper, Eq. 5): 1 when the communication graph is disconnected.

    The paper writes ``I(lambda2 < 0)``; lambda2 is never negative and the intent is
    "disconnected" (lambda2 == 0), which is decided exactly from connected components.

    Args:
        is_connected: the team's communication graph is connected.

    Returns:
        0.0 if connected else 1.0.
    """
    if is_connected:
        return 0.0
    return 1.0


# ----------------------------------------------------------------------------------------
# Lidar: exact hits, each obstacle tested only against the beams in its angular span.
# ----------------------------------------------------------------------------------------


@njit(cache=True)
def _beam_range(start, span, inv_step, n):
    """Beam indices (unwrapped, inclusive) whose angle lies in ``[start, start + span]``.

    ``start >= -1.5 pi`` and ``span <= 2 pi`` keep them in ``[-n, 2n)`` (what the fan
    functions of `connav_env.geometry` take); at most n of them.
    """
    k0 = int(math.ceil((start - _SPAN_EPS) * inv_step))
    k1 = int(math.floor((start + span + _SPAN_EPS) * inv_step))
    return k0, min(k1, k0 + n - 1)


@njit(cache=True, inline="always")
def _lidar_segment(row, px, py, x1, y1, x2, y2, a1, a2, near, cos_b, sin_b, inv_step):
    """Lower ``row[k]`` to the hit distance of every beam k that meets the segment.

    Args:
        row: ``[n_beams]`` float64 current nearest hits of this robot, updated in place.
        px: robot x.
        py: robot y.
        x1: segment start x.
        y1: segment start y.
        x2: segment end x.
        y2: segment end y.
        a1: (approximate) world angle of the start point seen from the robot.
        a2: (approximate) world angle of the end point.
        near: the robot is (almost) on the segment: test every beam.
        cos_b: ``[n_beams]`` beam direction x.
        sin_b: ``[n_beams]`` beam direction y.
        inv_step: ``n_beams / (2 pi)``.
    """
    n = row.shape[0]
    if near:
        k0, k1 = 0, n - 1
    else:
        # The segment subtends the arc of < pi between its end points; the sign of the
        # cross product says which way round it goes.
        cross = (x1 - px) * (y2 - py) - (y1 - py) * (x2 - px)
        if cross >= 0.0:
            start, span = a1, a2 - a1
        else:
            start, span = a2, a1 - a2
        if span < 0.0:
            span += 2.0 * math.pi
        k0, k1 = _beam_range(start, span, inv_step, n)
    fan_segment_min(row, cos_b, sin_b, k0, k1, px, py, x1, y1, x2, y2)


@njit(cache=True, inline="always")
def _lidar_disc(row, px, py, cx, cy, r, d2, cos_b, sin_b, inv_step):
    """Lower ``row[k]`` to the hit distance of every beam k that meets the disc.

    Args:
        row: ``[n_beams]`` float64 current nearest hits of this robot, updated in place.
        px: robot x.
        py: robot y.
        cx: disc centre x.
        cy: disc centre y.
        r: disc radius.
        d2: squared distance from the robot to the disc centre.
        cos_b: ``[n_beams]`` beam direction x.
        sin_b: ``[n_beams]`` beam direction y.
        inv_step: ``n_beams / (2 pi)``.
    """
    n = row.shape[0]
    if d2 <= r * r + _NEAR2:
        k0, k1 = 0, n - 1
    else:
        half = approx_atan2(r, math.sqrt(d2 - r * r))  # asin(r / dist), the half width
        centre = approx_atan2(cy - py, cx - px)
        k0, k1 = _beam_range(centre - half, 2.0 * half, inv_step, n)
    fan_disc_min(row, cos_b, sin_b, k0, k1, px, py, cx, cy, r)


# ----------------------------------------------------------------------------------------
# Connectivity: exact, by union-find.
# ----------------------------------------------------------------------------------------


@njit(cache=True)
def _find(parent, i):
    while parent[i] != i:
        parent[i] = parent[parent[i]]
        i = parent[i]
    return i


@njit(cache=True)
def _team_graph(pos_b, r_c, parent):
    """Connectivity and edge bitmask of one team.

    Args:
        pos_b: ``[N, 2]`` robot positions.
        r_c: communication range; edge iff distance <= r_c.
        parent: ``[N]`` int64 scratch for the union-find forest.

    Returns:
        ``(connected, mask)``: components == 1, and the `connav_env.graph.edge_mask`
        bitmask (0 when N (N - 1) / 2 > 62).
    """
    n = pos_b.shape[0]
    for i in range(n):
        parent[i] = i
    groups = n
    mask = 0
    bit = 0
    with_mask = n * (n - 1) // 2 <= 62
    for i in range(n):
        for j in range(i + 1, n):
            dx = pos_b[j, 0] - pos_b[i, 0]
            dy = pos_b[j, 1] - pos_b[i, 1]
            if math.sqrt(dx * dx + dy * dy) <= r_c:
                if with_mask:
                    mask |= 1 << bit
                ri = _find(parent, i)
                rj = _find(parent, j)
                if ri != rj:
                    parent[ri] = rj
                    groups -= 1
            bit += 1
    return groups == 1, mask


# ----------------------------------------------------------------------------------------
# One env, then the two drivers over envs.
# ----------------------------------------------------------------------------------------


@njit(cache=True, inline="always")
def _sense_disc(row, px, py, cx, cy, r, r_r, rng, cos_b, sin_b, inv_step):
    """Lidar on a disc (circle obstacle or teammate) and its collision test (Eq. 4).

    Returns:
        ``||p - c|| < r + R_r``: the robot overlaps a circle obstacle, or (r = R_r) is closer
        than 2 R_r to a teammate.
    """
    d2 = (px - cx) ** 2 + (py - cy) ** 2
    if d2 < (r + rng) ** 2:  # else every hit lies beyond the lidar range
        _lidar_disc(row, px, py, cx, cy, r, d2, cos_b, sin_b, inv_step)
    return d2 < (r + r_r) ** 2


@njit(cache=True)
def _sense_robot(b, i, m, pos, segments, n_segments, circles, n_circles, r_r, rng,
                 cos_b, sin_b, inv_step, lidar):
    """Collision test (Eq. 4) and lidar scan of robot i of env b on map m; returns collided."""
    px = pos[b, i, 0]
    py = pos[b, i, 1]
    row = lidar[b, i]
    row[:] = rng
    hit = False
    # A polygon's edges come in order, each starting where the last ended: reuse that
    # end point's angle instead of computing it again.
    last_x, last_y, last_a = math.nan, math.nan, 0.0
    for s in range(n_segments[m]):
        x1, y1, x2, y2 = segments[m, s, 0], segments[m, s, 1], segments[m, s, 2], segments[m, s, 3]
        d2 = point_segment_sq_dist(px, py, x1, y1, x2, y2)
        hit |= d2 < r_r * r_r  # Eq. 4: ||p_i - p_obs|| < R_r
        if d2 < rng * rng:  # else every hit lies beyond the lidar range
            a1 = last_a if (x1 == last_x and y1 == last_y) else approx_atan2(y1 - py, x1 - px)
            a2 = approx_atan2(y2 - py, x2 - px)
            last_x, last_y, last_a = x2, y2, a2
            _lidar_segment(row, px, py, x1, y1, x2, y2, a1, a2, d2 < _NEAR2, cos_b, sin_b,
                           inv_step)
    # Circle obstacles, then the teammates' discs (one loop, one inlined copy of the code).
    n_c = n_circles[m]
    for c in range(n_c + pos.shape[1]):
        j = c - n_c
        if j == i:
            continue
        if j < 0:
            cx, cy, r = circles[m, c, 0], circles[m, c, 1], circles[m, c, 2]
        else:
            cx, cy, r = pos[b, j, 0], pos[b, j, 1], r_r
        hit |= _sense_disc(row, px, py, cx, cy, r, r_r, rng, cos_b, sin_b, inv_step)
    return hit


@njit(cache=True)
def _write_obs(k, b, i, pos, vel, gx, gy, rng, layout, lidar, obs):
    """Observation of robot i (paper III-A: o_l, o_v, o_g, o_p, local frame = world axes)."""
    l0, v0, g0, p0 = layout[0], layout[1], layout[2], layout[3]
    inv_rng = 1.0 / rng
    for q in range(lidar.shape[2]):
        obs[k, i, l0 + q] = lidar[b, i, q] * inv_rng
    px = pos[b, i, 0]
    py = pos[b, i, 1]
    obs[k, i, v0] = vel[b, i, 0]
    obs[k, i, v0 + 1] = vel[b, i, 1]
    obs[k, i, g0] = gx - px
    obs[k, i, g0 + 1] = gy - py
    col = p0
    for j in range(pos.shape[1]):
        if j != i:
            obs[k, i, col] = pos[b, j, 0] - px
            obs[k, i, col + 1] = pos[b, j, 1] - py
            col += 2


@njit(cache=True)
def _goal_distance(pos, b, i, gx, gy):
    """dst(i, t) = ||p_i - g|| (paper, Eq. 3)."""
    return math.sqrt((pos[b, i, 0] - gx) ** 2 + (pos[b, i, 1] - gy) ** 2)


@njit(cache=True)
def _env_update(k, b, move, actions, state, maps, consts, out):
    """Step (``move``) or only sense env b, writing per-call outputs at row k.

    The arrays come in four tuples (`Simulator._run` builds them): ``state`` = (pos, vel,
    t, map_id, lidar, collided, in_goal, connected, adj_mask, parent), the simulator's
    per-env state, updated in place; ``maps`` = (segments, n_segments, circles, n_circles,
    goals) of the `MapSet`; ``consts`` = (params, layout, cos_b, sin_b), the constants and
    the lidar's beam table; ``out`` = (obs, reward, cost, terminated, truncated), the
    per-call outputs. ``parent`` ``[B, N]`` int64 is union-find scratch; while stepping,
    ``reward[k]`` holds the distances to the goal before the move until the rewards
    overwrite them.
    """
    pos, vel, t, map_id, lidar, collided, in_goal, connected, adj_mask, parent = state
    segments, n_segments, circles, n_circles, goals = maps
    params, layout, cos_b, sin_b = consts
    obs, reward, cost, terminated, truncated = out
    r_r, v_max, dt, r_c, rng = params[0], params[1], params[2], params[3], params[4]
    g_tol, r_goal, r_coll, w_goal = params[5], params[6], params[7], params[8]
    max_cycles = params[9]
    n = pos.shape[1]
    inv_step = cos_b.shape[0] / (2.0 * math.pi)
    m = map_id[b]
    gx = goals[m, 0]
    gy = goals[m, 1]
    if move:
        for i in range(n):
            ax, ay = shrink_action(actions[b, i, 0], actions[b, i, 1], v_max)  # ||a|| <= v_max
            reward[k, i] = _goal_distance(pos, b, i, gx, gy)  # dst(i, t - 1), kept for Eq. 3
            pos[b, i, 0] += ax * dt
            pos[b, i, 1] += ay * dt
            vel[b, i, 0] = ax
            vel[b, i, 1] = ay
        t[b] += 1
    any_hit = False
    all_in = True
    for i in range(n):
        hit = _sense_robot(b, i, m, pos, segments, n_segments, circles, n_circles, r_r, rng,
                           cos_b, sin_b, inv_step, lidar)
        collided[b, i] = hit
        any_hit |= hit
        inside = _goal_distance(pos, b, i, gx, gy) < g_tol  # dst(i, t) < R_g - R_r
        in_goal[b, i] = inside
        all_in &= inside
        _write_obs(k, b, i, pos, vel, gx, gy, rng, layout, lidar, obs)
    is_conn, mask = _team_graph(pos[b], r_c, parent[b])
    connected[b] = is_conn
    adj_mask[b] = mask
    if move:
        for i in range(n):
            r_g = goal_reward(all_in, reward[k, i], _goal_distance(pos, b, i, gx, gy), r_goal,
                              w_goal)  # Eq. 3
            r_c = collision_reward(collided[b, i], r_coll)  # Eq. 4
            reward[k, i] = total_reward(r_g, r_c)  # Eq. 2
        cost[k] = connectivity_cost(is_conn)  # Eq. 5
        done = any_hit or all_in
        terminated[k] = done
        truncated[k] = (not done) and t[b] >= max_cycles


@njit(cache=True, nogil=True)
def _run_serial(env_ids, move, actions, state, maps, consts, out):
    for k in range(env_ids.shape[0]):
        _env_update(k, env_ids[k], move, actions, state, maps, consts, out)


@njit(cache=True, parallel=True)
def _run_parallel(env_ids, move, actions, state, maps, consts, out):
    for k in prange(env_ids.shape[0]):
        _env_update(k, env_ids[k], move, actions, state, maps, consts, out)


# ----------------------------------------------------------------------------------------
# Python face.
# ----------------------------------------------------------------------------------------


class _DriverChoice:
    """Runs the faster of the serial and ``prange`` drivers, by measured time per step.

    Which driver is faster depends on the load of the machine (the spinning OpenMP barrier
    of the ``prange`` driver on busy cores; docs/DECISIONS.md, "Notes moved from the
    code"). Both drivers give bitwise the same results, so the simulator times them, keeps
    the faster one and re-times the other every `PROBE_EVERY` steps. A driver's first
    call (compilation) is not timed.
    """

    def __init__(self) -> None:
        self.calls = 0
        self.times: tuple[list[float], list[float]] = ([], [])
        self.warm = [False, False]

    def seconds(self, driver: int) -> float:
        """Median of the driver's last 3 step times (0 while unmeasured)."""
        t = self.times[driver]
        return sorted(t)[len(t) // 2] if t else 0.0

    def pick(self) -> int:
        """0 for the serial driver, 1 for the ``prange`` one."""
        self.calls += 1
        for driver in (0, 1):
            if not self.times[driver]:
                return driver
        best = 0 if self.seconds(0) <= self.seconds(1) else 1
        return 1 - best if self.calls % PROBE_EVERY == 0 else best

    def record(self, driver: int, seconds: float) -> None:
        if not self.warm[driver]:
            self.warm[driver] = True
            return
        times = self.times[driver]
        times.append(seconds)
        del times[:-3]


@dataclass
class StepResult:
    """What one `Simulator.step` returns; fresh arrays, not views of the simulator state.

    Attributes:
        obs: ``[B, N, D]`` float32 observations after the step.
        reward: ``[B, N]`` float64 rewards (Eqs. 2-4).
        cost: ``[B]`` float64 shared cost (Eq. 5): 1.0 when disconnected.
        collided: ``[B, N]`` bool, robot hit an obstacle, a wall or a teammate.
        in_goal: ``[B, N]`` bool, ``||p_i - g|| < R_g - R_r``.
        connected: ``[B]`` bool, communication graph connected (from components).
        terminated: ``[B]`` bool, any collision or the whole team in the zone.
        truncated: ``[B]`` bool, ``t >= max_cycles`` and not terminated.
    """

    obs: np.ndarray
    reward: np.ndarray
    cost: np.ndarray
    collided: np.ndarray
    in_goal: np.ndarray
    connected: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray


class Simulator:
    """B connav environments advanced together by one compiled kernel.

    The state is public NumPy and shape-stable (arrays are updated in place, never rebound):
    ``pos`` ``[B, N, 2]`` float64, ``vel`` ``[B, N, 2]`` float64 (last applied action),
    ``map_id`` ``[B]`` int64 (row of the `MapSet`), ``t`` ``[B]`` int64 (steps since reset).
    The status of the current state is kept beside it and refreshed by `step`, `reset` and
    `observe`: ``lidar`` ``[B, N, n_beams]`` float64 hit distances clipped to the lidar
    range, ``collided`` ``[B, N]``, ``in_goal`` ``[B, N]``, ``connected`` ``[B]`` and
    ``adj_mask`` ``[B]`` int64 (`connav_env.graph.edge_mask` of the communication graph).
    The simulator never resets an env by itself: an env stepped after it terminated or
    truncated just goes on (wrappers reset it).

    Args:
        cfg: the physical constants; ``cfg.n_robots`` must equal ``mapset.n_robots``.
        mapset: the maps the envs can be on; held by reference.
        num_envs: B >= 1.
        parallel: True: the ``prange`` driver over envs for every call over at least
            `PARALLEL_MIN_ENVS` envs (the serial one for fewer); False: always the serial
            one; None (default): ``"auto"`` when ``num_envs >= PARALLEL_MIN_ENVS`` and numba
            has more than one thread (the faster driver by measured step time, see
            `_DriverChoice`; serial whenever ``numba.get_num_threads()`` is 1 at the step),
            else False. Stored as ``self.parallel``.

    Raises:
        ValueError: inconsistent arguments.
    """

    def __init__(self, cfg: EnvConfig, mapset: MapSet, num_envs: int,
                 parallel: bool | None = None) -> None:
        if not isinstance(cfg, EnvConfig):
            raise ValueError(f"cfg must be an EnvConfig, got {type(cfg).__name__}")
        if not isinstance(mapset, MapSet):
            raise ValueError(f"mapset must be a MapSet, got {type(mapset).__name__}")
        if isinstance(num_envs, bool) or not isinstance(num_envs, (int, np.integer)) \
                or num_envs < 1:
            raise ValueError(f"num_envs must be an int >= 1, got {num_envs!r}")
        if mapset.n_robots != cfg.n_robots:
            raise ValueError(
                f"mapset has {mapset.n_robots} robots per map, cfg.n_robots is {cfg.n_robots}"
            )
        if float(mapset.arena_size) != float(cfg.arena_size):
            raise ValueError(
                f"mapset arena_size {mapset.arena_size} != cfg.arena_size {cfg.arena_size}"
            )
        b, n = int(num_envs), cfg.n_robots
        self.cfg = cfg
        self.mapset = mapset
        self.num_envs = b
        self.n_robots = n
        self.obs_dim = cfg.obs_dim
        if parallel is None:
            eligible = b >= PARALLEL_MIN_ENVS and numba.get_num_threads() > 1
            parallel = "auto" if eligible else False
        self.parallel: bool | str = parallel if parallel == "auto" else bool(parallel)
        self._choice = _DriverChoice()

        self.pos = np.zeros((b, n, 2))
        self.vel = np.zeros((b, n, 2))
        self.map_id = np.zeros(b, dtype=np.int64)
        self.t = np.zeros(b, dtype=np.int64)
        self.lidar = np.full((b, n, cfg.n_beams), cfg.lidar_range)
        self.collided = np.zeros((b, n), dtype=bool)
        self.in_goal = np.zeros((b, n), dtype=bool)
        self.connected = np.ones(b, dtype=bool)
        self.adj_mask = np.zeros(b, dtype=np.int64)
        self._parent = np.zeros((b, n), dtype=np.int64)

        self._maps = (
            np.ascontiguousarray(mapset.segments, dtype=np.float64),
            np.ascontiguousarray(mapset.n_segments, dtype=np.int64),
            np.ascontiguousarray(mapset.circles, dtype=np.float64),
            np.ascontiguousarray(mapset.n_circles, dtype=np.int64),
            np.ascontiguousarray(mapset.goals, dtype=np.float64),
        )
        self._params = np.array([float(getattr(cfg, name)) for name in _PARAMS])
        lay = obs_layout(n, cfg.n_beams)
        self._layout = np.array([lay[p].start for p in ("lidar", "velocity", "goal",
                                                        "teammates")], dtype=np.int64)
        dirs = beam_directions(cfg.n_beams)
        self._cos = np.ascontiguousarray(dirs[:, 0])
        self._sin = np.ascontiguousarray(dirs[:, 1])
        self._all = np.arange(b, dtype=np.int64)
        self._no_actions = np.zeros((0, n, 2))
        self._no_reward = np.zeros((0, n))
        self._no_cost = np.zeros(0)
        self._no_flag = np.zeros(0, dtype=bool)
        self.reset(self._all, np.zeros(b, dtype=np.int64))

    # -- internals ------------------------------------------------------------------------

    def _env_ids(self, env_ids) -> np.ndarray:
        if env_ids is None:
            return self._all
        ids = np.ascontiguousarray(env_ids, dtype=np.int64).reshape(-1)
        if ids.size and (ids.min() < 0 or ids.max() >= self.num_envs):
            raise ValueError(f"env_ids must lie in [0, {self.num_envs}), got {ids}")
        if ids.size > 1 and np.unique(ids).size != ids.size:
            # the parallel driver would let two threads write one env's state
            raise ValueError(f"env_ids must be distinct, got {ids}")
        return ids

    def _driver(self, n_ids: int, timed: bool) -> int:
        """0 (serial) or 1 (``prange``) for a call over n_ids envs."""
        if self.parallel == "auto":
            if numba.get_num_threads() == 1:  # e.g. a trainer keeps its cores for torch
                return 0
            if not timed:  # resets and observations follow the steps' choice
                serial, par = self._choice.seconds(0), self._choice.seconds(1)
                return int(0.0 < par < serial and n_ids >= PARALLEL_MIN_ENVS)
            return self._choice.pick()
        return int(self.parallel and n_ids >= PARALLEL_MIN_ENVS)

    def _run(self, ids, move, actions, obs, reward, cost, terminated, truncated) -> None:
        timed = move and self.parallel == "auto"
        driver = self._driver(ids.shape[0], timed)
        kernel = _run_parallel if driver else _run_serial
        start = time.perf_counter()
        state = (self.pos, self.vel, self.t, self.map_id, self.lidar, self.collided, self.in_goal,
                 self.connected, self.adj_mask, self._parent)
        consts = (self._params, self._layout, self._cos, self._sin)
        kernel(ids, move, actions, state, self._maps, consts, (obs, reward, cost, terminated, truncated))
        if timed:
            self._choice.record(driver, time.perf_counter() - start)

    # -- public ---------------------------------------------------------------------------

    def reset(self, env_ids: np.ndarray, map_ids: np.ndarray) -> np.ndarray:
        """Put envs on maps at their start formation, velocity 0, t = 0.

        Args:
            env_ids: ``[K]`` int64 distinct envs to reset.
            map_ids: ``[K]`` int64 rows of the `MapSet`.

        Returns:
            ``[K, N, D]`` float32 first observations.

        Raises:
            ValueError: ids out of range, repeated or of different lengths.
        """
        ids = self._env_ids(env_ids)
        maps = np.asarray(map_ids, dtype=np.int64).reshape(-1)
        if maps.shape != ids.shape:
            raise ValueError(f"env_ids and map_ids differ in length: {ids.shape} vs {maps.shape}")
        if maps.size and (maps.min() < 0 or maps.max() >= len(self.mapset)):
            raise ValueError(f"map_ids must lie in [0, {len(self.mapset)}), got {maps}")
        self.map_id[ids] = maps
        self.pos[ids] = self.mapset.starts[maps]
        self.vel[ids] = 0.0
        self.t[ids] = 0
        return self.observe(ids)

    def observe(self, env_ids: np.ndarray | None = None) -> np.ndarray:
        """Observations of the current state (and refresh of the status arrays).

        Args:
            env_ids: ``[K]`` int64 distinct envs, or None for all.

        Returns:
            ``[K, N, D]`` float32.
        """
        ids = self._env_ids(env_ids)
        obs = np.empty((ids.shape[0], self.n_robots, self.obs_dim), dtype=np.float32)
        self._run(ids, False, self._no_actions, obs, self._no_reward, self._no_cost,
                  self._no_flag, self._no_flag)
        return obs

    def step(self, actions: np.ndarray) -> StepResult:
        """Advance every env by one control period.

        Args:
            actions: ``[B, N, 2]`` finite velocities in m/s (validated by the caller);
                norms above v_max are rescaled to v_max.

        Returns:
            A `StepResult` of fresh arrays.

        Raises:
            ValueError: wrong shape.
        """
        b, n = self.num_envs, self.n_robots
        acts = np.ascontiguousarray(actions, dtype=np.float64)
        if acts.shape != (b, n, 2):
            raise ValueError(f"actions must have shape {(b, n, 2)}, got {acts.shape}")
        obs = np.empty((b, n, self.obs_dim), dtype=np.float32)
        reward = np.empty((b, n))
        cost = np.empty(b)
        terminated = np.empty(b, dtype=bool)
        truncated = np.empty(b, dtype=bool)
        self._run(self._all, True, acts, obs, reward, cost, terminated, truncated)
        return StepResult(obs, reward, cost, self.collided.copy(), self.in_goal.copy(),
                          self.connected.copy(), terminated, truncated)

    def goals(self, env_ids: np.ndarray | None = None) -> np.ndarray:
        """Goal of each env's map.

        Args:
            env_ids: ``[K]`` int64 envs, or None for all.

        Returns:
            ``[K, 2]`` float64 (a copy).
        """
        return self.mapset.goals[self.map_id[self._env_ids(env_ids)]]

    def lambda2(self, env_ids: np.ndarray | None = None) -> np.ndarray:
        """Algebraic connectivity of each env's current communication graph (reporting only).

        Args:
            env_ids: ``[K]`` int64 envs, or None for all.

        Returns:
            ``[K]`` float64; from the exact lookup table for N <= 5, else ``eigvalsh``.
        """
        ids = self._env_ids(env_ids)
        if self.n_robots <= graph.TABLE_MAX_N:
            return graph.lambda2_from_mask(self.adj_mask[ids], self.n_robots)
        return graph.lambda2(self.pos[ids], self.cfg.comm_range)
