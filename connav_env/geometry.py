"""Pure geometry of the connav world: ray-segment and ray-circle hits, point-segment distance.

Two flavours of the same formulas live here. The scalar ones (`ray_segment_hit`,
`ray_circle_hit`, `point_segment_sq_dist`, `point_segment_dist`) are numba ``@njit``
functions; the compiled simulator core in `connav_env.sim` uses the squared distance and
the fan forms `fan_segment_min` / `fan_disc_min` (the same arithmetic over a run of lidar
beams, with the beam-independent terms hoisted), plus `approx_atan2` to pick the beams. The
batched ones (`ray_segment_distance`, `ray_circle_distance`, `point_segment_distance`) are
plain NumPy, broadcast over any leading batch dimensions, for everything outside the hot
path (map generation, rendering, tests). Rays are ``origin + t * direction`` with a unit
direction and ``t >= 0``; a ray that misses gives ``inf``. `beam_directions` fixes the
lidar beams: beam k points at world angle ``2 * pi * k / n_beams`` (robots have no heading).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

__all__ = [
    "ATAN2_MAX_ERROR",
    "approx_atan2",
    "beam_angles",
    "beam_directions",
    "fan_disc_min",
    "fan_segment_min",
    "point_segment_dist",
    "point_segment_distance",
    "point_segment_sq_dist",
    "ray_circle_distance",
    "ray_circle_hit",
    "ray_segment_distance",
    "ray_segment_hit",
]


def beam_angles(n_beams: int) -> np.ndarray:
    """World angles of the lidar beams.

    Args:
        n_beams: number of beams over 360 degrees.

    Returns:
        ``[n_beams]`` float64, beam k at ``2 * pi * k / n_beams`` radians.
    """
    return 2.0 * np.pi * np.arange(n_beams, dtype=np.float64) / n_beams


def beam_directions(n_beams: int) -> np.ndarray:
    """Unit direction vectors of the lidar beams.

    Args:
        n_beams: number of beams over 360 degrees.

    Returns:
        ``[n_beams, 2]`` float64 rows ``(cos theta_k, sin theta_k)``.
    """
    angles = beam_angles(n_beams)
    return np.stack([np.cos(angles), np.sin(angles)], axis=-1)


# ----------------------------------------------------------------------------------------
# Scalar kernels (numba), used by the compiled simulator core.
# ----------------------------------------------------------------------------------------

ATAN2_MAX_ERROR = 2e-6
"""Bound (rad) on ``|approx_atan2(y, x) - atan2(y, x)|`` (modulo 2 pi); tested densely."""


@njit(cache=True)
def approx_atan2(y, x):
    """A fast polynomial ``atan2`` with absolute error below `ATAN2_MAX_ERROR`.

    The lidar only uses it to pick candidate beams, with a slack wider than the error, and
    decides every hit with the exact intersection test, so the approximation never changes
    a reading; it is used because it is cheaper than ``math.atan2`` (docs/DECISIONS.md,
    "Notes moved from the code").

    Args:
        y: vector y.
        x: vector x.

    Returns:
        An angle in ``[-pi, pi]`` (0 for the zero vector).
    """
    ax = abs(x)
    ay = abs(y)
    hi = max(ax, ay)
    if hi == 0.0:
        return 0.0
    a = min(ax, ay) / hi
    s = a * a
    # Odd minimax polynomial for atan on [0, 1] (max error about 1.7e-6 rad).
    r = ((((-0.0117212 * s + 0.05265332) * s - 0.11643287) * s + 0.19354346) * s
         - 0.33262347) * s * a + 0.99997726 * a
    r = 0.5 * math.pi - r if ay > ax else r
    r = math.pi - r if x < 0.0 else r
    return -r if y < 0.0 else r


@njit(cache=True)
def _segment_hit_ratio(dx, dy, ax, ay, ex, ey, num_t):
    """`ray_segment_hit` as a fraction, with the direction-free terms precomputed.

    ``a = p1 - o``, ``e = p2 - p1``, ``num_t = cross(a, e)``. The sign of the denominator
    is normalised so that the range tests need no division, and the division is left to
    the caller (a lidar compares ``num < best * den`` and divides only on an update).

    Returns:
        ``(num, den)``: the hit distance is ``num / den`` with ``den > 0``; ``(1, 0)`` for a
        miss.
    """
    denom = dx * ey - dy * ex
    num_u = ax * dy - ay * dx
    if denom < 0.0:
        denom, num_t, num_u = -denom, -num_t, -num_u
    if denom != 0.0 and num_t >= 0.0 and 0.0 <= num_u <= denom:
        return num_t, denom
    return 1.0, 0.0


@njit(cache=True)
def ray_segment_hit(ox, oy, dx, dy, x1, y1, x2, y2):
    """Distance along a ray to a segment.

    A ray parallel to the segment is reported as a miss: for the closed polygons and the
    walled arena of a map, a beam grazing along an edge still hits that edge's end vertex
    through the neighbouring (non-parallel) edge, so only an origin lying exactly on the
    edge is affected, and that robot has collided anyway.

    Args:
        ox: ray origin x.
        oy: ray origin y.
        dx: unit direction x.
        dy: unit direction y.
        x1: segment start x.
        y1: segment start y.
        x2: segment end x.
        y2: segment end y.

    Returns:
        ``t >= 0`` such that ``o + t d`` lies on the segment, or ``inf`` when the ray misses.
    """
    ax, ay, ex, ey = x1 - ox, y1 - oy, x2 - x1, y2 - y1
    num, den = _segment_hit_ratio(dx, dy, ax, ay, ex, ey, ax * ey - ay * ex)
    return num / den if den > 0.0 else math.inf


@njit(cache=True)
def _disc_hit_prepared(dx, dy, fx, fy, c):
    """`ray_circle_hit` for an origin outside (``c = |f|^2 - r^2 > 0``, ``f = o - centre``)."""
    b = fx * dx + fy * dy
    disc = b * b - c
    # b >= 0: the centre is behind the origin; disc < 0: the line passes beside the disc
    return -b - math.sqrt(max(disc, 0.0)) if (b < 0.0 and disc >= 0.0) else math.inf


@njit(cache=True)
def ray_circle_hit(ox, oy, dx, dy, cx, cy, r):
    """Distance along a ray to a circle (a filled disc).

    Args:
        ox: ray origin x.
        oy: ray origin y.
        dx: unit direction x.
        dy: unit direction y.
        cx: circle centre x.
        cy: circle centre y.
        r: circle radius.

    Returns:
        The smallest ``t >= 0`` with ``||o + t d - c|| = r``; ``0`` when the origin is inside
        or on the disc (the sensor is blocked); ``inf`` when the ray misses.
    """
    fx = ox - cx
    fy = oy - cy
    c = fx * fx + fy * fy - r * r
    if c <= 0.0:
        return 0.0
    return _disc_hit_prepared(dx, dy, fx, fy, c)


@njit(cache=True)
def _wrap(kk, n):
    """``kk mod n`` for ``kk in [-n, 2n)`` without an integer division."""
    if kk < 0:
        return kk + n
    if kk >= n:
        return kk - n
    return kk


@njit(cache=True, inline="always")
def fan_segment_min(row, cos_b, sin_b, k0, k1, ox, oy, x1, y1, x2, y2):
    """Lower ``row[k]`` to `ray_segment_hit` of beam k, for the beams ``k0..k1`` of a fan.

    Same arithmetic as `ray_segment_hit`, with the beam-independent terms hoisted and the
    sign normalisation done once: a hit needs ``t = num_t / denom >= 0``, so when
    ``num_t != 0`` every hitting beam has ``sign(denom) = sign(num_t)`` and a beam of the
    other sign is a miss (the general per-beam test runs when ``num_t == 0``, an origin on
    the segment's line). That leaves a short, branch-free body per beam.

    Args:
        row: ``[n]`` float64 nearest hits so far, updated in place.
        cos_b: ``[n]`` beam direction x.
        sin_b: ``[n]`` beam direction y.
        k0: first beam, unwrapped, ``>= -n``.
        k1: last beam (inclusive), unwrapped, ``< 2n``; beam ``kk`` is ``kk mod n``.
        ox: fan origin x.
        oy: fan origin y.
        x1: segment start x.
        y1: segment start y.
        x2: segment end x.
        y2: segment end y.
    """
    n = row.shape[0]
    ax, ay, ex, ey = x1 - ox, y1 - oy, x2 - x1, y2 - y1
    num_t = ax * ey - ay * ex
    if num_t == 0.0:
        for kk in range(k0, k1 + 1):
            k = _wrap(kk, n)
            num, den = _segment_hit_ratio(cos_b[k], sin_b[k], ax, ay, ex, ey, num_t)
            if num < row[k] * den:  # never for a miss (den = 0)
                row[k] = num / den
        return
    if num_t < 0.0:
        ax, ay, ex, ey, num_t = -ax, -ay, -ex, -ey, -num_t
    for kk in range(k0, k1 + 1):
        k = _wrap(kk, n)
        dx = cos_b[k]
        dy = sin_b[k]
        den = dx * ey - dy * ex
        num_u = ax * dy - ay * dx
        hit = num_t / den if (den > 0.0 and num_u >= 0.0 and num_u <= den) else math.inf
        row[k] = min(row[k], hit)


@njit(cache=True, inline="always")
def fan_disc_min(row, cos_b, sin_b, k0, k1, ox, oy, cx, cy, r):
    """Lower ``row[k]`` to `ray_circle_hit` of beam k, for the beams ``k0..k1`` of a fan.

    The arguments are those of `fan_segment_min`, with the disc ``(cx, cy, r)`` in place of
    the segment.
    """
    n = row.shape[0]
    fx = ox - cx
    fy = oy - cy
    c = fx * fx + fy * fy - r * r
    if c <= 0.0:  # the origin is inside: every beam is blocked at once
        for kk in range(k0, k1 + 1):
            row[_wrap(kk, n)] = 0.0
        return
    for kk in range(k0, k1 + 1):
        k = _wrap(kk, n)
        row[k] = min(row[k], _disc_hit_prepared(cos_b[k], sin_b[k], fx, fy, c))


@njit(cache=True)
def point_segment_sq_dist(px, py, x1, y1, x2, y2):
    """Squared Euclidean distance from a point to a segment.

    Args:
        px: point x.
        py: point y.
        x1: segment start x.
        y1: segment start y.
        x2: segment end x.
        y2: segment end y.

    Returns:
        ``min_u ||p - (a + u (b - a))||^2`` over ``u in [0, 1]`` (a degenerate segment is a
        point): the squared distance to the nearer end point, or to the foot point
        ``cross(w, e)^2 / |e|^2`` when the projection falls inside.
    """
    ex = x2 - x1
    ey = y2 - y1
    wx = px - x1
    wy = py - y1
    proj = wx * ex + wy * ey
    if proj <= 0.0:
        return wx * wx + wy * wy
    ee = ex * ex + ey * ey
    if proj >= ee:
        vx = px - x2
        vy = py - y2
        return vx * vx + vy * vy
    cross = wx * ey - wy * ex
    return cross * cross / ee


@njit(cache=True)
def point_segment_dist(px, py, x1, y1, x2, y2):
    """Euclidean distance from a point to a segment: the root of `point_segment_sq_dist`."""
    return math.sqrt(point_segment_sq_dist(px, py, x1, y1, x2, y2))


# ----------------------------------------------------------------------------------------
# Batched NumPy versions (same formulas), broadcast over leading dimensions.
# ----------------------------------------------------------------------------------------


def ray_segment_distance(
    origins: np.ndarray, directions: np.ndarray, segments: np.ndarray
) -> np.ndarray:
    """Batched `ray_segment_hit`.

    Args:
        origins: ``[..., 2]`` ray origins.
        directions: ``[..., 2]`` unit ray directions.
        segments: ``[..., 4]`` segments ``(x1, y1, x2, y2)``.

    Returns:
        ``[...]`` float64 hit distances (``inf`` for a miss), the broadcast of the three
        leading shapes.
    """
    o = np.asarray(origins, dtype=np.float64)
    d = np.asarray(directions, dtype=np.float64)
    s = np.asarray(segments, dtype=np.float64)
    ex, ey = s[..., 2] - s[..., 0], s[..., 3] - s[..., 1]
    ax, ay = s[..., 0] - o[..., 0], s[..., 1] - o[..., 1]
    denom = d[..., 0] * ey - d[..., 1] * ex
    sign = np.where(denom < 0.0, -1.0, 1.0)
    denom, num_t = denom * sign, (ax * ey - ay * ex) * sign
    num_u = (ax * d[..., 1] - ay * d[..., 0]) * sign
    hit = (denom != 0.0) & (num_t >= 0.0) & (num_u >= 0.0) & (num_u <= denom)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(hit, num_t / denom, np.inf)


def ray_circle_distance(
    origins: np.ndarray, directions: np.ndarray, circles: np.ndarray
) -> np.ndarray:
    """Batched `ray_circle_hit`.

    Args:
        origins: ``[..., 2]`` ray origins.
        directions: ``[..., 2]`` unit ray directions.
        circles: ``[..., 3]`` circles ``(cx, cy, r)``.

    Returns:
        ``[...]`` float64 hit distances: ``0`` for an origin inside a disc, ``inf`` for a miss.
    """
    o = np.asarray(origins, dtype=np.float64)
    d = np.asarray(directions, dtype=np.float64)
    c = np.asarray(circles, dtype=np.float64)
    fx, fy = o[..., 0] - c[..., 0], o[..., 1] - c[..., 1]
    cc = fx * fx + fy * fy - c[..., 2] ** 2
    b = fx * d[..., 0] + fy * d[..., 1]
    disc = b * b - cc
    with np.errstate(invalid="ignore"):
        t = -b - np.sqrt(disc)
    hit = (b < 0.0) & (disc >= 0.0)
    return np.where(cc <= 0.0, 0.0, np.where(hit, t, np.inf))


def point_segment_distance(points: np.ndarray, segments: np.ndarray) -> np.ndarray:
    """Batched `point_segment_dist`.

    Args:
        points: ``[..., 2]`` points.
        segments: ``[..., 4]`` segments ``(x1, y1, x2, y2)``.

    Returns:
        ``[...]`` float64 distances, the broadcast of the two leading shapes.
    """
    p = np.asarray(points, dtype=np.float64)
    s = np.asarray(segments, dtype=np.float64)
    ex, ey = s[..., 2] - s[..., 0], s[..., 3] - s[..., 1]
    wx, wy = p[..., 0] - s[..., 0], p[..., 1] - s[..., 1]
    proj = wx * ex + wy * ey
    ee = ex * ex + ey * ey
    with np.errstate(divide="ignore", invalid="ignore"):
        foot = (wx * ey - wy * ex) ** 2 / ee
    end_b = (p[..., 0] - s[..., 2]) ** 2 + (p[..., 1] - s[..., 3]) ** 2
    sq = np.where(proj <= 0.0, wx * wx + wy * wy, np.where(proj >= ee, end_b, foot))
    return np.sqrt(sq)
