"""Validation and JSON (de)serialisation of maps.

`validate_map` checks that a map is consistent plain data; `map_to_dict` / `map_from_dict`
turn one map into JSON-ready data and back, and `save_maps` / `load_maps` write and read a
file of maps, validating every one. `_atomic_write` writes a file whole or not at all; the
pool cache (`connav_env.maps.sources`) writes with it too.
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from connav_env.config import EnvConfig
from connav_env.maps.kernels import _clearance, _flat_polygons
from connav_env.maps.types import Map

JSON_FORMAT = "connav_env.maps"
JSON_VERSION = 1


def _float_array(value: Any, shape: tuple[int | None, ...], what: str) -> np.ndarray:
    """``value`` as a finite float64 array of ``shape`` (None: any length)."""
    try:
        arr = np.array(value, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{what} is not an array of numbers ({err})") from None
    if arr.ndim != len(shape) or any(s is not None and a != s for a, s in zip(arr.shape, shape)):
        want = "[" + ", ".join("*" if s is None else str(s) for s in shape) + "]"
        raise ValueError(f"{what} has shape {list(arr.shape)}, expected {want}")
    if not np.isfinite(arr).all():
        raise ValueError(f"{what} holds a non-finite number")
    return arr


def _rows(value: Any, width: int, what: str) -> np.ndarray:
    """``value`` as a finite ``[K, width]`` float64 array; an empty list gives K = 0."""
    if isinstance(value, list) and not value:
        return np.zeros((0, width))
    return _float_array(value, (None, width), what)


def _check_inside(points: np.ndarray, lo: float, hi: float, what: str) -> None:
    bad = np.flatnonzero(((points < lo) | (points > hi)).any(axis=-1))
    if len(bad):
        raise ValueError(
            f"{what} {int(bad[0])} at {points[bad[0]].tolist()} is outside the arena "
            f"[{lo:g}, {hi:g}]^2"
        )


def validate_map(m: Map, robot_radius: float = EnvConfig.robot_radius) -> None:
    """Check that a map is consistent plain data.

    Checks: finite numbers; polygons ``[K >= 3, 2]``, counter-clockwise with positive area,
    inside the arena; circles ``[C, 3]`` with positive radius, centres inside the arena;
    starts ``[N >= 1, 2]`` inside ``[R_r, L - R_r]^2``, pairwise ``>= 2 R_r``, each
    ``>= R_r`` from every obstacle; goal ``[2]`` inside the arena.

    Args:
        m: the map.
        robot_radius: R_r used for the start checks.

    Raises:
        ValueError: naming the first problem found.
    """
    if isinstance(m.seed, bool) or not isinstance(m.seed, (int, np.integer)) or m.seed < -1:
        raise ValueError(f"seed must be an int >= -1, got {m.seed!r}")
    size = float(_float_array(m.arena_size, (), "arena_size"))
    if size <= 0:
        raise ValueError(f"arena_size must be > 0, got {size}")
    for k, poly in enumerate(m.polygons):
        arr = _float_array(poly, (None, 2), f"polygon {k}")
        if len(arr) < 3:
            raise ValueError(f"polygon {k} has {len(arr)} vertices, needs >= 3")
        _check_inside(arr, 0.0, size, f"polygon {k} vertex")
        x, y = arr[:, 0], arr[:, 1]
        area = 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))
        if area <= 0:
            raise ValueError(
                f"polygon {k} has signed area {area:g}; vertices must be counter-clockwise"
            )
    circles = _float_array(m.circles, (None, 3), "circles")
    if (circles[:, 2] <= 0).any():
        raise ValueError(f"circle {int(np.argmax(circles[:, 2] <= 0))} has radius <= 0")
    _check_inside(circles[:, :2], 0.0, size, "circle")
    starts = _float_array(m.starts, (None, 2), "starts")
    if len(starts) < 1:
        raise ValueError("starts holds no robot")
    _check_inside(starts, robot_radius, size - robot_radius, "start")
    gaps = np.hypot(*(starts[:, None] - starts[None]).transpose(2, 0, 1))
    np.fill_diagonal(gaps, np.inf)
    if (gaps < 2 * robot_radius).any():
        i, j = np.unravel_index(int(np.argmin(gaps)), gaps.shape)
        raise ValueError(
            f"starts {i} and {j} overlap: {gaps[i, j]:.4g} m apart < 2 R_r = {2 * robot_radius:g}"
        )
    goal = _float_array(m.goal, (2,), "goal")
    _check_inside(goal[None], 0.0, size, "goal")
    verts, offsets = _flat_polygons(tuple(np.asarray(p, dtype=np.float64) for p in m.polygons))
    for i, p in enumerate(starts):
        clear = _clearance(p[0], p[1], size, verts, offsets, np.ascontiguousarray(circles))
        if clear < robot_radius:
            raise ValueError(
                f"start {i} at {p.tolist()} is {clear:.4g} m from an obstacle or wall "
                f"< R_r = {robot_radius:g} (collides)"
            )


def map_to_dict(m: Map) -> dict[str, Any]:
    """A map as JSON-ready plain data (floats survive a JSON round trip exactly)."""
    return {
        "seed": int(m.seed),
        "arena_size": float(m.arena_size),
        "polygons": [np.asarray(p, dtype=np.float64).tolist() for p in m.polygons],
        "circles": np.asarray(m.circles, dtype=np.float64).reshape(-1, 3).tolist(),
        "starts": np.asarray(m.starts, dtype=np.float64).tolist(),
        "goal": np.asarray(m.goal, dtype=np.float64).tolist(),
    }


_MAP_KEYS = ("seed", "arena_size", "polygons", "circles", "starts", "goal")


def map_from_dict(data: dict[str, Any], robot_radius: float = EnvConfig.robot_radius) -> Map:
    """Inverse of `map_to_dict`, validated with `validate_map`.

    Raises:
        ValueError: a missing or unknown key, a wrong shape, a non-finite number, or any
            problem `validate_map` finds.
    """
    if not isinstance(data, dict):
        raise ValueError(f"a map must be a JSON object, got {type(data).__name__}")
    missing = [k for k in _MAP_KEYS if k not in data]
    if missing:
        raise ValueError(f"missing key(s) {missing}")
    unknown = sorted(set(data) - set(_MAP_KEYS))
    if unknown:
        raise ValueError(f"unknown key(s) {unknown}")
    if not isinstance(data["polygons"], list):
        raise ValueError("polygons must be a list of vertex lists")
    seed = data["seed"]
    if isinstance(seed, bool) or not isinstance(seed, int):
        raise ValueError(f"seed must be an int, got {seed!r}")
    m = Map(
        seed=seed,
        arena_size=float(_float_array(data["arena_size"], (), "arena_size")),
        polygons=tuple(_float_array(p, (None, 2), f"polygon {k}")
                       for k, p in enumerate(data["polygons"])),
        circles=_rows(data["circles"], 3, "circles"),
        starts=_rows(data["starts"], 2, "starts"),
        goal=_float_array(data["goal"], (2,), "goal"),
    )
    validate_map(m, robot_radius)
    return m


def _check_consistent(maps: list[Map]) -> None:
    teams = sorted({m.n_robots for m in maps})
    if len(teams) > 1:
        raise ValueError(f"maps mix team sizes {teams}")
    sizes = sorted({float(m.arena_size) for m in maps})
    if len(sizes) > 1:
        raise ValueError(f"maps mix arena sizes {sizes}")


def save_maps(path: str | os.PathLike, maps: list[Map],
              robot_radius: float = EnvConfig.robot_radius) -> None:
    """Write maps to a JSON file (validated first; same team size and arena).

    Args:
        path: the JSON file (written atomically).
        maps: the maps.
        robot_radius: R_r for the start checks of `validate_map`.

    Raises:
        ValueError: an empty list or an invalid or inconsistent map.
    """
    maps = list(maps)
    if not maps:
        raise ValueError("save_maps needs at least one map")
    for k, m in enumerate(maps):
        try:
            validate_map(m, robot_radius)
        except ValueError as err:
            raise ValueError(f"map {k}: {err}") from None
    _check_consistent(maps)
    doc = {"format": JSON_FORMAT, "version": JSON_VERSION,
           "maps": [map_to_dict(m) for m in maps]}
    text = json.dumps(doc, allow_nan=False)
    _atomic_write(Path(path), text.encode())


def load_maps(path: str | os.PathLike, robot_radius: float = EnvConfig.robot_radius) -> list[Map]:
    """Read maps written by `save_maps`.

    Args:
        path: the JSON file.
        robot_radius: R_r for the start checks of `validate_map`.

    Raises:
        ValueError: naming the file and the problem (bad JSON, wrong format or version,
            missing keys, wrong shapes, non-finite numbers, invalid geometry, mixed team
            sizes or arenas).
    """
    path = Path(path)
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ValueError(f"{path}: not valid JSON ({err})") from None
    try:
        if not isinstance(doc, dict) or doc.get("format") != JSON_FORMAT:
            raise ValueError(f"not a map file (expected an object with format={JSON_FORMAT!r})")
        if doc.get("version") != JSON_VERSION:
            raise ValueError(f"unsupported version {doc.get('version')!r}, expected {JSON_VERSION}")
        items = doc.get("maps")
        if not isinstance(items, list) or not items:
            raise ValueError("'maps' must be a non-empty list")
        maps = []
        for k, item in enumerate(items):
            try:
                maps.append(map_from_dict(item, robot_radius))
            except ValueError as err:
                raise ValueError(f"map {k}: {err}") from None
        _check_consistent(maps)
    except ValueError as err:
        raise ValueError(f"{path}: {err}") from None
    return maps


def _atomic_write(path: Path, data: bytes) -> None:
    """Write a file so that readers see the old or the new content, never a partial one."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; give the file the usual mode
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
