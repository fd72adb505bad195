"""Compiled geometry of the map generator and the solvability grid.

Signed distances to polygons, the clearance of a point, the free-cell grid of the
configuration space, the flood fill from the goal zone and the cells of the start-goal
annulus, all as numba kernels, plus `_flat_polygons` and `_circles_array`, which give a
map's obstacles the array form the kernels take.

The kernels are compiled on first use and cached on disk (``cache=True``). numba keys a
cache on the file that defines a kernel; the kernels here call only each other, so an
edit to this file rebuilds every one of them.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True)
def _polygon_signed_distance(px, py, verts, start, end):  # pragma: no cover - numba
    """Distance from a point to polygon ``verts[start:end]``, negative inside."""
    inside = False
    best = np.inf
    j = end - 1
    for i in range(start, end):
        xi, yi = verts[i, 0], verts[i, 1]
        xj, yj = verts[j, 0], verts[j, 1]
        if (yi > py) != (yj > py):
            x_cross = xj + (py - yj) * (xi - xj) / (yi - yj)
            if px < x_cross:
                inside = not inside
        dx, dy = xi - xj, yi - yj
        length2 = dx * dx + dy * dy
        t = 0.0
        if length2 > 0.0:
            t = min(1.0, max(0.0, ((px - xj) * dx + (py - yj) * dy) / length2))
        ex, ey = xj + t * dx - px, yj + t * dy - py
        best = min(best, ex * ex + ey * ey)
        j = i
    dist = math.sqrt(best)
    return -dist if inside else dist


@njit(cache=True)
def _clearance(px, py, size, verts, offsets, circles):  # pragma: no cover - numba
    """Distance from a point to the nearest wall, circle or polygon (negative inside)."""
    best = min(px, size - px, py, size - py)
    for c in range(circles.shape[0]):
        d = math.hypot(px - circles[c, 0], py - circles[c, 1]) - circles[c, 2]
        best = min(best, d)
    for p in range(offsets.shape[0] - 1):
        best = min(best, _polygon_signed_distance(px, py, verts, offsets[p], offsets[p + 1]))
    return best


@njit(cache=True)
def _cell_range(lo, hi, cell, n_cells):  # pragma: no cover - numba
    """Cells ``[i0, i1)`` whose centres may lie in ``[lo, hi]``."""
    i0 = max(0, int(math.floor(lo / cell - 0.5)))
    i1 = min(n_cells, int(math.ceil(hi / cell + 0.5)))
    return i0, i1


@njit(cache=True)
def _free_grid(size, cell, n_cells, inflate, verts, offsets, circles):  # pragma: no cover
    """Cells whose centre keeps more than ``inflate`` from every wall and obstacle.

    Returns:
        ``[G, G]`` bool, indexed ``[ix, iy]``, cell centre ``((ix + .5) h, (iy + .5) h)``.
    """
    free = np.empty((n_cells, n_cells), dtype=np.bool_)
    for i in range(n_cells):
        x = (i + 0.5) * cell
        for j in range(n_cells):
            y = (j + 0.5) * cell
            free[i, j] = min(x, size - x, y, size - y) > inflate
    for c in range(circles.shape[0]):
        cx, cy, r = circles[c, 0], circles[c, 1], circles[c, 2]
        i0, i1 = _cell_range(cx - r - inflate, cx + r + inflate, cell, n_cells)
        j0, j1 = _cell_range(cy - r - inflate, cy + r + inflate, cell, n_cells)
        for i in range(i0, i1):
            for j in range(j0, j1):
                if math.hypot((i + 0.5) * cell - cx, (j + 0.5) * cell - cy) - r <= inflate:
                    free[i, j] = False
    for p in range(offsets.shape[0] - 1):
        a, b = offsets[p], offsets[p + 1]
        xs, ys = verts[a:b, 0], verts[a:b, 1]
        i0, i1 = _cell_range(xs.min() - inflate, xs.max() + inflate, cell, n_cells)
        j0, j1 = _cell_range(ys.min() - inflate, ys.max() + inflate, cell, n_cells)
        for i in range(i0, i1):
            for j in range(j0, j1):
                if free[i, j]:
                    d = _polygon_signed_distance((i + 0.5) * cell, (j + 0.5) * cell, verts, a, b)
                    if d <= inflate:
                        free[i, j] = False
    return free


@njit(cache=True)
def _flood_from_goal(free, cell, gx, gy, tol):  # pragma: no cover - numba
    """8-connected flood fill over free cells from those with centre within ``tol`` of goal.

    Returns:
        ``[G, G]`` bool: cells reachable from the goal zone.
    """
    n = free.shape[0]
    reach = np.zeros((n, n), dtype=np.bool_)
    queue = np.empty(n * n, dtype=np.int64)
    head, tail = 0, 0
    i0, i1 = _cell_range(gx - tol, gx + tol, cell, n)
    j0, j1 = _cell_range(gy - tol, gy + tol, cell, n)
    for i in range(i0, i1):
        for j in range(j0, j1):
            inside = math.hypot((i + 0.5) * cell - gx, (j + 0.5) * cell - gy) < tol
            if inside and free[i, j]:
                reach[i, j] = True
                queue[tail] = i * n + j
                tail += 1
    while head < tail:
        i, j = divmod(queue[head], n)
        head += 1
        for di in (-1, 0, 1):
            for dj in (-1, 0, 1):
                a, b = i + di, j + dj
                if 0 <= a < n and 0 <= b < n and free[a, b] and not reach[a, b]:
                    reach[a, b] = True
                    queue[tail] = a * n + b
                    tail += 1
    return reach


@njit(cache=True)
def _annulus_cells(reach, cell, gx, gy, r_min, r_max):  # pragma: no cover - numba
    """Flat ids ``ix * G + iy`` of reachable cells with centre ``r_min..r_max`` from goal."""
    n = reach.shape[0]
    out = np.empty(n * n, dtype=np.int64)
    count = 0
    for i in range(n):
        for j in range(n):
            if reach[i, j]:
                d = math.hypot((i + 0.5) * cell - gx, (j + 0.5) * cell - gy)
                if r_min <= d <= r_max:
                    out[count] = i * n + j
                    count += 1
    return out[:count]


# --------------------------------------------------------------------------------------
# Obstacles as kernel arguments.
# --------------------------------------------------------------------------------------


def _flat_polygons(polygons: tuple[np.ndarray, ...]) -> tuple[np.ndarray, np.ndarray]:
    """Polygons as one vertex array and offsets.

    Returns:
        ``verts [V, 2]`` float64 and ``offsets [P + 1]`` int64 (polygon p is
        ``verts[offsets[p]:offsets[p + 1]]``).
    """
    counts = [len(p) for p in polygons]
    offsets = np.zeros(len(polygons) + 1, dtype=np.int64)
    offsets[1:] = np.cumsum(counts)
    if polygons:
        verts = np.ascontiguousarray(np.concatenate(polygons, axis=0), dtype=np.float64)
    else:
        verts = np.zeros((0, 2))
    return verts, offsets


def _circles_array(circles: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(np.asarray(circles, dtype=np.float64).reshape(-1, 3))
