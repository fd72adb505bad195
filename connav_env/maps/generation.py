"""Seeded map generation: obstacles and goal from a seed, a start formation per team size.

`generate_map(seed, cfg)` draws the obstacles and the goal from ``seed`` alone and the
start formation from ``(seed, cfg.n_robots)``, so team sizes share the obstacle layout of
a seed; every map it returns passes `is_solvable`. `check_team_fits` refuses at once a
team that no map can hold.

Map parameters (choices where the paper is silent; ranges come from `EnvConfig`):

* obstacles: ``min_obstacles..max_obstacles`` of them, a third circles (diameter ``s``)
  and the rest convex polygons of 3 to 6 vertices inscribed in a disc of diameter ``s``
  (random angular spacing, aspect ratio 0.5..1, rotation), ``s`` uniform in
  ``min_obstacle_size..max_obstacle_size``; they lie inside the arena, may touch walls and
  each other, and keep ``GOAL_MARGIN`` off the goal zone;
* goal: uniform over the points whose zone of radius ``goal_radius`` stays
  ``GOAL_MARGIN`` off walls and obstacles (ten robots fit inside ``R_g - R_r = 0.82``);
* starts: a random tree of robots, each within ``comm_range - LINK_SLACK`` of its
  parent (so the start graph is connected with slack), pairwise
  ``>= 2 R_r + START_MARGIN`` apart, ``>= R_r + START_MARGIN`` off walls and obstacles,
  outside the goal zone, all in the goal's free component; the formation centre (the
  mean of the starts) lies ``min_start_goal..max_start_goal`` from the goal.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from connav_env.config import EnvConfig
from connav_env.maps.kernels import _annulus_cells, _clearance, _flat_polygons
from connav_env.maps.solvability import GRID_CELL, INFLATE_EXTRA, _cell_of, _reachable_grid
from connav_env.maps.types import Map

START_MARGIN = 0.1
"""Extra spacing of the starts: pairwise >= 2 R_r + this, clearance >= R_r + this."""
GOAL_MARGIN = 0.1
"""Clearance of the goal zone from walls and obstacles."""
LINK_SLACK = 0.1
"""A start robot lies within ``comm_range - LINK_SLACK`` of its parent in the tree."""
CIRCLE_FRACTION = 1.0 / 3.0
"""Probability that an obstacle is a circle rather than a polygon."""
POLY_VERTICES = (3, 6)
"""Fewest and most polygon vertices."""
MIN_ASPECT = 0.5
"""Smallest aspect ratio of a polygon (its inscribing disc squashed along one axis)."""
MIN_START_AREA = 1.0
"""Free area (m^2) the goal's component must have at start-goal distances for a layout
to be accepted; it is independent of the team size."""
LAYOUT_ATTEMPTS = 64
FORMATION_ATTEMPTS = 200
ROBOT_TRIES = 30
OBSTACLE_TRIES = 64
MAX_MAP_SEED = 2**63 - 1
"""Largest map seed: seeds are stored as int64."""
GENERATOR_VERSION = 1
"""Bumped whenever `generate_map` changes its output; part of the pool cache key."""
MAP_FIELDS = ("n_robots", "robot_radius", "comm_range", "goal_radius", "arena_size",
              "min_obstacles", "max_obstacles", "min_obstacle_size", "max_obstacle_size",
              "min_start_goal", "max_start_goal")
"""The `EnvConfig` fields a generated map depends on."""

_LAYOUT_STREAM = 0x6C61796F
_START_STREAM = 0x73746172

assert START_MARGIN > INFLATE_EXTRA + GRID_CELL / math.sqrt(2.0)


class _Layout(NamedTuple):
    """Obstacles and goal of one seed, plus what start sampling needs."""

    polygons: tuple[np.ndarray, ...]
    circles: np.ndarray  # [C, 3]
    goal: np.ndarray  # [2]
    verts: np.ndarray  # [V, 2]
    offsets: np.ndarray  # [P + 1]
    reach: np.ndarray  # [G, G] bool
    start_cells: np.ndarray  # [K] flat cell ids where a formation centre may go


def check_team_fits(cfg: EnvConfig) -> None:
    """Refuse at once a team that no map can hold, with the reason.

    Two necessary conditions, from areas alone (discs cannot overlap, so their total area
    is at most that of the region they lie in, however they are packed):

    * the starts: N robots ``>= 2 R_r + START_MARGIN`` apart and ``>= R_r + START_MARGIN``
      off the walls are the centres of N disjoint discs of that diameter inside a square
      of side ``arena_size - START_MARGIN``;
    * the target zone: success needs all N robots (discs of radius R_r that must not
      touch) within ``R_g - R_r`` of the goal, i.e. N disjoint discs inside the zone's
      disc of radius R_g, so ``N R_r^2 < R_g^2`` (N >= 2).

    A team that passes may still be slow to place (see `SLOW_GENERATION_S`).

    Args:
        cfg: the environment config.

    Raises:
        ValueError: ``n_robots`` cannot fit, naming both areas and what would fit.
    """
    n, r = cfg.n_robots, cfg.robot_radius
    spacing = 2 * r + START_MARGIN
    side = cfg.arena_size - START_MARGIN
    discs = n * math.pi * (spacing / 2) ** 2
    if side <= 0 or discs > side**2:
        room = max(side, 0.0) ** 2
        most = int(room // (math.pi * (spacing / 2) ** 2))
        raise ValueError(
            f"n_robots={n} cannot start in this arena: {n} start discs of diameter "
            f"{spacing:.2f} m (2 * robot_radius + the {START_MARGIN} m start spacing) cover "
            f"{discs:.1f} m^2, more than the {room:.1f} m^2 where starts may lie "
            f"(arena_size={cfg.arena_size}); at most {most} could fit, so use fewer robots or a "
            f"larger arena_size")
    if n > 1 and n * r**2 >= cfg.goal_radius**2:
        raise ValueError(
            f"n_robots={n} cannot all be in the target zone at once: {n} discs of radius {r} m "
            f"cover {n * math.pi * r**2:.2f} m^2, at least the zone's "
            f"{math.pi * cfg.goal_radius**2:.2f} m^2 (goal_radius={cfg.goal_radius}); a team of "
            f"{n} needs goal_radius > {r * math.sqrt(n):.2f} (robot_radius * sqrt(n_robots)), "
            f"and room to move: pass a larger goal_radius")


def _check_generation_args(seed: int, cfg: EnvConfig) -> None:
    if not isinstance(cfg, EnvConfig):
        raise ValueError(f"cfg must be an EnvConfig, got {type(cfg).__name__}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
        raise ValueError(f"seed must be an int, got {seed!r}")
    if seed < 0:
        raise ValueError(f"seed must be >= 0, got {seed}")
    if seed > MAX_MAP_SEED:
        raise ValueError(f"seed must be < 2**63 (map seeds are int64), got {seed}")
    check_team_fits(cfg)
    goal_lo = cfg.goal_radius + GOAL_MARGIN
    if cfg.arena_size <= 2 * goal_lo:
        raise ValueError(
            f"arena_size ({cfg.arena_size}) must exceed 2 * (goal_radius + {GOAL_MARGIN})"
        )
    if cfg.max_obstacle_size >= cfg.arena_size:
        raise ValueError(
            f"max_obstacle_size ({cfg.max_obstacle_size}) must be < arena_size "
            f"({cfg.arena_size})"
        )
    if cfg.min_start_goal > math.sqrt(2.0) * cfg.arena_size:
        raise ValueError(
            f"min_start_goal ({cfg.min_start_goal}) exceeds the arena diagonal"
        )


def _polygon_shape(rng: np.random.Generator, size: float) -> np.ndarray:
    """A convex CCW polygon centred at the origin, inscribed in a disc of diameter size.

    Returns:
        ``[K, 2]`` vertices, K in `POLY_VERTICES`.
    """
    k = int(rng.integers(POLY_VERTICES[0], POLY_VERTICES[1] + 1))
    gaps = rng.uniform(0.5, 1.5, k)
    angles = 2.0 * np.pi * np.cumsum(gaps) / gaps.sum()
    aspect, turn = rng.uniform(MIN_ASPECT, 1.0), rng.uniform(0.0, 2.0 * np.pi)
    # Squashing y then rotating is an affine map with positive determinant: the inscribed
    # (convex, CCW) polygon stays convex and CCW and inside the disc.
    local = 0.5 * size * np.stack([np.cos(angles), aspect * np.sin(angles)], axis=1)
    rot = np.array([[np.cos(turn), -np.sin(turn)], [np.sin(turn), np.cos(turn)]])
    return local @ rot.T


def _place(rng: np.random.Generator, radius: float, goal: np.ndarray,
           cfg: EnvConfig) -> np.ndarray | None:
    """A centre for an obstacle of bounding radius ``radius`` off the goal zone, or None."""
    size = cfg.arena_size
    centres = rng.uniform(radius, size - radius, (OBSTACLE_TRIES, 2))
    ok = np.hypot(*(centres - goal).T) >= radius + cfg.goal_radius + GOAL_MARGIN
    if not ok.any():
        return None
    return centres[int(np.argmax(ok))]


def _sample_layout(seed: int, attempt: int, cfg: EnvConfig) -> _Layout | None:
    """Obstacles and goal of ``(seed, attempt)``; None when they are rejected."""
    rng = np.random.default_rng([_LAYOUT_STREAM, seed, attempt, 0])
    size = cfg.arena_size
    lo = cfg.goal_radius + GOAL_MARGIN
    goal = rng.uniform(lo, size - lo, 2)
    polygons, circles = [], []
    for _ in range(int(rng.integers(cfg.min_obstacles, cfg.max_obstacles + 1))):
        is_circle = rng.random() < CIRCLE_FRACTION
        extent = float(rng.uniform(cfg.min_obstacle_size, cfg.max_obstacle_size))
        shape = None if is_circle else _polygon_shape(rng, extent)
        centre = _place(rng, 0.5 * extent, goal, cfg)
        if centre is None:
            return None
        if is_circle:
            circles.append([centre[0], centre[1], 0.5 * extent])
        else:
            polygons.append(np.ascontiguousarray(shape + centre))
    polygons_t = tuple(polygons)
    circles_a = np.array(circles, dtype=np.float64).reshape(-1, 3)
    verts, offsets = _flat_polygons(polygons_t)
    reach = _reachable_grid(size, verts, offsets, circles_a, goal, cfg)
    cells = _annulus_cells(reach, GRID_CELL, float(goal[0]), float(goal[1]),
                           cfg.min_start_goal, cfg.max_start_goal)
    if len(cells) * GRID_CELL**2 < min(MIN_START_AREA, _annulus_area(cfg)):
        return None
    return _Layout(polygons_t, circles_a, goal, verts, offsets, reach, cells)


def _annulus_area(cfg: EnvConfig) -> float:
    """Area of the start-goal annulus (an upper bound of the start area), in m^2."""
    return math.pi * (cfg.max_start_goal**2 - cfg.min_start_goal**2)


def _formation_radius(cfg: EnvConfig) -> float:
    """How far from the formation's first robot the others may lie."""
    return (2 * cfg.robot_radius + START_MARGIN) * (0.5 + math.sqrt(cfg.n_robots))


def _start_ok(p: np.ndarray, placed: list[np.ndarray], lay: _Layout, cfg: EnvConfig) -> bool:
    """Whether a start position meets every rule against the map and the robots placed."""
    if np.hypot(*(p - lay.goal)) < cfg.goal_radius + cfg.robot_radius:
        return False
    size = cfg.arena_size
    if _clearance(p[0], p[1], size, lay.verts, lay.offsets, lay.circles) < (
        cfg.robot_radius + START_MARGIN
    ):
        return False
    if not lay.reach[_cell_of(p, lay.reach.shape[0])]:
        return False
    spacing = 2 * cfg.robot_radius + START_MARGIN
    return all(np.hypot(*(p - q)) >= spacing for q in placed)


def _sample_formation(rng: np.random.Generator, lay: _Layout, cfg: EnvConfig) -> np.ndarray | None:
    """One try at a connected start formation around a random start cell.

    Returns:
        ``[N, 2]`` starts, or None when a robot could not be placed or the centre is out
        of the start-goal range.
    """
    n_cells = lay.reach.shape[0]
    cell = int(lay.start_cells[int(rng.integers(len(lay.start_cells)))])
    first = (np.array(divmod(cell, n_cells), dtype=np.float64) + rng.random(2)) * GRID_CELL
    if not _start_ok(first, [], lay, cfg):
        return None
    placed = [first]
    spread = _formation_radius(cfg)
    spacing = 2 * cfg.robot_radius + START_MARGIN
    link = cfg.comm_range - LINK_SLACK
    for _ in range(cfg.n_robots - 1):
        draws = rng.random((ROBOT_TRIES, 3))
        for u_parent, u_angle, u_dist in draws:
            parent = placed[int(u_parent * len(placed))]
            angle = 2.0 * np.pi * u_angle
            dist = spacing + (link - spacing) * u_dist
            p = parent + dist * np.array([np.cos(angle), np.sin(angle)])
            if np.hypot(*(p - first)) <= spread and _start_ok(p, placed, lay, cfg):
                placed.append(p)
                break
        else:
            return None
    starts = np.array(placed)
    centre_dist = float(np.hypot(*(starts.mean(axis=0) - lay.goal)))
    if not cfg.min_start_goal <= centre_dist <= cfg.max_start_goal:
        return None
    return starts


def generate_map(seed: int, cfg: EnvConfig) -> Map:
    """Generate the map of a seed: obstacles and goal from ``seed``, starts from ``(seed, N)``.

    Layout attempt k of a seed draws obstacles and goal from ``(seed, k)``; it is kept when
    the goal's free component has at least `MIN_START_AREA` at start-goal distances
    (a rule independent of N, so all team sizes keep the same layout). The start formation
    is drawn from ``(seed, k, N)``; only when `FORMATION_ATTEMPTS` formations all fail
    does the seed move on to layout k + 1. Every start lies in a cell reached from the
    goal zone, so the result passes `is_solvable`. Same ``(seed, cfg)``, same map, bit
    for bit (given the numpy version).

    Args:
        seed: non-negative seed.
        cfg: the `MAP_FIELDS` of it are used.

    Returns:
        The map, with ``seed`` recorded.

    Raises:
        ValueError: a negative seed (or one >= 2**63), or a configuration no map can
            satisfy (`check_team_fits` and the arena checks).
        RuntimeError: no layout was accepted within `LAYOUT_ATTEMPTS`.
    """
    _check_generation_args(seed, cfg)
    seed = int(seed)
    for attempt in range(LAYOUT_ATTEMPTS):
        lay = _sample_layout(seed, attempt, cfg)
        if lay is None:
            continue
        rng = np.random.default_rng([_START_STREAM, seed, attempt, cfg.n_robots])
        for _ in range(FORMATION_ATTEMPTS):
            starts = _sample_formation(rng, lay, cfg)
            if starts is not None:
                return Map(seed=seed, arena_size=float(cfg.arena_size), polygons=lay.polygons,
                           circles=lay.circles, starts=starts, goal=lay.goal)
    raise RuntimeError(
        f"no solvable map for seed {seed} within {LAYOUT_ATTEMPTS} layouts; the map "
        f"fields of the config may be infeasible: "
        f"{ {k: getattr(cfg, k) for k in MAP_FIELDS} }"
    )
