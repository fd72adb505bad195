"""Flat storage of many maps: the arrays the pool cache stores, and their `MapSet`.

`_to_flat` puts many maps into a few flat arrays (an ``.npz`` file holds them as they
are), `_from_flat` turns them back into `Map` objects, and `_mapset_from_flat` packs them
straight into a `MapSet` without building the maps.
"""

from __future__ import annotations

import numpy as np

from connav_env.maps.types import Map, MapSet


def _to_flat(maps: list[Map]) -> dict[str, np.ndarray]:
    """Many maps as flat arrays (see `_from_flat`)."""
    polys = [p for m in maps for p in m.polygons]
    circles = [np.asarray(m.circles, dtype=np.float64).reshape(-1, 3) for m in maps]
    return {
        "seeds": np.array([m.seed for m in maps], dtype=np.int64),
        "arena_size": np.array(float(maps[0].arena_size)),
        "n_polygons": np.array([len(m.polygons) for m in maps], dtype=np.int64),
        "n_vertices": np.array([len(p) for p in polys], dtype=np.int64),
        "vertices": np.concatenate(polys) if polys else np.zeros((0, 2)),
        "n_circles": np.array([len(c) for c in circles], dtype=np.int64),
        "circles": np.concatenate(circles),
        "starts": np.stack([m.starts for m in maps]).astype(np.float64),
        "goals": np.stack([m.goal for m in maps]).astype(np.float64),
    }


def _from_flat(flat: dict[str, np.ndarray]) -> list[Map]:
    """Inverse of `_to_flat`."""
    vert_ends = np.cumsum(flat["n_vertices"])
    polys = np.split(flat["vertices"], vert_ends[:-1]) if len(vert_ends) else []
    poly_ends = np.concatenate([[0], np.cumsum(flat["n_polygons"])])
    circ_ends = np.concatenate([[0], np.cumsum(flat["n_circles"])])
    size = float(flat["arena_size"])
    return [
        Map(
            seed=int(flat["seeds"][k]),
            arena_size=size,
            polygons=tuple(np.array(p) for p in polys[poly_ends[k]:poly_ends[k + 1]]),
            circles=np.array(flat["circles"][circ_ends[k]:circ_ends[k + 1]]),
            starts=np.array(flat["starts"][k]),
            goal=np.array(flat["goals"][k]),
        )
        for k in range(len(flat["seeds"]))
    ]


def _mapset_from_flat(flat: dict[str, np.ndarray]) -> MapSet:
    """The `MapSet` of flat maps, vectorised (the same arrays as `MapSet.from_maps`)."""
    n_maps = len(flat["seeds"])
    size = float(flat["arena_size"])
    n_vert = flat["n_vertices"]
    starts_v = np.concatenate([[0], np.cumsum(n_vert)])[:-1]
    nxt = np.arange(len(flat["vertices"])) + 1
    ends = starts_v + n_vert
    nxt[ends - 1] = starts_v  # each polygon's last edge closes back on its first vertex
    edges = np.concatenate([flat["vertices"], flat["vertices"][nxt]], axis=1)
    poly_owner = np.repeat(np.arange(n_maps), flat["n_polygons"])
    edges_per_map = np.bincount(poly_owner, weights=n_vert, minlength=n_maps).astype(np.int64)
    n_segments = 4 + edges_per_map
    segments = np.zeros((n_maps, int(n_segments.max()), 4))
    corners = np.array([[0.0, 0.0], [size, 0.0], [size, size], [0.0, size]])
    segments[:, :4] = np.concatenate([corners, np.roll(corners, -1, axis=0)], axis=1)
    owner = np.repeat(np.arange(n_maps), edges_per_map)
    first_edge = np.concatenate([[0], np.cumsum(edges_per_map)])[:-1]
    segments[owner, 4 + np.arange(len(edges)) - first_edge[owner]] = edges
    n_circles = flat["n_circles"]
    circles = np.zeros((n_maps, max(1, int(n_circles.max())), 3))
    c_owner = np.repeat(np.arange(n_maps), n_circles)
    c_first = np.concatenate([[0], np.cumsum(n_circles)])[:-1]
    circles[c_owner, np.arange(len(flat["circles"])) - c_first[c_owner]] = flat["circles"]
    return MapSet(segments=segments, n_segments=n_segments.astype(np.int64), circles=circles,
                  n_circles=n_circles.astype(np.int64), starts=flat["starts"].copy(),
                  goals=flat["goals"].copy(), seeds=flat["seeds"].copy(), arena_size=size)
