from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import PIL  # noqa: F401  (the render extra; installed by the README test command)
import pytest

from connav_env import render  # noqa: E402
from connav_env.config import EnvConfig  # noqa: E402
from connav_env.maps import Map, MapSet  # noqa: E402
from connav_env.render import (  # noqa: E402
    HumanViewer,
    render_frame,
    robot_colours,
    save_gif,
    world_to_pixel,
)

CFG = EnvConfig(n_robots=2)
SIZE = 512
SQUARE = np.array([[2.0, 2.0], [3.0, 2.0], [3.0, 3.0], [2.0, 3.0]])
GOAL = np.array([6.0, 6.0])


def make_mapset() -> MapSet:
    m = Map(seed=-1, arena_size=8.0, polygons=(SQUARE,), circles=np.array([[6.0, 2.0, 0.5]]),
            starts=np.array([[1.0, 5.0], [2.0, 5.0]]), goal=GOAL)
    return MapSet.from_maps([m])


MAPSET = make_mapset()


def pixel(frame: np.ndarray, xy) -> np.ndarray:
    col, row = np.floor(world_to_pixel(np.asarray(xy, float), 8.0, frame.shape[0])).astype(int)
    return frame[row, col].astype(int)


def patch(frame: np.ndarray, xy, r: int = 1) -> np.ndarray:
    col, row = np.floor(world_to_pixel(np.asarray(xy, float), 8.0, frame.shape[0])).astype(int)
    return frame[row - r: row + r + 1, col - r: col + r + 1].reshape(-1, 3).astype(int)


def has_colour(frame, xy, colour, tol=30, r=1) -> bool:
    return bool(np.any(np.max(np.abs(patch(frame, xy, r) - np.array(colour)), axis=-1) <= tol))


def greenish(pixels: np.ndarray) -> np.ndarray:
    return (pixels[..., 1] > pixels[..., 0] + 60) & (pixels[..., 1] > pixels[..., 2] + 60)


def test_shape_dtype_and_size():
    frame = render_frame(MAPSET, 0, MAPSET.starts[0], CFG)
    assert frame.shape == (SIZE, SIZE, 3) and frame.dtype == np.uint8
    small = render_frame(MAPSET, 0, MAPSET.starts[0], CFG, size=200)
    assert small.shape == (200, 200, 3)


def test_background_walls_obstacles_and_robots():
    pos = np.array([[1.0, 5.0], [4.0, 4.0]])
    frame = render_frame(MAPSET, 0, pos, CFG)
    assert tuple(pixel(frame, [4.0, 1.0])) == render.BACKGROUND
    assert tuple(pixel(frame, [2.5, 2.5])) == render.OBSTACLE  # polygon interior
    assert tuple(pixel(frame, [6.0, 2.0])) == render.OBSTACLE  # circle interior
    assert np.all(pixel(frame, [4.0, 0.0]) < 80)  # bottom wall is dark
    colours = robot_colours(2)
    for p, c in zip(pos, colours):
        assert tuple(pixel(frame, p)) == c
    # the disc has radius R_r: inside at 0.8 R_r, background at 1.3 R_r
    assert tuple(pixel(frame, pos[1] + [0.8 * CFG.robot_radius, 0])) == colours[1]
    assert tuple(pixel(frame, pos[1] + [1.3 * CFG.robot_radius, 0])) == render.BACKGROUND


def test_target_is_a_red_dashed_circle():
    frame = render_frame(MAPSET, 0, MAPSET.starts[0], CFG)
    period = 2 * np.pi / render.N_DASHES
    on, off = 0, 0
    for k in range(render.N_DASHES):
        # PIL arcs run clockwise in the image, i.e. at negative world angles
        for phase, expect_red in ((0.25, True), (0.75, False)):
            a = -(k + phase) * period
            xy = GOAL + CFG.goal_radius * np.array([np.cos(a), np.sin(a)])
            red = has_colour(frame, xy, render.TARGET, tol=60)
            on += red and expect_red
            off += (not red) and (not expect_red)
    assert on == render.N_DASHES and off == render.N_DASHES
    assert tuple(pixel(frame, GOAL)) == render.BACKGROUND  # the zone is not filled


def test_links_within_comm_range_only():
    near = np.array([[3.0, 5.0], [3.0 + 0.9 * CFG.comm_range, 5.0]])
    frame = render_frame(MAPSET, 0, near, CFG)
    assert has_colour(frame, near.mean(axis=0), render.LINK, tol=40)
    assert greenish(frame.astype(int)).sum() > 10
    far = np.array([[3.0, 5.0], [3.0 + 1.1 * CFG.comm_range, 5.0]])
    frame = render_frame(MAPSET, 0, far, CFG)
    assert not greenish(frame.astype(int)).any()
    off = render_frame(MAPSET, 0, near, CFG, links=False)
    assert not greenish(off.astype(int)).any()


def test_lidar_rays_and_hits():
    pos = np.array([[1.0, 5.0], [4.0, 4.0]])
    lidar = np.ones((2, CFG.n_beams))
    lidar[1, 0] = 0.5  # robot 1, beam 0 (+x): hit at 2 m
    lidar[1, CFG.n_beams // 4] = 0.25  # beam at +90 degrees: hit at 1 m
    frame = render_frame(MAPSET, 0, pos, CFG, lidar=lidar)
    plain = render_frame(MAPSET, 0, pos, CFG)
    ray_point = pos[1] + [1.0, 0.0]
    assert tuple(pixel(plain, ray_point)) == render.BACKGROUND
    assert has_colour(frame, ray_point, render.LIDAR_RAY, tol=40)
    assert has_colour(frame, pos[1] + [2.0, 0.0], render.LIDAR_HIT, tol=40)
    assert has_colour(frame, pos[1] + [0.0, 1.0], render.LIDAR_HIT, tol=40)
    # beyond the hit, no ray
    assert tuple(pixel(frame, pos[1] + [2.5, 0.0])) == render.BACKGROUND
    assert tuple(pixel(frame, pos[1] + [0.0, 1.5])) == render.BACKGROUND


def test_bad_input():
    with pytest.raises(ValueError, match="map_id"):
        render_frame(MAPSET, 1, MAPSET.starts[0], CFG)
    with pytest.raises(ValueError, match="pos"):
        render_frame(MAPSET, 0, np.zeros(2), CFG)
    with pytest.raises(ValueError, match="lidar"):
        render_frame(MAPSET, 0, MAPSET.starts[0], CFG, lidar=np.ones((2, 10)))
    with pytest.raises(ValueError, match="size"):
        render_frame(MAPSET, 0, MAPSET.starts[0], CFG, size=4)


def test_robot_colours_are_distinct_and_avoid_scene_colours():
    colours = robot_colours(12)
    assert len(set(colours)) == 12
    arr = np.array(colours)
    assert not greenish(arr).any()
    for c in arr[:10]:
        assert np.max(np.abs(c - np.array(render.TARGET))) > 60
        assert np.ptp(c) > 40  # not grey


def test_polygons_rebuilt_from_segments():
    segs = np.concatenate([SQUARE, np.roll(SQUARE, -1, axis=0)], axis=1)
    open_chain = np.array([[5.0, 5.0, 6.0, 5.0], [6.0, 5.0, 6.0, 6.0]])
    polys, loose = render._polygons(np.concatenate([segs, open_chain]))
    assert len(polys) == 1 and np.allclose(polys[0], SQUARE)
    assert len(loose) == 2


def test_save_gif(tmp_path):
    from PIL import Image

    frames = [render_frame(MAPSET, 0, MAPSET.starts[0] + [0.1 * k, 0], CFG, size=64)
              for k in range(3)]
    path = save_gif(frames, tmp_path / "a.gif", fps=5)
    with Image.open(path) as im:
        assert im.n_frames == 3 and im.size == (64, 64)
        assert im.info["duration"] == 200
    with pytest.raises(ValueError):
        save_gif([], tmp_path / "b.gif")
    with pytest.raises(ValueError):
        save_gif([frames[0], frames[0][:10]], tmp_path / "c.gif")


def test_save_gif_failing_midway_keeps_the_old_file(tmp_path, monkeypatch):
    from PIL import Image

    frames = [render_frame(MAPSET, 0, MAPSET.starts[0], CFG, size=32)] * 2
    path = save_gif(frames, tmp_path / "a.gif")
    before = path.read_bytes()

    def broken_save(self, fp, *args, **kwargs):
        Path(fp).write_bytes(b"GIF89a")  # a partial file, then the failure
        raise OSError("disk full")

    monkeypatch.setattr(Image.Image, "save", broken_save)
    with pytest.raises(OSError, match="disk full"):
        save_gif(frames, path)
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.gif"]


def test_human_viewer_headless_agg():
    import matplotlib as mpl
    previous = mpl.get_backend()
    mpl.use("Agg", force=True)
    try:
        viewer = HumanViewer()
        assert not viewer.interactive
        frame = render_frame(MAPSET, 0, MAPSET.starts[0], CFG, size=64)
        with pytest.warns(UserWarning, match=r"render_mode='human' shows nothing: matplotlib's backend "
                                             r"is '(?i:agg)', which opens no window") as record:
            viewer.show(frame)
            viewer.show(frame)
        assert len(record) == 1  # once per viewer
        assert viewer.figure is not None
        viewer.close()
        assert viewer.figure is None
        viewer.close()
    finally:
        mpl.use(previous, force=True)


def test_demo_writes_a_gif(tmp_path, capsys):
    from PIL import Image

    from connav_env import demo

    out = tmp_path / "demo.gif"
    summary = demo.main(["--n-robots", "2", "--seed", "0", "--split", "test",
                         "--max-steps", "5", "--out", str(out)])
    assert summary["outcome"] in {"success", "collision", "timeout"}
    assert 1 <= summary["steps"] <= 5 and isinstance(summary["connected"], bool)
    with Image.open(out) as im:
        assert im.n_frames == summary["steps"] + 1
    printed = capsys.readouterr().out
    assert summary["outcome"] in printed and "connectivity held" in printed


def test_human_render_mode_without_a_display_warns():
    import matplotlib as mpl

    import connav_env

    previous = mpl.get_backend()
    mpl.use("Agg", force=True)
    try:
        env = connav_env.parallel_env(n_robots=2, render_mode="human")
        with pytest.warns(UserWarning, match="render_mode='human' shows nothing"):
            env.reset(seed=0)
        env.close()
    finally:
        mpl.use(previous, force=True)


def test_demo_without_the_render_extra_prints_only_the_install_hint():
    code = ("import sys; sys.modules['PIL'] = None; from connav_env import demo; "
            "demo.main(['--n-robots', '2', '--max-steps', '2'])")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 1
    assert proc.stderr == ('python -m connav_env.demo: rendering needs the "render" extra: '
                           'pip install "connav_env[render]"\n')
    assert proc.stdout == ""
