"""Every physical constant and reward weight of the connav task, in one frozen dataclass.

This module is the single source of the numbers of the paper (section III-A) and of the
choices the paper leaves open (arena size, goal radius, lidar range, episode length,
obstacle counts). Nothing else in the package hard-codes them.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

OBS_PARTS: tuple[str, ...] = ("lidar", "velocity", "goal", "teammates")
"""Order of the observation parts of one robot: o_l, o_v, o_g, o_p (paper, section III-A)."""


@dataclass(frozen=True)
class EnvConfig:
    """Physical constants, reward weights and map-generation ranges.

    Attributes:
        n_robots: team size N (1 for the single-robot expert).
        robot_radius: disc radius R_r in metres (paper: 0.18).
        max_speed: v_max in m/s; actions are rescaled to norm <= v_max (paper: 0.7).
        dt: control period in seconds (paper: 10 Hz).
        comm_range: R_c in metres; robots i, j are linked when ||p_i - p_j|| <= R_c (paper: 1.2).
        n_beams: lidar beams over 360 degrees, beam k at angle 2 pi k / n_beams (paper: 90).
        lidar_range: lidar maximum range in metres (not in the paper: 4.0).
        goal_radius: target-zone radius R_g in metres (not in the paper: 1.0; see the
            README's "Choices where the paper is silent"). A team of N needs
            N R_r^2 < R_g^2 (`connav_env.maps.check_team_fits`).
        r_goal: reward to every robot when the whole team is in the zone (paper: 100).
        r_collision: reward of a robot that collides (paper: -100).
        w_goal: weight of the progress reward w_g (paper: 10).
        max_cycles: steps before truncation (not in the paper: 300, i.e. 30 s).
        arena_size: side of the square walled arena in metres (not in the paper: 8.0).
        min_obstacles: fewest obstacles in a generated map.
        max_obstacles: most obstacles in a generated map.
        min_obstacle_size: smallest obstacle size (circle diameter / polygon extent) in metres.
        max_obstacle_size: largest obstacle size in metres.
        min_start_goal: smallest distance between the start formation's centre and the goal.
        max_start_goal: largest distance between the start formation's centre and the goal.
    """

    n_robots: int = 4
    robot_radius: float = 0.18
    max_speed: float = 0.7
    dt: float = 0.1
    comm_range: float = 1.2
    n_beams: int = 90
    lidar_range: float = 4.0
    goal_radius: float = 1.0
    r_goal: float = 100.0
    r_collision: float = -100.0
    w_goal: float = 10.0
    max_cycles: int = 300
    arena_size: float = 8.0
    min_obstacles: int = 4
    max_obstacles: int = 10
    min_obstacle_size: float = 0.3
    max_obstacle_size: float = 1.2
    min_start_goal: float = 4.0
    max_start_goal: float = 6.0

    def __post_init__(self) -> None:
        # numpy scalars (np.int64(3), np.float32(0.2)) are accepted wherever a Python int or
        # float is, and stored as the Python type so that configs compare and hash alike.
        ints = ("n_robots", "n_beams", "max_cycles", "min_obstacles", "max_obstacles")
        for name in ints:
            value = getattr(self, name)
            if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
                raise ValueError(f"{name} must be an int, got {value!r}")
            object.__setattr__(self, name, int(value))
        for field in dataclasses.fields(self):
            value = getattr(self, field.name)
            if field.name not in ints:
                if isinstance(value, (bool, np.bool_)) or not isinstance(
                        value, (int, float, np.integer, np.floating)):
                    raise ValueError(f"{field.name} must be a number, got {value!r}")
                if not math.isfinite(value):
                    raise ValueError(f"{field.name} must be finite, got {value!r}")
                if isinstance(value, (np.integer, np.floating)):
                    object.__setattr__(self, field.name, value.item())
        if self.n_robots < 1:
            raise ValueError(f"n_robots must be >= 1, got {self.n_robots}")
        if self.n_beams < 1:
            raise ValueError(f"n_beams must be >= 1, got {self.n_beams}")
        if self.max_cycles < 1:
            raise ValueError(f"max_cycles must be >= 1, got {self.max_cycles}")
        positive = ("robot_radius", "max_speed", "dt", "comm_range", "lidar_range",
                    "goal_radius", "arena_size", "min_obstacle_size", "w_goal")
        for name in positive:
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if self.goal_radius <= self.robot_radius:
            raise ValueError(
                f"goal_radius must exceed robot_radius ({self.robot_radius}), got {self.goal_radius}"
            )
        if not 0 <= self.min_obstacles <= self.max_obstacles:
            raise ValueError(
                f"min_obstacles/max_obstacles must satisfy 0 <= min <= max, "
                f"got {self.min_obstacles}, {self.max_obstacles}"
            )
        if self.max_obstacle_size < self.min_obstacle_size:
            raise ValueError(
                f"max_obstacle_size must be >= min_obstacle_size, got {self.max_obstacle_size}"
            )
        if not 0 <= self.min_start_goal <= self.max_start_goal:
            raise ValueError(
                f"min_start_goal/max_start_goal must satisfy 0 <= min <= max, "
                f"got {self.min_start_goal}, {self.max_start_goal}"
            )

    @property
    def obs_dim(self) -> int:
        """Length D of one robot's observation vector."""
        return self.n_beams + 2 + 2 + 2 * (self.n_robots - 1)

    @property
    def goal_tolerance(self) -> float:
        """A robot is inside the zone when its distance to the goal is < R_g - R_r."""
        return self.goal_radius - self.robot_radius


def obs_layout(n_robots: int, n_beams: int = 90) -> dict[str, slice]:
    """Slices of one robot's observation vector, in the order of `OBS_PARTS`.

    Args:
        n_robots: team size N.
        n_beams: lidar beams.

    Returns:
        ``{"lidar": slice(0, n_beams), "velocity": ..., "goal": ..., "teammates": ...}``;
        "teammates" is empty when N = 1.
    """
    sizes = {"lidar": n_beams, "velocity": 2, "goal": 2, "teammates": 2 * (n_robots - 1)}
    out, start = {}, 0
    for part in OBS_PARTS:
        out[part] = slice(start, start + sizes[part])
        start += sizes[part]
    return out


def make_config(**kwargs) -> EnvConfig:
    """Build an `EnvConfig` from keyword arguments, naming any unknown one in the error.

    Raises:
        ValueError: an unknown keyword or an out-of-range value.
    """
    known = {f.name for f in dataclasses.fields(EnvConfig)}
    unknown = sorted(set(kwargs) - known)
    if unknown:
        raise ValueError(f"unknown argument(s) {unknown}; known: {sorted(known)}")
    return EnvConfig(**kwargs)
