"""Frames of a connav scene: arena, obstacles, target zone, robots, lidar and comm links.

`render_frame` draws one top-down RGB frame in the style of the paper's "Selected
simulation scenarios" figure: white background, walled arena, grey obstacles, the target
zone as a red dashed circle of radius R_g, robots as discs of radius R_r in distinct
colours, green lines between robots within R_c, and optionally the lidar rays. It draws
at twice the requested size and downsamples (box filter) for antialiasing. `HumanViewer`
shows frames in a matplotlib window (`render_mode="human"`), and `save_gif` writes an
animated GIF.

Pillow (and matplotlib for `HumanViewer`) is an optional dependency, the ``render``
extra: it is imported inside the functions, so ``import connav_env`` never needs it.
"""

from __future__ import annotations

import colorsys
import os
import warnings
from collections.abc import Iterable
from os import PathLike
from pathlib import Path

import numpy as np

from .config import EnvConfig
from .geometry import beam_directions
from .maps import MapSet

INSTALL_HINT = 'rendering needs the "render" extra: pip install "connav_env[render]"'
"""What a user without the ``render`` extra is told to install."""

SUPERSAMPLE = 2
"""Frames are drawn at this multiple of the requested size, then box-downsampled."""

N_WALLS = 4
"""The first segments of every map in a `MapSet` are the 4 arena walls (see `Map.segments`)."""

N_DASHES = 24
"""Dashes of the target-zone circle; each covers the first half of its 360/N_DASHES period."""

BACKGROUND = (255, 255, 255)
WALL = (40, 40, 40)
OBSTACLE = (150, 150, 150)
OBSTACLE_EDGE = (110, 110, 110)
TARGET = (220, 20, 20)
LINK = (0, 170, 0)
LIDAR_RAY = (255, 200, 120)
LIDAR_HIT = (230, 120, 0)
ROBOT_EDGE = (20, 20, 20)

_PALETTE = (
    (31, 119, 180),  # blue
    (255, 127, 14),  # orange
    (148, 103, 189),  # purple
    (23, 190, 207),  # cyan
    (227, 119, 194),  # pink
    (140, 86, 75),  # brown
    (188, 189, 34),  # olive
    (0, 0, 140),  # navy
    (240, 200, 0),  # gold
    (0, 128, 128),  # teal
)
"""Robot colours: distinct from one another and from grey, red (target) and green (links)."""


def robot_colours(n: int) -> list[tuple[int, int, int]]:
    """Distinct RGB colours for n robots.

    The first 10 come from a fixed palette that avoids the grey, red and green of the
    obstacles, target and links; beyond that, hues are spread by the golden ratio.

    Args:
        n: number of robots.

    Returns:
        n ``(r, g, b)`` tuples of ints in [0, 255].
    """
    out = list(_PALETTE[:n])
    for k in range(len(out), n):
        hue = (0.61803398875 * k) % 1.0
        r, g, b = colorsys.hsv_to_rgb(hue, 0.85, 0.8)
        out.append((int(255 * r), int(255 * g), int(255 * b)))
    return out


_MARGIN = 0.03
"""Margin around the arena, as a fraction of its side."""


def _pixels_per_metre(arena_size: float, size: int) -> float:
    return size / (arena_size * (1.0 + 2.0 * _MARGIN))


def world_to_pixel(xy: np.ndarray, arena_size: float, size: int) -> np.ndarray:
    """Map world coordinates in metres to pixel coordinates of a ``size x size`` frame.

    The view is the arena ``[0, L]^2`` plus a margin of 3 % of L on every side; y points
    up in the world and down in the image. Pixel ``(col, row)`` covers
    ``[col, col + 1) x [row, row + 1)``, so ``floor`` of the result indexes the frame as
    ``frame[row, col]``.

    Args:
        xy: ``[..., 2]`` world points ``(x, y)``.
        arena_size: side L of the arena in metres.
        size: frame side in pixels.

    Returns:
        ``[..., 2]`` float64 pixel coordinates ``(col, row)``.
    """
    xy = np.asarray(xy, dtype=np.float64)
    pad = _MARGIN * arena_size
    scale = _pixels_per_metre(arena_size, size)
    col = (xy[..., 0] + pad) * scale
    row = (arena_size + pad - xy[..., 1]) * scale
    return np.stack([col, row], axis=-1)


def _polygons(segments: np.ndarray) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Rebuild closed polygons from the chained edge segments of a map.

    `Map.segments` lists each polygon's edges in order, the last one ending at the first
    vertex; a chain that does not close is returned as loose segments instead.

    Args:
        segments: ``[S, 4]`` polygon-edge segments (walls excluded).

    Returns:
        ``(polygons, loose)``: ``[K, 2]`` vertex arrays and ``[4]`` segment rows.
    """
    polygons, loose, chain = [], [], []
    for seg in segments:
        if chain and not np.allclose(chain[-1][2:], seg[:2]):
            loose.extend(chain)
            chain = []
        chain.append(seg)
        if np.allclose(seg[2:], chain[0][:2]):
            if len(chain) >= 3:
                polygons.append(np.array([c[:2] for c in chain]))
            else:
                loose.extend(chain)
            chain = []
    loose.extend(chain)
    return polygons, loose


def _check_inputs(
    mapset: MapSet, map_id: int, pos: np.ndarray, cfg: EnvConfig, lidar: np.ndarray | None,
    size: int,
) -> tuple[np.ndarray, np.ndarray | None]:
    """Validate `render_frame`'s arguments; return pos and lidar as float64 arrays."""
    if not 0 <= int(map_id) < len(mapset):
        raise ValueError(f"map_id must be in [0, {len(mapset)}), got {map_id}")
    if isinstance(size, bool) or not isinstance(size, (int, np.integer)) or size < 16:
        raise ValueError(f"size must be an int >= 16, got {size!r}")
    pos = np.asarray(pos, dtype=np.float64)
    if pos.ndim != 2 or pos.shape[1] != 2:
        raise ValueError(f"pos must have shape [N, 2], got {pos.shape}")
    if not np.all(np.isfinite(pos)):
        raise ValueError("pos must be finite")
    if lidar is not None:
        lidar = np.asarray(lidar, dtype=np.float64)
        if lidar.shape != (pos.shape[0], cfg.n_beams):
            raise ValueError(
                f"lidar must have shape [N, n_beams] = {(pos.shape[0], cfg.n_beams)}, "
                f"got {lidar.shape}"
            )
    return pos, lidar


def render_frame(
    mapset: MapSet,
    map_id: int,
    pos: np.ndarray,
    cfg: EnvConfig,
    lidar: np.ndarray | None = None,
    size: int = 512,
    links: bool = True,
) -> np.ndarray:
    """Draw one top-down frame of a scene.

    Layers, bottom to top: white background, target zone (red dashed circle of radius
    ``cfg.goal_radius`` around the map's goal), obstacles (grey polygons and circles),
    arena walls, lidar rays (light orange, with a darker dot where a beam hit something),
    communication links (green, between robots at distance <= ``cfg.comm_range``), robots
    (discs of radius ``cfg.robot_radius``, colours from `robot_colours`).

    Args:
        mapset: the maps; the first `N_WALLS` segments of each are the arena walls.
        map_id: which map of `mapset`.
        pos: ``[N, 2]`` robot positions in metres.
        cfg: the environment config (radii, ranges, beams).
        lidar: optional ``[N, n_beams]`` normalised hit distances in [0, 1]; beam k of
            robot i runs from ``pos[i]`` at world angle ``2 pi k / n_beams`` for
            ``lidar[i, k] * cfg.lidar_range`` metres.
        size: side of the square frame in pixels.
        links: draw the communication links.

    Returns:
        ``[size, size, 3]`` uint8 RGB frame.

    Raises:
        ImportError: pillow is not installed.
        ValueError: bad shapes, a non-finite position or an out-of-range map id.
    """
    try:
        from PIL import Image, ImageDraw
    except ImportError as err:  # pragma: no cover - exercised only without pillow
        raise ImportError(INSTALL_HINT) from err
    pos, lidar = _check_inputs(mapset, map_id, pos, cfg, lidar, size)
    m = int(map_id)
    arena = float(mapset.arena_size)
    hi = SUPERSAMPLE * int(size)
    px_per_m = _pixels_per_metre(arena, hi)
    line = max(1, round(size / 256)) * SUPERSAMPLE

    def to_px(xy: np.ndarray) -> list[tuple[float, float]]:
        return [tuple(p) for p in world_to_pixel(np.reshape(xy, (-1, 2)), arena, hi)]

    def disc_box(centre: np.ndarray, radius: float) -> list[float]:
        (cx, cy), r = to_px(centre)[0], radius * px_per_m
        return [cx - r, cy - r, cx + r, cy + r]

    img = Image.new("RGB", (hi, hi), BACKGROUND)
    draw = ImageDraw.Draw(img)

    period = 360.0 / N_DASHES
    box = disc_box(mapset.goals[m], cfg.goal_radius)
    for k in range(N_DASHES):
        # PIL angles run clockwise from +x in image space, i.e. clockwise in the world.
        draw.arc(box, start=k * period, end=(k + 0.5) * period, fill=TARGET, width=line)

    segs = mapset.segments[m, : int(mapset.n_segments[m])]
    polygons, loose = _polygons(segs[N_WALLS:])
    for poly in polygons:
        draw.polygon(to_px(poly), fill=OBSTACLE, outline=OBSTACLE_EDGE, width=SUPERSAMPLE)
    for seg in loose:
        draw.line(to_px(seg), fill=OBSTACLE, width=2 * line)
    for cx, cy, r in mapset.circles[m, : int(mapset.n_circles[m])]:
        draw.ellipse(disc_box(np.array([cx, cy]), r), fill=OBSTACLE, outline=OBSTACLE_EDGE,
                     width=SUPERSAMPLE)
    for seg in segs[:N_WALLS]:
        draw.line(to_px(seg), fill=WALL, width=2 * line)

    if lidar is not None:
        dirs = beam_directions(cfg.n_beams)
        ends = pos[:, None, :] + np.clip(lidar, 0.0, 1.0)[..., None] * cfg.lidar_range * dirs
        hit_r = 1.5 * line / px_per_m
        for i in range(pos.shape[0]):
            for k in range(cfg.n_beams):
                draw.line(to_px(np.stack([pos[i], ends[i, k]])), fill=LIDAR_RAY,
                          width=SUPERSAMPLE)
            for k in np.flatnonzero(lidar[i] < 1.0):
                draw.ellipse(disc_box(ends[i, k], hit_r), fill=LIDAR_HIT)

    if links and pos.shape[0] > 1:
        dist = np.linalg.norm(pos[:, None, :] - pos[None, :, :], axis=-1)
        for i, j in zip(*np.nonzero(np.triu(dist <= cfg.comm_range, k=1))):
            draw.line(to_px(np.stack([pos[i], pos[j]])), fill=LINK, width=line)

    for p, colour in zip(pos, robot_colours(pos.shape[0])):
        draw.ellipse(disc_box(p, cfg.robot_radius), fill=colour, outline=ROBOT_EDGE,
                     width=SUPERSAMPLE)

    img = img.resize((int(size), int(size)), Image.Resampling.BOX)
    return np.asarray(img, dtype=np.uint8).copy()


def _non_interactive(backend: str) -> bool:
    """Whether a matplotlib backend draws no window (Agg, pdf, svg, ...)."""
    name = backend.lower()
    try:
        from matplotlib.backends import BackendFilter, backend_registry

        return name in backend_registry.list_builtin(BackendFilter.NON_INTERACTIVE)
    except ImportError:  # matplotlib < 3.9
        return name in {"agg", "cairo", "pdf", "pgf", "ps", "svg", "template"}


class HumanViewer:
    """A matplotlib window that shows frames for ``render_mode="human"``.

    The window opens on the first `show`. With a non-interactive backend (Agg, as
    matplotlib picks on a machine without a display, or ``MPLBACKEND=Agg``) nothing is
    shown and nothing is raised: the first `show` warns (a `UserWarning` saying that no
    window can open and what to do instead), the frame is drawn into the figure's Agg
    canvas, which `figure` exposes (e.g. for ``figure.savefig``), and `show` does not sleep.

    Args:
        title: window title.
        fps: frames per second; `show` pauses ``1 / fps`` seconds in a window.
    """

    def __init__(self, title: str = "connav", fps: float = 10.0):
        if not fps > 0:
            raise ValueError(f"fps must be > 0, got {fps}")
        self.title = title
        self.fps = float(fps)
        self.figure = None
        self._image = None
        self._plt = None
        self._warned = False

    @property
    def interactive(self) -> bool:
        """Whether frames go to a window (False under a non-interactive backend)."""
        try:
            import matplotlib
        except ImportError as err:  # pragma: no cover - exercised only without matplotlib
            raise ImportError(INSTALL_HINT) from err
        return not _non_interactive(matplotlib.get_backend())

    def show(self, frame: np.ndarray) -> None:
        """Display one ``[H, W, 3]`` uint8 frame (re-opening the window if it was closed)."""
        try:
            import matplotlib.pyplot as plt
        except ImportError as err:  # pragma: no cover - exercised only without matplotlib
            raise ImportError(INSTALL_HINT) from err
        self._plt = plt
        frame = np.asarray(frame)
        if self.figure is None or not plt.fignum_exists(self.figure.number):
            self.figure = plt.figure(self.title)
            ax = self.figure.add_axes((0.0, 0.0, 1.0, 1.0))
            ax.set_axis_off()
            self._image = ax.imshow(frame)
        else:
            self._image.set_data(frame)
        if self.interactive:
            plt.pause(1.0 / self.fps)
        else:
            if not self._warned:
                self._warned = True
                warnings.warn(
                    f"connav_env: render_mode='human' shows nothing: matplotlib's backend is "
                    f"{plt.get_backend()!r}, which opens no window (no display?); use "
                    "render_mode='rgb_array' and save the frames (connav_env.render.save_gif), or "
                    "run with a display and an interactive backend (e.g. MPLBACKEND=TkAgg)",
                    UserWarning, stacklevel=4)
            self.figure.canvas.draw()

    def close(self) -> None:
        """Close the window, if one is open."""
        if self.figure is not None and self._plt is not None:
            self._plt.close(self.figure)
        self.figure = None
        self._image = None


def save_gif(frames: Iterable[np.ndarray], path: str | PathLike, fps: float = 10.0) -> Path:
    """Write frames as an animated, looping GIF.

    Args:
        frames: ``[H, W, 3]`` uint8 RGB frames, all the same shape.
        path: output file.
        fps: frames per second.

    Returns:
        The path written.

    Raises:
        ImportError: pillow is not installed.
        ValueError: no frames, frames of different shapes, or fps <= 0.
    """
    try:
        from PIL import Image
    except ImportError as err:  # pragma: no cover - exercised only without pillow
        raise ImportError(INSTALL_HINT) from err
    if not fps > 0:
        raise ValueError(f"fps must be > 0, got {fps}")
    arrays = [np.asarray(f, dtype=np.uint8) for f in frames]
    if not arrays:
        raise ValueError("frames is empty")
    shape = arrays[0].shape
    if len(shape) != 3 or shape[2] != 3 or any(a.shape != shape for a in arrays):
        shapes = sorted({a.shape for a in arrays})
        raise ValueError(f"frames must all have one shape [H, W, 3], got {shapes}")
    images = [Image.fromarray(a) for a in arrays]
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")  # written whole, then renamed: no half GIF at `path`
    try:
        images[0].save(tmp, format="GIF", save_all=True, append_images=images[1:],
                       duration=max(1, round(1000.0 / fps)), loop=0)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path
