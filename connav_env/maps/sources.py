"""Splits and sources: the ``train`` / ``test`` splits, the ``random`` pool and its disk cache.

`MapSource` serves the ``train`` and ``test`` splits (`N_SPLIT_MAPS` fixed maps each,
disjoint seed ranges) and the ``random`` split (a pool of `DEFAULT_POOL_SIZE` maps built
once and cached on disk under `cache_dir`). Built sets are shared in memory between
sources of the same map configuration.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import sys
import time
import warnings
import zipfile
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np

from connav_env.config import EnvConfig
from connav_env.maps.flat import _from_flat, _mapset_from_flat, _to_flat
from connav_env.maps.generation import GENERATOR_VERSION, MAP_FIELDS, MAX_MAP_SEED, check_team_fits, generate_map
from connav_env.maps.serialization import _atomic_write
from connav_env.maps.types import Map, MapSet

TRAIN_SEED0 = 0
"""First seed of the training maps."""
TEST_SEED0 = 100_000
"""First seed of the unseen test maps."""
POOL_SEED0 = 1_000_000
"""First seed of the ``random`` split's pool (disjoint from train and test)."""
N_SPLIT_MAPS = 100
"""Maps in the ``train`` and ``test`` splits by default (paper, section III-E)."""
DEFAULT_POOL_SIZE = 5000
"""Maps in the ``random`` split's pool by default."""
SPLITS = ("train", "test", "random")

SLOW_GENERATION_S = 5.0
"""A map set still generating after this many seconds warns once with an estimate ..."""
PROGRESS_EVERY_S = 15.0
"""... and then prints a progress line on stderr this often."""


def _map_key(cfg: EnvConfig) -> tuple[tuple[str, Any], ...]:
    return tuple((name, getattr(cfg, name)) for name in MAP_FIELDS)


def cache_dir() -> Path:
    """Where the ``random`` pool is cached: ``$CONNAV_CACHE``, else the user cache dir."""
    env = os.environ.get("CONNAV_CACHE")
    if env:
        return Path(env).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "connav_env"



def _pool_file(key: tuple[tuple[str, Any], ...], seed0: int, count: int, folder: Path) -> Path:
    ident = json.dumps({"map": key, "seed0": seed0, "count": count, "gen": GENERATOR_VERSION,
                        "numpy": np.__version__.split(".")[:2]}, sort_keys=True)
    digest = hashlib.sha256(ident.encode()).hexdigest()[:20]
    return folder / f"pool-v{GENERATOR_VERSION}-{digest}.npz"


def _generate_flat(key: tuple[tuple[str, Any], ...], seed0: int, count: int) -> dict:
    """Generate maps ``seed0 .. seed0 + count - 1``, saying so when it takes a while.

    After `SLOW_GENERATION_S` seconds a `UserWarning` gives the maps done and an estimate
    of the time left (large teams are slow to place); a progress line follows on stderr
    every `PROGRESS_EVERY_S` seconds until the set is complete.
    """
    cfg = EnvConfig(**dict(key))
    maps: list[Map] = []
    start = last = time.monotonic()
    warned = False
    for k, seed in enumerate(range(seed0, seed0 + count)):
        maps.append(generate_map(seed, cfg))
        now = time.monotonic()
        done, elapsed = k + 1, now - start
        if done == count:
            break
        left = elapsed / done * (count - done)
        if not warned and elapsed >= SLOW_GENERATION_S:
            warned, last = True, now
            warnings.warn(
                f"connav_env: generating {count} maps (seeds {seed0}..{seed0 + count - 1}) for "
                f"n_robots={cfg.n_robots}: {done} done in {elapsed:.0f} s, about {left:.0f} s left; "
                f"progress follows on stderr every {PROGRESS_EVERY_S:.0f} s",
                UserWarning, stacklevel=2)
        elif warned and now - last >= PROGRESS_EVERY_S:
            last = now
            print(f"connav_env: {done}/{count} maps generated in {elapsed:.0f} s, "
                  f"about {left:.0f} s left", file=sys.stderr, flush=True)
    return _to_flat(maps)


def _read_pool(path: Path, key: tuple[tuple[str, Any], ...], seed0: int,
               count: int) -> dict | None:
    """The flat pool stored at ``path``, or None when it is missing, corrupt or stale."""
    if not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as data:
            flat = {k: data[k] for k in data.files}
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as err:
        warnings.warn(f"connav_env: ignoring a corrupt map-pool cache {path} ({err})",
                      stacklevel=4)
        return None
    return flat if _flat_fits(flat, key, seed0, count) else None


def _flat_fits(flat: dict[str, np.ndarray], key: tuple[tuple[str, Any], ...], seed0: int,
               count: int) -> bool:
    """Whether flat maps are complete, self-consistent and of this seed range and config."""
    names = ("seeds", "arena_size", "n_polygons", "n_vertices", "vertices", "n_circles",
             "circles", "starts", "goals")
    if any(k not in flat for k in names):
        return False
    cfg = dict(key)
    f = flat
    return bool(
        np.array_equal(f["seeds"], np.arange(seed0, seed0 + count))
        and f["arena_size"].shape == () and float(f["arena_size"]) == cfg["arena_size"]
        and f["n_polygons"].shape == (count,) and f["n_circles"].shape == (count,)
        and int(f["n_polygons"].sum()) == len(f["n_vertices"])
        and f["vertices"].shape == (int(f["n_vertices"].sum()), 2)
        and f["circles"].shape == (int(f["n_circles"].sum()), 3)
        and f["starts"].shape == (count, cfg["n_robots"], 2)
        and f["goals"].shape == (count, 2)
        and all(np.isfinite(f[k]).all() for k in ("vertices", "circles", "starts", "goals"))
    )


@lru_cache(maxsize=16)
def _pool_flat(key: tuple[tuple[str, Any], ...], seed0: int, count: int,
               folder: str | None) -> dict:
    """The flat maps of a pool: from the disk cache when present, else built and stored."""
    path = _pool_file(key, seed0, count, Path(folder)) if folder else None
    if path is not None:
        flat = _read_pool(path, key, seed0, count)
        if flat is not None:
            return flat
    flat = _generate_flat(key, seed0, count)
    if path is not None:
        try:
            buf = io.BytesIO()
            np.savez(buf, **flat)
            _atomic_write(path, buf.getvalue())
        except OSError as err:
            warnings.warn(f"connav_env: cannot cache the map pool at {path} ({err}); "
                          f"it will be rebuilt next time", stacklevel=3)
    return flat


@lru_cache(maxsize=64)
def _split_flat(key: tuple[tuple[str, Any], ...], seed0: int, count: int) -> dict:
    return _generate_flat(key, seed0, count)


@lru_cache(maxsize=64)
def _cached_mapset(key: tuple[tuple[str, Any], ...], seed0: int, count: int,
                   folder: str | None, pooled: bool) -> MapSet:
    flat = _pool_flat(key, seed0, count, folder) if pooled else _split_flat(key, seed0, count)
    return _mapset_from_flat(flat).readonly()


class MapSource:
    """The maps episodes are drawn from: a fixed split or the ``random`` pool.

    ``train`` and ``test`` hold `N_SPLIT_MAPS` maps of consecutive seeds from `TRAIN_SEED0`
    and `TEST_SEED0`; ``random`` stands for "a fresh map every episode" and draws from a
    pool of `DEFAULT_POOL_SIZE` maps of seeds from `POOL_SEED0` (disjoint from train and
    test), built once and cached on disk (`cache_dir`). Built sets are shared in memory
    between sources of the same map configuration; their arrays are read-only.

    Args:
        cfg: the environment config (its `MAP_FIELDS` matter).
        split: ``"train"``, ``"test"`` or ``"random"``.
        map_seed: first seed, overriding the split's (maps ``map_seed .. map_seed +
            n_maps - 1``), e.g. a fresh evaluation range.
        n_maps: number of maps (pool size for ``random``).
        cache: the folder of the pool cache; None uses `cache_dir()`, False disables
            the disk cache.

    Raises:
        ValueError: an unknown split, ``n_maps < 1``, a negative ``map_seed`` or one whose
            range passes 2**63 - 1, a default range that would run into the next split's
            seeds, or a team no map can hold (`check_team_fits`).
    """

    def __init__(self, cfg: EnvConfig, split: str = "train", map_seed: int | None = None,
                 n_maps: int | None = None, cache: str | os.PathLike | bool | None = None):
        if not isinstance(cfg, EnvConfig):
            raise ValueError(f"cfg must be an EnvConfig, got {type(cfg).__name__}")
        if split not in SPLITS:
            raise ValueError(f"split must be one of {list(SPLITS)}, got {split!r}")
        if n_maps is None:
            n_maps = DEFAULT_POOL_SIZE if split == "random" else N_SPLIT_MAPS
        if isinstance(n_maps, bool) or not isinstance(n_maps, (int, np.integer)) or n_maps < 1:
            raise ValueError(f"n_maps must be an int >= 1, got {n_maps!r}")
        if map_seed is not None and (
            isinstance(map_seed, bool) or not isinstance(map_seed, (int, np.integer))
            or map_seed < 0
        ):
            raise ValueError(f"map_seed must be an int >= 0, got {map_seed!r}")
        if map_seed is not None and map_seed + n_maps - 1 > MAX_MAP_SEED:
            raise ValueError(f"map_seed + n_maps - 1 must be < 2**63 (map seeds are int64), got "
                             f"map_seed={map_seed}, n_maps={n_maps}")
        check_team_fits(cfg)
        seed0 = {"train": TRAIN_SEED0, "test": TEST_SEED0, "random": POOL_SEED0}[split]
        limit = {"train": TEST_SEED0, "test": POOL_SEED0}.get(split)
        if map_seed is None and limit is not None and seed0 + n_maps > limit:
            raise ValueError(f"n_maps={n_maps} would run split {split!r} into the next "
                             f"split's seeds (from {limit}); pass map_seed for a custom range")
        self.cfg = cfg
        self.split = split
        self.map_seed = int(seed0 if map_seed is None else map_seed)
        self.n_maps = int(n_maps)
        pooled = split == "random"
        if cache is False or not pooled:
            folder = None
        else:
            folder = str(cache_dir() if cache is None or cache is True else Path(cache))
        self._args = (_map_key(cfg), self.map_seed, self.n_maps, folder, pooled)
        self._maps: list[Map] | None = None

    @property
    def mapset(self) -> MapSet:
        """The packed maps (shared, read-only arrays)."""
        return _cached_mapset(*self._args)

    @property
    def seeds(self) -> np.ndarray:
        """``[M]`` int64 seeds of the maps, in map-id order."""
        return np.arange(self.map_seed, self.map_seed + self.n_maps, dtype=np.int64)

    @property
    def maps(self) -> list[Map]:
        """The maps as `Map` objects (built on first access)."""
        if self._maps is None:
            key, seed0, count, folder, pooled = self._args
            flat = _pool_flat(key, seed0, count, folder) if pooled else _split_flat(
                key, seed0, count)
            self._maps = _from_flat(flat)
        return list(self._maps)

    def draw(self, rng: np.random.Generator) -> int:
        """A map id for a new episode, uniform over the set."""
        return int(rng.integers(self.n_maps))

    def __len__(self) -> int:
        return self.n_maps

    def __repr__(self) -> str:
        return (f"MapSource(split={self.split!r}, map_seed={self.map_seed}, "
                f"n_maps={self.n_maps}, n_robots={self.cfg.n_robots})")
