"""The map data types: `Map` (one map as plain data) and `MapSet` (many maps as padded arrays).

`map_digest` lives here too: it defines when two maps are the same (`Map.equals`).
"""

from __future__ import annotations

import dataclasses
import hashlib
from dataclasses import dataclass

import numpy as np

from connav_env.maps.kernels import _circles_array, _clearance, _flat_polygons


@dataclass(frozen=True, eq=False)
class Map:
    """One map.

    Attributes:
        seed: the seed it was generated from (-1 for a hand-made map).
        arena_size: side L of the walled arena ``[0, L] x [0, L]`` in metres.
        polygons: obstacle polygons, each a ``[K, 2]`` float64 array of vertices in
            counter-clockwise order, K >= 3, not repeating the first vertex.
        circles: ``[C, 3]`` float64 circle obstacles ``(cx, cy, r)``.
        starts: ``[N, 2]`` float64 start positions of the robots.
        goal: ``[2]`` float64 centre of the target zone.
    """

    seed: int
    arena_size: float
    polygons: tuple[np.ndarray, ...]
    circles: np.ndarray
    starts: np.ndarray
    goal: np.ndarray

    @property
    def n_robots(self) -> int:
        return int(self.starts.shape[0])

    def segments(self) -> np.ndarray:
        """All wall and polygon-edge segments.

        Returns:
            ``[S, 4]`` float64 rows ``(x1, y1, x2, y2)``: the 4 arena walls first, then
            every polygon edge.
        """
        size = float(self.arena_size)
        corners = np.array([[0.0, 0.0], [size, 0.0], [size, size], [0.0, size]])
        rows = [np.concatenate([corners, np.roll(corners, -1, axis=0)], axis=1)]
        for poly in self.polygons:
            rows.append(np.concatenate([poly, np.roll(poly, -1, axis=0)], axis=1))
        return np.concatenate(rows, axis=0).astype(np.float64)

    def equals(self, other: Map) -> bool:
        """Whether two maps hold exactly the same numbers (bit for bit)."""
        return map_digest(self) == map_digest(other)

    def clearance(self, point: np.ndarray) -> float:
        """Distance from a point to the nearest wall or obstacle (negative inside one).

        Args:
            point: ``[2]`` position in metres.
        """
        verts, offsets = _flat_polygons(self.polygons)
        return float(_clearance(float(point[0]), float(point[1]), float(self.arena_size),
                                verts, offsets, _circles_array(self.circles)))


@dataclass(frozen=True, eq=False)
class MapSet:
    """Many maps as padded arrays, indexed by map id in the simulator core.

    Attributes:
        segments: ``[M, S, 4]`` float64 segments, rows ``>= n_segments[m]`` are padding.
        n_segments: ``[M]`` int64 number of valid segments of each map.
        circles: ``[M, C, 3]`` float64 circles, rows ``>= n_circles[m]`` are padding
            (C >= 1 even when no map has a circle).
        n_circles: ``[M]`` int64 number of valid circles.
        starts: ``[M, N, 2]`` float64 start formations.
        goals: ``[M, 2]`` float64 goals.
        seeds: ``[M]`` int64 seeds.
        arena_size: common arena side in metres.
    """

    segments: np.ndarray
    n_segments: np.ndarray
    circles: np.ndarray
    n_circles: np.ndarray
    starts: np.ndarray
    goals: np.ndarray
    seeds: np.ndarray
    arena_size: float

    def __len__(self) -> int:
        return int(self.goals.shape[0])

    @property
    def n_robots(self) -> int:
        return int(self.starts.shape[1])

    @classmethod
    def from_maps(cls, maps: list[Map]) -> MapSet:
        """Pack maps (same team size and arena) into padded arrays."""
        if not maps:
            raise ValueError("maps must hold at least one Map")
        n = {m.n_robots for m in maps}
        sizes = {float(m.arena_size) for m in maps}
        if len(n) != 1 or len(sizes) != 1:
            raise ValueError(f"maps must share n_robots and arena_size, got {n} and {sizes}")
        segs = [m.segments() for m in maps]
        s_max = max(len(s) for s in segs)
        c_max = max(1, max(len(m.circles) for m in maps))
        segments = np.zeros((len(maps), s_max, 4))
        circles = np.zeros((len(maps), c_max, 3))
        for k, (m, s) in enumerate(zip(maps, segs)):
            segments[k, : len(s)] = s
            circles[k, : len(m.circles)] = m.circles
        return cls(
            segments=segments,
            n_segments=np.array([len(s) for s in segs], dtype=np.int64),
            circles=circles,
            n_circles=np.array([len(m.circles) for m in maps], dtype=np.int64),
            starts=np.stack([m.starts for m in maps]).astype(np.float64),
            goals=np.stack([m.goal for m in maps]).astype(np.float64),
            seeds=np.array([m.seed for m in maps], dtype=np.int64),
            arena_size=sizes.pop(),
        )

    def readonly(self) -> MapSet:
        """This set with every array marked read-only (for sets shared between envs)."""
        for field in dataclasses.fields(self):
            value = getattr(self, field.name)
            if isinstance(value, np.ndarray):
                value.flags.writeable = False
        return self


def map_digest(m: Map) -> str:
    """SHA-256 of a map's numbers and seed, for exact comparison and disjointness checks."""
    h = hashlib.sha256()
    h.update(np.int64(m.seed).tobytes())
    h.update(np.float64(m.arena_size).tobytes())
    for part in (*m.polygons, np.asarray(m.circles).reshape(-1, 3), m.starts, m.goal):
        arr = np.ascontiguousarray(part, dtype=np.float64)
        h.update(np.int64(arr.shape[0]).tobytes())
        h.update(arr.tobytes())
    h.update(np.int64(len(m.polygons)).tobytes())
    return h.hexdigest()
