"""Maps: plain-data obstacle layouts, their packed batch form, seeded generation and splits.

A `Map` is plain data: polygon and circle obstacles inside a walled square arena
``[0, L] x [0, L]``, a goal and a start formation of N robots. A `MapSet` packs many maps
into padded arrays that the compiled simulator core indexes by map id.

`generate_map(seed, cfg)` draws the obstacles and the goal from ``seed`` alone and the
start formation from ``(seed, cfg.n_robots)``, so team sizes share the obstacle layout of
a seed. Every generated map is checked solvable on a conservative occupancy grid of the
configuration space (`is_solvable`). `MapSource` serves the ``train`` / ``test`` splits
(100 fixed maps each, disjoint seed ranges) and the ``random`` split (a large pre-built
pool, cached on disk). `save_maps` / `load_maps` read and write maps as validated JSON.

Every name of the public API is importable from here; the modules hold, in order of
dependence:

* `connav_env.maps.kernels`: the numba kernels (signed distance, clearance, free grid,
  flood fill, start annulus) and the array form of a map's obstacles they take;
* `connav_env.maps.types`: `Map`, `MapSet` and `map_digest`;
* `connav_env.maps.solvability`: `is_solvable` and the reachable grid (`GRID_CELL`,
  `INFLATE_EXTRA`);
* `connav_env.maps.generation`: `generate_map`, `check_team_fits`, the map parameters
  (`START_MARGIN`, `GOAL_MARGIN`, ...), `MAP_FIELDS` and `GENERATOR_VERSION`;
* `connav_env.maps.serialization`: `validate_map`, `map_to_dict`, `map_from_dict`,
  `save_maps`, `load_maps` (JSON) and the atomic file write;
* `connav_env.maps.flat`: many maps as flat arrays (the pool cache's file content);
* `connav_env.maps.sources`: the splits (`TRAIN_SEED0`, `TEST_SEED0`, `POOL_SEED0`),
  `MapSource`, the ``random`` pool and its disk cache (`cache_dir`).
"""

from __future__ import annotations

from connav_env.maps.flat import _mapset_from_flat as _mapset_from_flat
from connav_env.maps.flat import _to_flat as _to_flat
from connav_env.maps.generation import CIRCLE_FRACTION as CIRCLE_FRACTION
from connav_env.maps.generation import FORMATION_ATTEMPTS as FORMATION_ATTEMPTS
from connav_env.maps.generation import GENERATOR_VERSION as GENERATOR_VERSION
from connav_env.maps.generation import GOAL_MARGIN as GOAL_MARGIN
from connav_env.maps.generation import LAYOUT_ATTEMPTS as LAYOUT_ATTEMPTS
from connav_env.maps.generation import LINK_SLACK as LINK_SLACK
from connav_env.maps.generation import MAP_FIELDS, check_team_fits, generate_map
from connav_env.maps.generation import MAX_MAP_SEED as MAX_MAP_SEED
from connav_env.maps.generation import MIN_ASPECT as MIN_ASPECT
from connav_env.maps.generation import MIN_START_AREA as MIN_START_AREA
from connav_env.maps.generation import OBSTACLE_TRIES as OBSTACLE_TRIES
from connav_env.maps.generation import POLY_VERTICES as POLY_VERTICES
from connav_env.maps.generation import ROBOT_TRIES as ROBOT_TRIES
from connav_env.maps.generation import START_MARGIN as START_MARGIN
from connav_env.maps.serialization import JSON_FORMAT as JSON_FORMAT
from connav_env.maps.serialization import JSON_VERSION as JSON_VERSION
from connav_env.maps.serialization import load_maps, map_from_dict, map_to_dict, save_maps, validate_map
from connav_env.maps.solvability import GRID_CELL as GRID_CELL
from connav_env.maps.solvability import INFLATE_EXTRA as INFLATE_EXTRA
from connav_env.maps.solvability import is_solvable
from connav_env.maps.sources import (
    DEFAULT_POOL_SIZE,
    N_SPLIT_MAPS,
    POOL_SEED0,
    SPLITS,
    TEST_SEED0,
    TRAIN_SEED0,
    MapSource,
    cache_dir,
)
from connav_env.maps.sources import PROGRESS_EVERY_S as PROGRESS_EVERY_S
from connav_env.maps.sources import SLOW_GENERATION_S as SLOW_GENERATION_S
from connav_env.maps.sources import _cached_mapset as _cached_mapset
from connav_env.maps.sources import _generate_flat as _generate_flat
from connav_env.maps.sources import _map_key as _map_key
from connav_env.maps.sources import _pool_flat as _pool_flat
from connav_env.maps.types import Map, MapSet, map_digest

__all__ = [
    "Map", "MapSet", "MapSource", "check_team_fits", "generate_map", "is_solvable", "validate_map",
    "map_to_dict", "map_from_dict", "save_maps", "load_maps", "map_digest",
    "cache_dir", "TRAIN_SEED0", "TEST_SEED0", "POOL_SEED0", "N_SPLIT_MAPS",
    "DEFAULT_POOL_SIZE", "SPLITS", "MAP_FIELDS",
]
