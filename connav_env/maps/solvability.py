"""Solvability: whether a robot can drive from every start of a map into the goal zone.

The configuration space is rasterised at `GRID_CELL` with obstacles inflated by
``R_r + INFLATE_EXTRA`` and flood-filled from the goal zone (`is_solvable`); the same
reachable grid tells the generator where starts may go.
"""

from __future__ import annotations

import math

import numpy as np

from connav_env.config import EnvConfig
from connav_env.maps.kernels import _circles_array, _clearance, _flat_polygons, _flood_from_goal, _free_grid
from connav_env.maps.types import Map

GRID_CELL = 0.05
"""Cell side of the solvability grid in metres."""
INFLATE_EXTRA = 0.05
"""Inflation beyond R_r of the solvability grid; >= GRID_CELL / sqrt(2), so a path
between free cell centres keeps more than R_r from every obstacle."""

assert INFLATE_EXTRA >= GRID_CELL / math.sqrt(2.0)


def _grid_cells(size: float) -> int:
    return int(math.ceil(size / GRID_CELL - 1e-9))


def _reachable_grid(size: float, verts: np.ndarray, offsets: np.ndarray,
                    circles: np.ndarray, goal: np.ndarray, cfg: EnvConfig) -> np.ndarray:
    """Cells of the inflated configuration space reachable from the goal zone.

    Returns:
        ``[G, G]`` bool, indexed ``[ix, iy]``.
    """
    free = _free_grid(float(size), GRID_CELL, _grid_cells(size),
                      cfg.robot_radius + INFLATE_EXTRA, verts, offsets, circles)
    return _flood_from_goal(free, GRID_CELL, float(goal[0]), float(goal[1]),
                            cfg.goal_tolerance)


def _cell_of(point: np.ndarray, n_cells: int) -> tuple[int, int]:
    i = min(n_cells - 1, max(0, int(point[0] // GRID_CELL)))
    j = min(n_cells - 1, max(0, int(point[1] // GRID_CELL)))
    return i, j


def _starts_reached(reach: np.ndarray, starts: np.ndarray) -> bool:
    return all(reach[_cell_of(p, reach.shape[0])] for p in starts)


def is_solvable(m: Map, cfg: EnvConfig) -> bool:
    """Whether a disc of radius R_r can drive from every start into the goal zone.

    Conservative: the configuration space is rasterised at `GRID_CELL` with obstacles
    inflated by ``R_r + INFLATE_EXTRA`` and flood-filled (8-connected) from the free
    cells whose centres lie in the zone. A start counts as connected when it keeps
    ``R_r + GRID_CELL / sqrt(2)`` from every obstacle and its cell was reached; then the
    polyline start -> cell centres -> zone keeps more than R_r from every obstacle, so
    True means solvable. Other robots are not obstacles here.

    Args:
        m: the map.
        cfg: supplies ``robot_radius`` and ``goal_radius``.
    """
    verts, offsets = _flat_polygons(m.polygons)
    circles = _circles_array(m.circles)
    size = float(m.arena_size)
    reach = _reachable_grid(size, verts, offsets, circles, np.asarray(m.goal, float), cfg)
    need = cfg.robot_radius + GRID_CELL / math.sqrt(2.0)
    for p in np.asarray(m.starts, dtype=np.float64):
        if _clearance(float(p[0]), float(p[1]), size, verts, offsets, circles) < need:
            return False
    return _starts_reached(reach, m.starts)
