"""Tests of connav_env.maps: generation invariants, solvability, splits, caching, JSON.

Every invariant is checked by brute-force geometry written here (not the module's
compiled helpers), and solvability by an independent grid search.
"""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys

import numpy as np
import pytest
from scipy import ndimage

from connav_env import maps as M
from connav_env.config import EnvConfig
from connav_env.maps import (
    POOL_SEED0,
    TEST_SEED0,
    TRAIN_SEED0,
    Map,
    MapSet,
    MapSource,
    generate_map,
    is_solvable,
    load_maps,
    map_digest,
    map_from_dict,
    map_to_dict,
    save_maps,
)

CFG = EnvConfig()
R = CFG.robot_radius

# ---------------------------------------------------------------- brute-force geometry


def point_segment_distance(p: np.ndarray, seg: np.ndarray) -> np.ndarray:
    """[P, 2] points, one segment (x1, y1, x2, y2) -> [P] distances."""
    a, b = seg[:2], seg[2:]
    ab = b - a
    t = np.clip((p - a) @ ab / (ab @ ab), 0.0, 1.0)
    return np.hypot(*(a + t[:, None] * ab - p).T)


def inside_convex(p: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """[P, 2] points inside a convex CCW polygon [K, 2] (all edge cross products >= 0)."""
    inside = np.ones(len(p), dtype=bool)
    for a, b in zip(poly, np.roll(poly, -1, axis=0)):
        inside &= (b[0] - a[0]) * (p[:, 1] - a[1]) - (b[1] - a[1]) * (p[:, 0] - a[0]) >= 0
    return inside


def clearance(m: Map, p: np.ndarray) -> np.ndarray:
    """[P, 2] points -> [P] distance to the nearest wall, edge or circle (<= 0 inside)."""
    p = np.atleast_2d(p)
    d = np.full(len(p), np.inf)
    for seg in m.segments():
        d = np.minimum(d, point_segment_distance(p, seg))
    for poly in m.polygons:
        d[inside_convex(p, poly)] = 0.0
    for cx, cy, r in m.circles:
        d = np.minimum(d, np.hypot(p[:, 0] - cx, p[:, 1] - cy) - r)
    return d


def connected(points: np.ndarray, r_c: float) -> bool:
    adj = np.linalg.norm(points[:, None] - points[None], axis=-1) <= r_c
    seen, todo = {0}, [0]
    while todo:
        i = todo.pop()
        for j in np.flatnonzero(adj[i]):
            if j not in seen:
                seen.add(int(j))
                todo.append(int(j))
    return len(seen) == len(points)


def bfs_solvable(m: Map, cfg: EnvConfig = CFG, cell: float = 0.02) -> list[bool]:
    """Per start: reachable from the goal on a fine grid with obstacles inflated by R_r only.

    Any path `is_solvable` accepts keeps more than R_r + 0.0146 from obstacles, and every
    cell that path crosses here has its centre within cell / sqrt(2) = 0.0141 of it, so
    this (less conservative) search must find it too.
    """
    n = int(np.ceil(m.arena_size / cell))
    centres = (np.arange(n) + 0.5) * cell
    xx, yy = np.meshgrid(centres, centres, indexing="ij")
    free = (clearance(m, np.stack([xx.ravel(), yy.ravel()], 1)) > cfg.robot_radius).reshape(n, n)

    def cell_of(p):
        return tuple(np.minimum((np.asarray(p) // cell).astype(int), n - 1))

    labels, _ = ndimage.label(free, structure=np.ones((3, 3)))  # 8-connected components
    goal_label = labels[cell_of(m.goal)]
    assert goal_label > 0, "goal cell is not free"
    reach = labels == goal_label
    return [bool(reach[cell_of(p)]) for p in m.starts]


def wall_map(gap: float, starts=((1.0, 4.0),), goal=(7.0, 4.0)) -> Map:
    """A hand-made map: a wall across x = 4 with one opening of width ``gap``."""
    lo, hi = 4.0 - gap / 2, 4.0 + gap / 2
    polys = [np.array([[3.9, 0.0], [4.1, 0.0], [4.1, lo], [3.9, lo]]),
             np.array([[3.9, hi], [4.1, hi], [4.1, 8.0], [3.9, 8.0]])]
    if gap <= 0:
        polys = [np.array([[3.9, 0.0], [4.1, 0.0], [4.1, 8.0], [3.9, 8.0]])]
    return Map(seed=-1, arena_size=8.0, polygons=tuple(polys), circles=np.zeros((0, 3)),
               starts=np.array(starts, dtype=float), goal=np.array(goal, dtype=float))


def layout_key(m: Map) -> bytes:
    return b"".join([*(p.tobytes() for p in m.polygons), m.circles.tobytes(), m.goal.tobytes()])


# ---------------------------------------------------------------- generation


SEEDS = list(range(TRAIN_SEED0, TRAIN_SEED0 + 100)) + list(range(TEST_SEED0, TEST_SEED0 + 100))


@pytest.fixture(scope="module")
def generated() -> dict[int, list[Map]]:
    """200 maps (train and test seeds) for N = 1, 4, 10, and 30 maps for other sizes."""
    out = {n: [generate_map(s, EnvConfig(n_robots=n)) for s in SEEDS] for n in (1, 4, 10)}
    out.update({n: [generate_map(s, EnvConfig(n_robots=n)) for s in SEEDS[::7]]
                for n in (2, 3, 5, 6, 7, 8, 9)})
    return out


def test_generated_maps_satisfy_the_invariants(generated):
    kinds = set()
    for n, maps in generated.items():
        cfg = EnvConfig(n_robots=n)
        for m in maps:
            where = f"seed {m.seed}, N={n}"
            assert m.n_robots == n and m.arena_size == cfg.arena_size
            n_obs = len(m.polygons) + len(m.circles)
            assert cfg.min_obstacles <= n_obs <= cfg.max_obstacles, where
            for poly in m.polygons:
                kinds.add(len(poly))
                assert 3 <= len(poly) <= 6
                e = np.roll(poly, -1, axis=0) - poly
                f = np.roll(e, -1, axis=0)
                cross = e[:, 0] * f[:, 1] - e[:, 1] * f[:, 0]
                assert (cross > 0).all(), f"{where}: polygon not strictly convex CCW"
                extent = np.linalg.norm(poly[:, None] - poly[None], axis=-1).max()
                assert extent <= cfg.max_obstacle_size + 1e-9
                assert (poly >= 0).all() and (poly <= cfg.arena_size).all()
            if len(m.circles):
                kinds.add("circle")
                r = m.circles[:, 2]
                assert (r >= cfg.min_obstacle_size / 2).all()
                assert (r <= cfg.max_obstacle_size / 2).all()
            # start formation
            s = m.starts
            gaps = np.linalg.norm(s[:, None] - s[None], axis=-1) + np.eye(n) * 1e9
            assert gaps.min() >= 2 * R + M.START_MARGIN - 1e-12, where
            assert clearance(m, s).min() >= R + M.START_MARGIN - 1e-12, where
            assert connected(s, cfg.comm_range), where
            centre = np.linalg.norm(s.mean(axis=0) - m.goal)
            assert cfg.min_start_goal <= centre <= cfg.max_start_goal, where
            assert (np.linalg.norm(s - m.goal, axis=1) >= cfg.goal_radius + R).all(), where
            # goal zone free of obstacles and walls with margin
            assert clearance(m, m.goal)[0] >= cfg.goal_radius + M.GOAL_MARGIN - 1e-12, where
    assert kinds >= {3, 4, 5, 6, "circle"}


def test_team_sizes_share_the_layout_of_a_seed(generated):
    for k in range(len(SEEDS)):
        keys = {layout_key(generated[n][k]) for n in (1, 4, 10)}
        assert len(keys) == 1, f"seed {SEEDS[k]}"
        assert not np.array_equal(generated[4][k].starts[:1], generated[1][k].starts)


def test_generation_is_deterministic_and_seeds_differ():
    cfg = EnvConfig(n_robots=5)
    a, b = generate_map(17, cfg), generate_map(17, cfg)
    assert a.equals(b) and map_digest(a) == map_digest(b)
    assert not generate_map(18, cfg).equals(a)
    layouts = {layout_key(generate_map(s, cfg)) for s in range(40)}
    assert len(layouts) == 40


def test_generation_is_identical_in_a_fresh_process():
    seeds = [0, 5, 100_001]
    here = [map_digest(generate_map(s, EnvConfig(n_robots=3))) for s in seeds]
    code = ("from connav_env.maps import generate_map, map_digest;"
            "from connav_env.config import EnvConfig;"
            f"print(' '.join(map_digest(generate_map(s, EnvConfig(n_robots=3))) for s in {seeds}))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == here


def test_generated_maps_pass_is_solvable_and_the_independent_search(generated):
    for m in generated[4][:3] + generated[10][:2]:
        assert is_solvable(m, CFG)
        assert all(bfs_solvable(m)), f"seed {m.seed}"


CLUTTERED = EnvConfig(n_robots=3, min_obstacles=25, max_obstacles=35, min_obstacle_size=0.8,
                      max_obstacle_size=2.0)


def test_cluttered_maps_are_still_solvable():
    for seed in range(4):
        m = generate_map(seed, CLUTTERED)
        assert is_solvable(m, CLUTTERED)
        assert all(bfs_solvable(m, CLUTTERED)), f"seed {seed}"


def test_is_solvable_is_conservative_against_the_independent_search():
    """On cluttered layouts, random single starts: solvable here implies solvable there."""
    rng = np.random.default_rng(0)
    agree = total = unsolvable = 0
    for seed in range(2):
        base = generate_map(seed, dataclasses.replace(CLUTTERED, n_robots=1))
        pts = rng.uniform(0.3, 7.7, (400, 2))
        pts = pts[clearance(base, pts) >= R + M.START_MARGIN][:40]
        probe = dataclasses.replace(base, starts=pts)  # one search for all points
        truth = bfs_solvable(probe, CLUTTERED)
        for p, true in zip(pts, truth):
            ours = is_solvable(dataclasses.replace(base, starts=p[None]), CLUTTERED)
            assert not ours or true, f"seed {seed}: {p} judged solvable but is not"
            agree += ours == true
            total += 1
            unsolvable += not true
    assert agree / total >= 0.9
    assert total >= 60 and unsolvable >= 3  # the layouts do have enclosed pockets


@pytest.mark.parametrize("gap, solvable", [(0.0, False), (2 * R - 0.02, False),
                                           (2 * R + 0.3, True), (4.0, True)])
def test_hand_made_wall_maps(gap, solvable):
    m = wall_map(gap)
    assert is_solvable(m, CFG) is solvable
    assert bfs_solvable(m)[0] is solvable


def test_generate_map_rejects_bad_arguments():
    for seed in (-1, True, 1.5, 2**63):
        with pytest.raises(ValueError, match="seed"):
            generate_map(seed, CFG)
    with pytest.raises(ValueError, match="cfg"):
        generate_map(0, {"n_robots": 4})
    with pytest.raises(ValueError, match="max_obstacle_size"):
        generate_map(0, EnvConfig(max_obstacle_size=9.0))


def _fits(**kw) -> bool:
    try:
        M.check_team_fits(EnvConfig(**kw))
    except ValueError:
        return False
    return True


def test_a_team_no_map_can_hold_is_refused_at_once_with_the_areas():
    import time

    start = time.monotonic()
    with pytest.raises(ValueError, match=r"n_robots=1000 cannot start in this arena: 1000 start discs "
                                         r"of diameter 0.46 m .* cover 166.2 m\^2, more than the 62.4 m\^2"):
        MapSource(EnvConfig(n_robots=1000, goal_radius=3.0))
    with pytest.raises(ValueError, match=r"n_robots=40 cannot all be in the target zone.*goal_radius > 1.14"):
        MapSource(EnvConfig(n_robots=40))
    with pytest.raises(ValueError, match="cannot start in this arena"):
        generate_map(0, EnvConfig(n_robots=1000, goal_radius=3.0))
    assert time.monotonic() - start < 1.0  # refused before any map is drawn
    # The bounds by hand: 375 discs of 0.23 m radius fill 62.3 of the 62.41 m^2, 376 do not;
    # 30 * 0.18^2 = 0.972 < 1.0 = R_g^2, 31 * 0.18^2 = 1.0044 >= 1.0.
    assert _fits(n_robots=375, goal_radius=3.9) and not _fits(n_robots=376, goal_radius=3.9)
    assert _fits(n_robots=30) and not _fits(n_robots=31)
    assert _fits(n_robots=1, robot_radius=0.9, goal_radius=1.0)  # one robot needs no packing


def test_slow_generation_warns_then_prints_progress(monkeypatch, capsys):
    monkeypatch.setattr(M.sources, "SLOW_GENERATION_S", 0.0)
    monkeypatch.setattr(M.sources, "PROGRESS_EVERY_S", 0.0)
    with pytest.warns(UserWarning, match=r"generating 3 maps \(seeds 777000..777002\) for n_robots=2: "
                                         r"1 done in \d+ s, about \d+ s left"):
        M._generate_flat(M._map_key(EnvConfig(n_robots=2)), 777_000, 3)
    err = capsys.readouterr().err
    assert "connav_env: 2/3 maps generated in" in err and "3/3" not in err


def test_infeasible_config_raises_runtime_error():
    cfg = EnvConfig(arena_size=3.0, min_start_goal=4.0, max_start_goal=4.1, max_obstacle_size=1.0)
    with pytest.raises(RuntimeError, match="seed 0"):
        generate_map(0, cfg)


def test_maps_without_obstacles_pack_and_round_trip(tmp_path):
    cfg = EnvConfig(min_obstacles=0, max_obstacles=0, n_robots=2)
    maps = [generate_map(s, cfg) for s in range(3)]
    assert all(not m.polygons and not len(m.circles) for m in maps)
    ms = M._mapset_from_flat(M._to_flat(maps))
    assert ms.segments.shape == (3, 4, 4) and ms.circles.shape == (3, 1, 3)
    save_maps(tmp_path / "e.json", maps)
    assert all(a.equals(b) for a, b in zip(maps, load_maps(tmp_path / "e.json")))


# ---------------------------------------------------------------- splits and sources


def content_key(m: Map) -> str:
    return map_digest(dataclasses.replace(m, seed=0))


def test_train_and_test_splits_are_disjoint():
    train, test = MapSource(CFG, "train"), MapSource(CFG, "test")
    assert len(train) == len(test) == 100
    assert list(train.seeds) == list(range(TRAIN_SEED0, TRAIN_SEED0 + 100))
    assert list(test.seeds) == list(range(TEST_SEED0, TEST_SEED0 + 100))
    assert not set(train.seeds) & set(test.seeds)
    assert not {content_key(m) for m in train.maps} & {content_key(m) for m in test.maps}
    train_goals = {m.goal.tobytes() for m in train.maps}
    assert not train_goals & {m.goal.tobytes() for m in test.maps}
    assert list(train.mapset.seeds) == list(train.seeds)


def test_mapset_matches_from_maps_and_is_shared_read_only():
    a, b = MapSource(CFG, "test", n_maps=20), MapSource(dataclasses.replace(CFG, w_goal=3.0),
                                                         "test", n_maps=20)
    assert a.mapset is b.mapset  # reward weights do not change the maps
    ref = MapSet.from_maps(a.maps)
    for f in dataclasses.fields(MapSet):
        x, y = getattr(a.mapset, f.name), getattr(ref, f.name)
        assert np.array_equal(x, y) and np.asarray(x).dtype == np.asarray(y).dtype, f.name
    with pytest.raises(ValueError):
        a.mapset.starts[0, 0, 0] = 1.0
    assert MapSource(dataclasses.replace(CFG, n_robots=2), "test", n_maps=20).mapset.n_robots == 2


def test_map_seed_and_n_maps_override():
    src = MapSource(CFG, "test", map_seed=500_000, n_maps=7)
    assert list(src.seeds) == list(range(500_000, 500_007)) and len(src) == 7
    assert [m.seed for m in src.maps] == list(src.seeds)
    assert src.maps[3].equals(generate_map(500_003, CFG))


def test_draw_is_uniform_over_the_set_and_seeded():
    src = MapSource(CFG, "train", n_maps=10)
    draws = [src.draw(np.random.default_rng(3)) for _ in range(3)]
    assert len(set(draws)) == 1
    rng = np.random.default_rng(0)
    counts = np.bincount([src.draw(rng) for _ in range(5000)], minlength=10)
    assert len(counts) == 10 and counts.min() > 400


@pytest.mark.parametrize("kwargs, name", [
    ({"split": "val"}, "split"), ({"n_maps": 0}, "n_maps"), ({"n_maps": -3}, "n_maps"),
    ({"n_maps": True}, "n_maps"), ({"n_maps": 2.0}, "n_maps"), ({"map_seed": -1}, "map_seed"),
    ({"map_seed": 1.5}, "map_seed"), ({"n_maps": 100_001}, "n_maps"),
    ({"split": "test", "n_maps": 900_001}, "n_maps"),
    ({"map_seed": 2**63}, "map_seed"), ({"map_seed": 2**63 - 5, "n_maps": 10}, "map_seed"),
])
def test_map_source_rejects_bad_arguments(kwargs, name):
    with pytest.raises(ValueError, match=name):
        MapSource(CFG, **kwargs)


def test_random_pool_is_disjoint_from_the_test_split():
    pool_seeds = range(POOL_SEED0, POOL_SEED0 + M.DEFAULT_POOL_SIZE)
    assert not set(pool_seeds) & set(range(TEST_SEED0, TEST_SEED0 + 100))
    assert not set(pool_seeds) & set(range(TRAIN_SEED0, TRAIN_SEED0 + 100))
    assert M.DEFAULT_POOL_SIZE >= 1000 and POOL_SEED0 > TEST_SEED0 + 100
    src = MapSource(CFG, "random", n_maps=40, cache=False)
    assert list(src.seeds) == list(range(POOL_SEED0, POOL_SEED0 + 40))
    test = {content_key(m) for m in MapSource(CFG, "test").maps}
    assert not {content_key(m) for m in src.maps} & test


def test_random_pool_is_cached_on_disk(tmp_path, monkeypatch):
    cfg = EnvConfig(n_robots=2)
    src = MapSource(cfg, "random", n_maps=12, cache=tmp_path)
    built = src.mapset
    files = list(tmp_path.glob("pool-*.npz"))
    assert len(files) == 1 and not list(tmp_path.glob(".*tmp"))
    # A second process would load it: clear the in-memory caches, forbid generation.
    M._pool_flat.cache_clear()
    M._cached_mapset.cache_clear()
    monkeypatch.setattr(M.sources, "generate_map", lambda *a: pytest.fail("pool was rebuilt"))
    again = MapSource(cfg, "random", n_maps=12, cache=tmp_path)
    assert np.array_equal(again.mapset.segments, built.segments)
    assert all(a.equals(b) for a, b in zip(again.maps, src.maps))
    # Another config or size gets another file.
    monkeypatch.undo()
    assert len(MapSource(cfg, "random", n_maps=5, cache=tmp_path).mapset) == 5
    assert len(list(tmp_path.glob("pool-*.npz"))) == 2


def test_corrupt_pool_cache_is_rebuilt(tmp_path):
    cfg = EnvConfig(n_robots=2)
    ref = MapSource(cfg, "random", n_maps=6, cache=tmp_path).mapset
    (path,) = tmp_path.glob("pool-*.npz")
    path.write_bytes(b"PK\x03\x04 not a zip")
    M._pool_flat.cache_clear()
    M._cached_mapset.cache_clear()
    with pytest.warns(UserWarning, match="corrupt"):
        got = MapSource(cfg, "random", n_maps=6, cache=tmp_path).mapset
    assert np.array_equal(got.starts, ref.starts)
    assert np.load(path)["seeds"].shape == (6,)


def test_unwritable_pool_cache_falls_back(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    with pytest.warns(UserWarning, match="cannot cache"):
        ms = MapSource(EnvConfig(n_robots=2), "random", n_maps=4, cache=blocker / "sub").mapset
    assert len(ms) == 4


def test_cache_dir_honours_the_environment(monkeypatch, tmp_path):
    monkeypatch.setenv("CONNAV_CACHE", str(tmp_path / "c"))
    assert M.cache_dir() == tmp_path / "c"
    monkeypatch.delenv("CONNAV_CACHE")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "x"))
    assert M.cache_dir() == tmp_path / "x" / "connav_env"


# ---------------------------------------------------------------- JSON


def test_json_round_trip_is_exact(tmp_path):
    maps = [generate_map(s, EnvConfig(n_robots=6)) for s in range(8)]
    path = tmp_path / "maps.json"
    save_maps(path, maps)
    back = load_maps(path)
    assert len(back) == len(maps)
    for a, b in zip(maps, back):
        assert a.seed == b.seed and a.arena_size == b.arena_size
        assert len(a.polygons) == len(b.polygons)
        for p, q in zip(a.polygons, b.polygons):
            assert p.dtype == q.dtype == np.float64 and np.array_equal(p, q)
        for f in ("circles", "starts", "goal"):
            x, y = getattr(a, f), getattr(b, f)
            assert x.shape == y.shape and x.tobytes() == y.tobytes(), f
    d = json.loads(json.dumps(map_to_dict(maps[0])))
    assert map_from_dict(d).equals(maps[0])


def good_doc() -> dict:
    maps = [generate_map(s, EnvConfig(n_robots=3)) for s in (0, 1)]
    return {"format": M.JSON_FORMAT, "version": M.JSON_VERSION,
            "maps": [map_to_dict(m) for m in maps]}


def corrupt(doc: dict, how: str) -> str:
    m = doc["maps"][1]
    if how == "bad json":
        return json.dumps(doc)[:-7]
    if how == "missing key":
        del m["goal"]
    elif how == "unknown key":
        m["colour"] = "red"
    elif how == "wrong shape":
        m["starts"] = [[1.0, 2.0, 3.0]] * 3
    elif how == "non-finite":
        return json.dumps(doc).replace(json.dumps(m["goal"][0]), "NaN", 1)
    elif how == "short polygon":
        m["polygons"] = [[[1.0, 1.0], [2.0, 1.0]]]
    elif how == "clockwise polygon":
        m["polygons"] = [[[1.0, 1.0], [1.0, 2.0], [2.0, 1.0]]]
    elif how == "start outside":
        m["starts"][2] = [8.5, 4.0]
    elif how == "overlapping robots":
        m["starts"][1] = [m["starts"][0][0] + 0.1, m["starts"][0][1]]
    elif how == "goal outside":
        m["goal"] = [-1.0, 4.0]
    elif how == "mixed teams":
        m["starts"] = m["starts"][:2]
    elif how == "start in obstacle":
        m["circles"] = [[*m["starts"][0], 0.3]]
    elif how == "not a string":
        m["circles"] = "none"
    elif how == "wrong format":
        doc["format"] = "something else"
    elif how == "no maps":
        doc["maps"] = []
    return json.dumps(doc)


@pytest.mark.parametrize("how, message", [
    ("bad json", "not valid JSON"), ("missing key", r"map 1: missing key.*goal"),
    ("unknown key", "unknown key.*colour"), ("wrong shape", r"starts has shape \[3, 3\]"),
    ("non-finite", "goal holds a non-finite"), ("short polygon", "polygon 0 has 2 vertices"),
    ("clockwise polygon", "counter-clockwise"), ("start outside", "start 2 .* outside the arena"),
    ("overlapping robots", "starts 0 and 1 overlap"), ("goal outside", "goal 0 .* outside"),
    ("mixed teams", r"mix team sizes \[2, 3\]"), ("start in obstacle", "start 0 .*collides"),
    ("not a string", "circles is not an array"), ("wrong format", "not a map file"),
    ("no maps", "non-empty list"),
])
def test_corrupt_files_name_the_file_and_the_problem(tmp_path, how, message):
    path = tmp_path / f"{how.replace(' ', '_')}.json"
    path.write_text(corrupt(good_doc(), how))
    with pytest.raises(ValueError, match=message) as err:
        load_maps(path)
    assert str(path) in str(err.value)


def test_save_maps_rejects_invalid_and_mixed_maps(tmp_path):
    a, b = generate_map(0, EnvConfig(n_robots=2)), generate_map(0, EnvConfig(n_robots=3))
    with pytest.raises(ValueError, match="mix team sizes"):
        save_maps(tmp_path / "x.json", [a, b])
    with pytest.raises(ValueError, match="at least one"):
        save_maps(tmp_path / "x.json", [])
    bad = dataclasses.replace(a, goal=np.array([np.inf, 1.0]))
    with pytest.raises(ValueError, match="map 0: goal holds a non-finite"):
        save_maps(tmp_path / "x.json", [bad])
    assert not (tmp_path / "x.json").exists()


def test_test_split_matches_the_frozen_fixture():
    """The 100 unseen test maps (N = 4) are exactly those frozen in tests/env/data.

    Regenerate on purpose only, with ``python -m tests.env.make_fixtures``.
    """
    from pathlib import Path

    from connav_env.maps import load_maps

    frozen = load_maps(Path(__file__).parent / "data" / "test_split_n4.json")
    current = MapSource(EnvConfig(n_robots=4), split="test", cache=False).maps
    assert [m.seed for m in frozen] == [m.seed for m in current]
    for a, b in zip(frozen, current):
        assert len(a.polygons) == len(b.polygons)
        for pa, pb in zip(a.polygons, b.polygons):
            np.testing.assert_allclose(pa, pb, atol=1e-9)
        np.testing.assert_allclose(a.circles, b.circles, atol=1e-9)
        np.testing.assert_allclose(a.starts, b.starts, atol=1e-9)
        np.testing.assert_allclose(a.goal, b.goal, atol=1e-9)
