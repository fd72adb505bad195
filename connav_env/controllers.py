"""Scripted controllers that act from the observation alone (NumPy only).

Two controllers, both stateless and decentralised: each robot acts on its own observation
``[o_l, o_v, o_g, o_p]`` (see `connav_env.config.obs_layout`), the same one a policy gets.

`go_to_goal`
------------

The ``scripted`` baseline of the evaluation; it drives the demo. Each robot:

1. **Heads for the goal.** It moves along o_g if the straight corridor of half-width
   ``R_r + margin`` towards the goal (up to ``lookahead`` metres) holds no lidar hit;
   otherwise along the free beam direction closest to o_g (a "follow-the-gap" step, so
   that a wall ahead turns the robot instead of stopping it). Hits on a teammate's disc
   (known from o_p) and hits beyond the goal do not block a corridor. The speed is
   v_max, falling linearly inside ``slow_radius`` of the goal.
2. **Is pushed away from close hits.** Every beam whose gap to the robot's surface is
   below ``repulse_gap`` pushes along the opposite of its direction, weighted by
   ``1 - gap / repulse_gap``; the push has the direction of the weighted sum and the
   size ``repulsion * v_max * (largest weight)``, so it does not depend on beam count.
   Inside the target zone the gap kept from teammates shrinks linearly to 0 at the goal,
   so that the team can pack into the zone.
3. **Is pulled, weakly, towards far teammates.** Each teammate beyond
   ``cohesion_start * R_c`` pulls along o_p in proportion to the excess distance
   (1 at R_c); the sum is capped at ``cohesion * v_max``, so the team tends to stay
   connected without the pack holding back its front.
4. **Brakes.** After rescaling the sum to norm <= v_max, the velocity is limited so that
   along no beam it closes more than ``brake`` of the gap (less ``margin``) in one
   control period: the excess along the worst beams is removed (the robot slides along
   the obstacle), then the whole velocity is scaled down if needed. Two robots closing
   in on each other thus never close more than ``2 * brake`` of their gap in a step.

It ignores o_v. It does not plan: it can get stuck in dead ends and does not guarantee
connectivity. Its scores on the test maps: ``results/eval/reference/scripted_n{3,4,5}.json``
(``make results``) and docs/DECISIONS.md, "Notes moved from the code".

`lambda2_controller`
--------------------

The ``lambda2`` reference: the classical decentralised answer to global connectivity
maintenance, gradient ascent on the algebraic connectivity of a weighted communication
graph, in the form of Sabattini, Chopra and Secchi, "Decentralized connectivity
maintenance for cooperative control of mobile robotic systems", IJRR 32(12), 2013 (the
work the reproduced paper cites; the same group's IEEE T-RO 2013 paper (Sabattini, Secchi,
Chopra et al.) builds on the same weights and gain). Each robot i takes steps 1, 2 and 4
of `go_to_goal` (goal heading, lidar repulsion, brake) and replaces the cohesion of step 3
by the connectivity term
``u_i = gain * csch^2(lambda2 - epsilon) * d lambda2 / d p_i``. The equations, one
function each (C1-C5 are this module's labels; each equation is written out in full so
that it can be checked against the paper without relying on its numbering):

* (C1) `edge_weight`: ``a_ij = exp(-d^2 / (2 sigma^2)) * s(d)``, the paper's Gaussian
  weight of a link of length d; instead of the paper's hard cut at R_c (which leaves a
  jump of ``exp(-R_c^2 / (2 sigma^2))``) the smooth taper ``s`` (1 up to
  ``taper_start * R_c``, a half cosine down to exactly 0 at R_c, 0 beyond) makes a_ij
  continuously differentiable in the positions, zero exactly when the link is lost.
* (C2) `weighted_laplacian`: ``L = diag(A 1) - A``.
* (C3) `weighted_lambda2`: lambda2 and the unit Fiedler vector v of L (``L v = lambda2 v``,
  ``|v| = 1``). The weighted graph has the links of the R_c graph (d < R_c), so
  ``lambda2 > 0`` exactly when the team is connected.
* (C4) `lambda2_gradient`: for a simple lambda2,
  ``d lambda2 / d p_i = sum_j (d a_ij / d p_i) (v_i - v_j)^2`` with
  ``d a_ij / d p_i = a'(d_ij) (p_i - p_j) / d_ij`` (for the bare Gaussian, the paper's
  ``-a_ij (p_i - p_j) / sigma^2``).
* (C5) `connectivity_gain`: the potential ``V(lambda2) = coth(lambda2 - epsilon)`` of
  the paper, whose descent ``-dV / d p_i = csch^2(lambda2 - epsilon) d lambda2 / d p_i``
  grows without bound as lambda2 falls to the threshold epsilon; capped at
  ``max_boost`` (and used at the cap for lambda2 <= epsilon).

The paper estimates lambda2 and v by decentralised power iteration and consensus. Here
every robot observes all teammates' relative positions (o_p), so it builds the team's
weighted Laplacian itself, in its own frame (itself first, then o_p in order), and
computes lambda2 and v exactly; every robot gets the same lambda2 (the positions differ
by a translation and a relabelling). When lambda2 is a repeated eigenvalue (symmetric
formations) the gradient is not unique and each robot uses the eigenvector numpy picks.
Once the graph is split the gradient is 0 (no link spans the cut), so the controller
maintains connectivity and does not restore it. Its gains (``gain = 0.1``,
``epsilon = 0.4``) were chosen on the validation maps
(``experiments/diagnostics/lambda2_gains.py``), never on the test maps. Its scores on the
test maps: ``results/eval/reference/lambda2_n{3,4,5}.json`` and docs/DECISIONS.md, "Notes
moved from the code".
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import numpy as np

from .config import EnvConfig, obs_layout
from .graph import LAMBDA2_ZERO

_CHUNK = 256
"""Robots per block in the corridor test (bounds its ``[chunk, n_beams, n_beams]`` temporaries)."""

__all__ = [
    "connectivity_gain",
    "edge_weight",
    "go_to_goal",
    "lambda2_controller",
    "lambda2_gradient",
    "team_positions",
    "weighted_lambda2",
    "weighted_laplacian",
]


def _unit(v: np.ndarray, eps: float = 1e-9) -> tuple[np.ndarray, np.ndarray]:
    """Unit vectors and norms of ``[..., 2]`` vectors (zero vectors stay zero)."""
    norm = np.linalg.norm(v, axis=-1)
    return v / np.maximum(norm, eps)[..., None], norm


def _blocking_range(cos_d: np.ndarray, sin_d: np.ndarray, length: float,
                    half_width: float) -> np.ndarray:
    """How close a hit must be to block a straight corridor from the robot.

    A hit at distance r whose beam makes angle delta with the corridor lies inside the
    corridor (half-width w, length `length` + w) when ``0 < r cos(delta) < length + w``
    and ``r |sin(delta)| < w``, i.e. when ``r < min(w / |sin|, (length + w) / cos)``
    with ``cos > 0``.

    Args:
        cos_d: ``[..., K, B]`` cosines of the angles between K corridors and B beams.
        sin_d: ``[..., K, B]`` sines of the same angles.
        length: corridor length in metres.
        half_width: corridor half-width in metres.

    Returns:
        ``[..., K, B]`` distances: beam j blocks corridor k iff its hit is closer.
    """
    sin_d = np.abs(sin_d)
    with np.errstate(divide="ignore"):
        across = np.where(sin_d > 1e-12, half_width / sin_d, np.inf)
        along = np.where(cos_d > 1e-12, (length + half_width) / cos_d, 0.0)
    return np.minimum(across, along)


@functools.lru_cache(maxsize=16)
def _beams(n_beams: int) -> tuple[np.ndarray, np.ndarray]:
    """``[B]`` beam angles and ``[B, 2]`` unit directions (read-only, computed once per B)."""
    angles = 2.0 * np.pi * np.arange(n_beams) / n_beams
    beam_dirs = np.stack([np.cos(angles), np.sin(angles)], axis=-1)
    angles.setflags(write=False)
    beam_dirs.setflags(write=False)
    return angles, beam_dirs


@functools.lru_cache(maxsize=64)
def _beam_reach(n_beams: int, lookahead: float, half_width: float) -> np.ndarray:
    """``[K, B]`` float32 `_blocking_range` of the corridor along beam k for a hit on beam j (read-only)."""
    angles, _ = _beams(n_beams)
    delta = angles[None, :] - angles[:, None]  # [corridor k, beam j]
    reach = _blocking_range(np.cos(delta), np.sin(delta), lookahead, half_width).astype(np.float32)
    reach.setflags(write=False)
    return reach


class _Sensed(NamedTuple):
    """One batch of observations, unpacked (M robots, B beams, N robots per team).

    Attributes:
        beam_dirs: ``[B, 2]`` unit beam directions.
        angles: ``[B]`` beam angles in radians.
        lidar: ``[M, B]`` normalised lidar, clipped to [0, 1].
        dist: ``[M, B]`` hit distances in metres.
        mates: ``[M, N-1, 2]`` teammates' relative positions in metres.
        u_goal: ``[M, 2]`` unit vector towards the goal.
        d_goal: ``[M]`` distance to the goal in metres.
        obstacle: ``[M, B]`` beams that hit something other than a teammate's disc.
    """

    beam_dirs: np.ndarray
    angles: np.ndarray
    lidar: np.ndarray
    dist: np.ndarray
    mates: np.ndarray
    u_goal: np.ndarray
    d_goal: np.ndarray
    obstacle: np.ndarray


def _check_obs(obs, cfg: EnvConfig, team_axis: bool) -> np.ndarray:
    """float64 observations, checked: ``[..., N, D]`` (`team_axis`) or ``[..., D]``.

    Raises:
        ValueError: naming ``obs``, for a wrong shape or a NaN / inf entry.
    """
    obs = np.asarray(obs, dtype=np.float64)
    n, d = cfg.n_robots, cfg.obs_dim
    if team_axis and (obs.ndim < 2 or obs.shape[-2:] != (n, d)):
        raise ValueError(f"obs must have shape [..., N, D] = [..., {n}, {d}], got {obs.shape}")
    if not team_axis and (obs.ndim < 1 or obs.shape[-1] != d):
        raise ValueError(f"obs must have shape [..., D] with D = {d} (N = {n}), got {obs.shape}")
    if not np.all(np.isfinite(obs)):
        raise ValueError("obs must be finite")
    return obs


def _sense(flat: np.ndarray, cfg: EnvConfig) -> _Sensed:
    """Unpack ``[M, D]`` observations into what the steps below use."""
    n = cfg.n_robots
    layout = obs_layout(n, cfg.n_beams)
    m = flat.shape[0]
    r_r = cfg.robot_radius
    angles, beam_dirs = _beams(cfg.n_beams)
    lidar = np.minimum(np.maximum(flat[:, layout["lidar"]], 0.0), 1.0)
    dist = lidar * cfg.lidar_range  # [M, B]
    hits = dist[..., None] * beam_dirs  # [M, B, 2]
    mates = flat[:, layout["teammates"]].reshape(m, n - 1, 2)  # [M, N-1, 2]
    u_goal, d_goal = _unit(flat[:, layout["goal"]])
    # hits on a teammate's disc are not obstacles
    obstacle = lidar < 1.0
    if n > 1:
        dx = hits[:, :, None, 0] - mates[:, None, :, 0]  # [M, B, N-1]
        dy = hits[:, :, None, 1] - mates[:, None, :, 1]
        obstacle &= ~(dx * dx + dy * dy < (r_r + 0.02) ** 2).any(axis=-1)
    return _Sensed(beam_dirs, angles, lidar, dist, mates, u_goal, d_goal, obstacle)


def _goal_heading(s: _Sensed, cfg: EnvConfig, lookahead: float, margin: float,
                  slow_radius: float) -> np.ndarray:
    """Step 1 of `go_to_goal`: ``[M, 2]`` velocity towards the goal or the best free beam."""
    m, n_beams = s.lidar.shape
    half_width = cfg.robot_radius + margin
    # hits beyond the goal do not block
    blocking = s.obstacle & (s.dist < s.d_goal[:, None] + half_width)
    dist_blocking = np.where(blocking, s.dist, np.inf).astype(np.float32)
    cos_g = s.u_goal @ s.beam_dirs.T  # [M, B]
    sin_g = s.u_goal[:, :1] * s.beam_dirs[:, 1] - s.u_goal[:, 1:] * s.beam_dirs[:, 0]
    goal_free = ~(dist_blocking < _blocking_range(cos_g, sin_g, lookahead, half_width)).any(axis=-1)
    reach = _beam_reach(n_beams, float(lookahead), float(half_width))
    beam_free = np.empty((m, n_beams), dtype=bool)
    for lo in range(0, m, _CHUNK):
        rows = slice(lo, lo + _CHUNK)
        beam_free[rows] = ~(dist_blocking[rows, None, :] < reach).any(axis=-1)
    score = np.where(beam_free, s.u_goal @ s.beam_dirs.T, -np.inf)
    best = score.argmax(axis=-1)
    heading = np.where((goal_free | ~beam_free.any(axis=-1))[:, None], s.u_goal,
                       s.beam_dirs[best])
    speed = cfg.max_speed * np.minimum(1.0, s.d_goal / slow_radius)
    return heading * speed[:, None]


def _repulsion(s: _Sensed, cfg: EnvConfig, repulse_gap: float, repulsion: float) -> np.ndarray:
    """Step 2 of `go_to_goal`: ``[M, 2]`` push away from close hits (teammates closer in the zone)."""
    near_goal = np.minimum(np.maximum(s.d_goal / cfg.goal_radius, 0.0), 1.0)[:, None]
    keep_away = repulse_gap * np.where(s.obstacle, 1.0, near_goal)  # [M, B]
    gap = s.dist - cfg.robot_radius
    with np.errstate(divide="ignore", invalid="ignore"):
        weight = np.where((s.lidar < 1.0) & (gap < keep_away),
                          np.minimum(np.maximum(1.0 - gap / keep_away, 0.0), 1.0), 0.0)
    push, _ = _unit(-np.einsum("mb,bd->md", weight, s.beam_dirs))
    return repulsion * cfg.max_speed * weight.max(axis=-1, initial=0.0)[:, None] * push


def _cohesion(s: _Sensed, cfg: EnvConfig, cohesion: float, cohesion_start: float) -> np.ndarray:
    """Step 3 of `go_to_goal`: ``[M, 2]`` capped pull towards teammates beyond ``cohesion_start * R_c``."""
    u_mate, d_mate = _unit(s.mates)
    start = cohesion_start * cfg.comm_range
    pull = np.clip(d_mate - start, 0.0, None) / ((1.0 - cohesion_start) * cfg.comm_range)
    coh = np.einsum("mj,mjd->md", pull, u_mate)
    coh_dir, coh_norm = _unit(coh)
    return cohesion * cfg.max_speed * np.minimum(coh_norm, 1.0)[:, None] * coh_dir


def _limit_and_brake(vel: np.ndarray, s: _Sensed, cfg: EnvConfig, brake: float,
                     margin: float) -> np.ndarray:
    """Step 4 of `go_to_goal`: norm <= v_max, then close at most `brake` of any beam's gap a step.

    Removing the excess along the worst beam slides the robot along the obstacle and never
    raises the norm; the final scaling enforces what the slides left over.
    """
    v_max = cfg.max_speed
    norm = np.linalg.norm(vel, axis=-1, keepdims=True)
    vel *= np.minimum(1.0, v_max / np.maximum(norm, 1e-12))
    allowed = np.where(s.lidar < 1.0,
                       brake * np.maximum(s.dist - cfg.robot_radius - margin, 0.0) / cfg.dt, np.inf)
    rows = np.arange(vel.shape[0])
    for _ in range(3):
        excess = vel @ s.beam_dirs.T - allowed
        worst = excess.argmax(axis=-1)
        vel -= np.maximum(excess[rows, worst], 0.0)[:, None] * s.beam_dirs[worst]
    closing = vel @ s.beam_dirs.T
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(closing > 1e-12, allowed / closing, np.inf)
    vel *= np.minimum(1.0, ratio.min(axis=-1))[:, None]
    return vel


def _steer(obs: np.ndarray, cfg: EnvConfig, team_term, lookahead: float, margin: float,
           slow_radius: float, repulse_gap: float, repulsion: float, brake: float) -> np.ndarray:
    """Steps 1, 2, the team term and 4: ``[..., D]`` checked observations -> ``[..., 2]`` velocities.

    Args:
        obs: ``[..., D]`` float64 observations (checked by `_check_obs`).
        cfg: the environment config.
        team_term: `_Sensed` -> ``[M, 2]`` velocity added before the speed limit (the
            teammates' term), or None.
        lookahead: as `go_to_goal`.
        margin: as `go_to_goal`.
        slow_radius: as `go_to_goal`.
        repulse_gap: as `go_to_goal`.
        repulsion: as `go_to_goal`.
        brake: as `go_to_goal`.

    Returns:
        ``[..., 2]`` float64 velocities in m/s, norm <= v_max.
    """
    s = _sense(obs.reshape(-1, cfg.obs_dim), cfg)
    vel = _goal_heading(s, cfg, lookahead, margin, slow_radius)
    vel += _repulsion(s, cfg, repulse_gap, repulsion)
    if team_term is not None:
        vel += team_term(s)
    vel = _limit_and_brake(vel, s, cfg, brake, margin)
    return vel.reshape(obs.shape[:-1] + (2,))


def go_to_goal(
    obs: np.ndarray,
    cfg: EnvConfig,
    *,
    lookahead: float = 1.5,
    margin: float = 0.05,
    slow_radius: float = 0.4,
    repulse_gap: float = 0.25,
    repulsion: float = 1.0,
    cohesion: float = 0.5,
    cohesion_start: float = 0.7,
    brake: float = 0.4,
) -> np.ndarray:
    """Scripted go-to-goal velocities from observations (see the module docstring).

    Args:
        obs: ``[..., N, D]`` observations, D = ``cfg.obs_dim``, laid out as
            `connav_env.config.obs_layout` says (N = ``cfg.n_robots``).
        cfg: the environment config (radii, ranges, v_max, beams).
        lookahead: length in metres of the corridor checked towards the goal.
        margin: extra clearance in metres beyond R_r on each side of the corridor.
        slow_radius: distance to the goal in metres below which the speed drops linearly.
        repulse_gap: gap in metres between the robot's surface and a hit below which
            the hit pushes the robot away.
        repulsion: size of the push, as a fraction of v_max, at zero gap.
        cohesion: cap of the teammates' summed pull, as a fraction of v_max (one
            teammate at distance R_c pulls with this size).
        cohesion_start: the pull starts at this fraction of R_c.
        brake: the largest fraction of a beam's gap (less `margin`) that the robot may
            close in one control period.

    Returns:
        ``[..., N, 2]`` float64 velocities ``(vx, vy)`` in m/s with norm <= v_max.

    Raises:
        ValueError: obs does not have shape ``[..., N, D]`` for this config, or holds
            NaN or inf.
    """
    obs = _check_obs(obs, cfg, team_axis=True)
    team = None if cfg.n_robots == 1 else (lambda s: _cohesion(s, cfg, cohesion, cohesion_start))
    return _steer(obs, cfg, team, lookahead, margin, slow_radius, repulse_gap, repulsion, brake)


# ----------------------------------------------------------------------------- lambda2 gradient


def _check_weight_args(r_c: float, sigma: float, taper_start: float) -> None:
    if not (math.isfinite(r_c) and r_c > 0):
        raise ValueError(f"r_c must be a finite number > 0, got {r_c!r}")
    if not sigma > 0:  # math.inf is allowed: 0/1 weights up to the taper
        raise ValueError(f"sigma must be > 0 (inf for no Gaussian decay), got {sigma!r}")
    if not 0.0 <= taper_start < 1.0:
        raise ValueError(f"taper_start must be in [0, 1), got {taper_start!r}")


def edge_weight(dist: np.ndarray, r_c: float, sigma: float = 0.8,
                taper_start: float = 0.8) -> tuple[np.ndarray, np.ndarray]:
    """(C1) Link weight ``a(d) = exp(-d^2 / (2 sigma^2)) * s(d)`` and its derivative ``a'(d)``.

    The Gaussian is the paper's weight; the taper ``s`` replaces its hard cut at R_c:
    ``s = 1`` for ``d <= taper_start * R_c``, ``s = (1 + cos(pi t)) / 2`` with
    ``t = (d - taper_start R_c) / ((1 - taper_start) R_c)`` up to R_c, and ``s = 0`` from
    R_c on. ``a`` is continuously differentiable, > 0 for ``d < R_c`` and exactly 0 for
    ``d >= R_c``; with ``sigma = inf`` and ``taper_start -> 1`` it tends to the 0/1 link
    of the communication graph.

    Args:
        dist: ``[...]`` link lengths in metres (>= 0).
        r_c: communication range R_c in metres.
        sigma: Gaussian width in metres (``math.inf``: no decay before the taper).
        taper_start: fraction of R_c where the taper begins, in [0, 1).

    Returns:
        ``(a, a_prime)``: ``[...]`` float64 weights in [0, 1] and ``da / dd`` in 1/m.

    Raises:
        ValueError: naming a bad argument (r_c, sigma, taper_start; dist negative or NaN).
    """
    _check_weight_args(r_c, sigma, taper_start)
    d = np.asarray(dist, dtype=np.float64)
    if not np.all(d >= 0):
        raise ValueError("dist must be >= 0 (and not NaN)")
    return _edge_weight(d, r_c, sigma, taper_start)


def _edge_weight(d: np.ndarray, r_c: float, sigma: float, taper_start: float) -> tuple[np.ndarray, np.ndarray]:
    """`edge_weight` without the checks (float64 ``d >= 0``, valid arguments)."""
    gauss = np.exp((-0.5 / sigma ** 2) * (d * d))
    start = taper_start * r_c
    width = r_c - start
    t = np.minimum(np.maximum(d - start, 0.0), width) * (np.pi / width)
    taper = 0.5 + 0.5 * np.cos(t)  # exactly 0 from R_c on (cos(pi) = -1)
    # d(gauss * taper) / dd = gauss' taper + gauss taper', gauss' = -d / sigma^2 gauss
    d_weight = gauss * ((-1.0 / sigma ** 2) * d * taper - (0.5 * np.pi / width) * np.sin(t))
    return gauss * taper, d_weight * (d < r_c)


def _pairs(pos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``p_i - p_j`` ``[..., N, N, 2]`` and ``|p_i - p_j|`` ``[..., N, N]`` of ``[..., N, 2]`` positions."""
    diff = pos[..., :, None, :] - pos[..., None, :, :]
    return diff, np.sqrt(diff[..., 0] ** 2 + diff[..., 1] ** 2)


def _check_pos(pos) -> np.ndarray:
    p = np.asarray(pos, dtype=np.float64)
    if p.ndim < 2 or p.shape[-1] != 2 or p.shape[-2] < 1:
        raise ValueError(f"pos must have shape [..., N, 2] with N >= 1, got {p.shape}")
    if not np.all(np.isfinite(p)):
        raise ValueError("pos must be finite")
    return p


def _weights(pos: np.ndarray, r_c: float, sigma: float, taper_start: float):
    """Weighted adjacency (zero diagonal), its derivative in d, and the pair geometry."""
    diff, dist = _pairs(pos)
    a, da = _edge_weight(dist, r_c, sigma, taper_start)
    off = 1.0 - _eye(pos.shape[-2])  # no self loops
    return a * off, da * off, diff, dist


@functools.lru_cache(maxsize=16)
def _eye(n: int) -> np.ndarray:
    eye = np.eye(n)
    eye.setflags(write=False)
    return eye


def _laplacian_of(a: np.ndarray) -> np.ndarray:
    """``diag(A 1) - A`` of ``[..., N, N]`` weighted adjacencies."""
    return _eye(a.shape[-1]) * a.sum(axis=-1)[..., None] - a


def _fiedler(lap: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """lambda2 (round-off below `connav_env.graph.LAMBDA2_ZERO` as 0) and v of ``[..., N, N]`` Laplacians."""
    n = lap.shape[-1]
    if n == 1:
        return np.zeros(lap.shape[:-2]), np.zeros(lap.shape[:-1])
    vals, vecs = np.linalg.eigh(lap)
    lam = vals[..., 1]
    return np.where(lam < LAMBDA2_ZERO, 0.0, lam), vecs[..., :, 1]


def weighted_laplacian(pos: np.ndarray, r_c: float, sigma: float = 0.8,
                       taper_start: float = 0.8) -> np.ndarray:
    """(C2) Weighted Laplacian ``L = diag(A 1) - A`` of the team, ``A_ij = a(|p_i - p_j|)`` (C1).

    Args:
        pos: ``[..., N, 2]`` positions in metres (any common origin).
        r_c: communication range R_c in metres.
        sigma: Gaussian width of `edge_weight` in metres.
        taper_start: where the taper of `edge_weight` begins, as a fraction of R_c.

    Returns:
        ``[..., N, N]`` float64, symmetric, rows summing to 0.

    Raises:
        ValueError: naming a bad argument.
    """
    a, _, _, _ = _weights(_check_pos(pos), r_c, sigma, taper_start)
    return _laplacian_of(a)


def weighted_lambda2(pos: np.ndarray, r_c: float, sigma: float = 0.8,
                     taper_start: float = 0.8) -> tuple[np.ndarray, np.ndarray]:
    """(C3) Algebraic connectivity lambda2 of the weighted Laplacian (C2) and its Fiedler vector.

    Args:
        pos: ``[..., N, 2]`` positions in metres.
        r_c: communication range R_c in metres.
        sigma: Gaussian width of `edge_weight` in metres.
        taper_start: where the taper of `edge_weight` begins, as a fraction of R_c.

    Returns:
        ``(lambda2, v)``: ``[...]`` float64 >= 0 (values below
        `connav_env.graph.LAMBDA2_ZERO` are round-off and reported as 0, as in
        `connav_env.graph`) and ``[..., N]`` unit eigenvectors (``L v = lambda2 v``,
        sign arbitrary). lambda2 > 0 exactly when the graph of the links shorter than
        R_c is connected. N = 1: lambda2 = 0 and v = 0.

    Raises:
        ValueError: naming a bad argument.
    """
    return _fiedler(weighted_laplacian(pos, r_c, sigma, taper_start))


def lambda2_gradient(pos: np.ndarray, r_c: float, sigma: float = 0.8,
                     taper_start: float = 0.8) -> tuple[np.ndarray, np.ndarray]:
    """(C4) lambda2 (C3) and its gradient in every robot's position.

    For a simple eigenvalue, ``d lambda2 = v^T dL v = sum_{i<j} da_ij (v_i - v_j)^2``, so
    ``d lambda2 / d p_i = sum_j a'(d_ij) (p_i - p_j) / d_ij (v_i - v_j)^2``. Where lambda2 is
    repeated the result is the derivative along the eigenvector `weighted_lambda2` returns.

    Args:
        pos: ``[..., N, 2]`` positions in metres.
        r_c: communication range R_c in metres.
        sigma: Gaussian width of `edge_weight` in metres.
        taper_start: where the taper of `edge_weight` begins, as a fraction of R_c.

    Returns:
        ``(lambda2, grad)``: ``[...]`` and ``[..., N, 2]`` float64 (1/m). The gradient sums
        to 0 over the robots (lambda2 does not change when the team translates).

    Raises:
        ValueError: naming a bad argument.
    """
    _check_weight_args(r_c, sigma, taper_start)
    return _gradient(_check_pos(pos), r_c, sigma, taper_start)


def _gradient(pos: np.ndarray, r_c: float, sigma: float, taper_start: float) -> tuple[np.ndarray, np.ndarray]:
    """`lambda2_gradient` without the checks."""
    a, da, diff, dist = _weights(pos, r_c, sigma, taper_start)
    lam, v = _fiedler(_laplacian_of(a))
    sq = (v[..., :, None] - v[..., None, :]) ** 2  # [..., N, N]
    coef = da * sq / np.maximum(dist, 1e-12)  # a' is 0 on the diagonal and at d = 0
    return lam, (coef[..., None] * diff).sum(axis=-2)


def _check_gain_args(epsilon: float, max_boost: float) -> None:
    if not (math.isfinite(epsilon) and epsilon >= 0):
        raise ValueError(f"epsilon must be a finite number >= 0, got {epsilon!r}")
    if not (math.isfinite(max_boost) and max_boost > 0):
        raise ValueError(f"max_boost must be a finite number > 0, got {max_boost!r}")


def connectivity_gain(lam2: np.ndarray, epsilon: float = 0.4, max_boost: float = 100.0) -> np.ndarray:
    """(C5) Gain of the connectivity term, ``-dV/dlambda2 = csch^2(lambda2 - epsilon)``, capped.

    ``V(lambda2) = coth(lambda2 - epsilon)`` is the paper's potential: it is bounded while
    lambda2 is well above the threshold epsilon and grows without bound as lambda2 falls to
    it, so the gain is small in a well-connected team and takes over near a split.

    Args:
        lam2: ``[...]`` algebraic connectivity.
        epsilon: the threshold lambda2 must stay above (>= 0).
        max_boost: cap of the gain, used also for ``lambda2 <= epsilon`` (> 0).

    Returns:
        ``[...]`` float64 in ``(0, max_boost]``.

    Raises:
        ValueError: naming a bad argument.
    """
    _check_gain_args(epsilon, max_boost)
    x = np.asarray(lam2, dtype=np.float64) - epsilon
    with np.errstate(over="ignore", divide="ignore"):
        boost = np.where(x > 0, 1.0 / np.sinh(np.maximum(x, 1e-300)) ** 2, np.inf)
    return np.minimum(boost, max_boost)


def team_positions(obs: np.ndarray, cfg: EnvConfig) -> np.ndarray:
    """The team's positions as one robot sees them: itself at the origin (row 0), then o_p.

    Args:
        obs: ``[..., D]`` observations of single robots (D = ``cfg.obs_dim``).
        cfg: the environment config.

    Returns:
        ``[..., N, 2]`` float64 positions in metres relative to the observing robot.

    Raises:
        ValueError: obs does not have shape ``[..., D]`` or is not finite.
    """
    obs = _check_obs(obs, cfg, team_axis=False)
    mates = obs[..., obs_layout(cfg.n_robots, cfg.n_beams)["teammates"]]
    mates = mates.reshape(obs.shape[:-1] + (cfg.n_robots - 1, 2))
    return np.concatenate([np.zeros(obs.shape[:-1] + (1, 2)), mates], axis=-2)


def lambda2_controller(
    obs: np.ndarray,
    cfg: EnvConfig,
    *,
    gain: float = 0.1,
    epsilon: float = 0.4,
    sigma: float = 0.8,
    taper_start: float = 0.8,
    max_boost: float = 100.0,
    lookahead: float = 1.5,
    margin: float = 0.05,
    slow_radius: float = 0.4,
    repulse_gap: float = 0.25,
    repulsion: float = 1.0,
    brake: float = 0.4,
) -> np.ndarray:
    """lambda2-gradient connectivity maintenance with navigation (see the module docstring).

    Robot i commands ``u_i = heading_i + push_i + gain * csch^2(lambda2 - epsilon) *
    d lambda2 / d p_i`` (steps 1 and 2 of `go_to_goal`, then C1-C5), rescaled to norm
    <= v_max and braked along the lidar beams (step 4 of `go_to_goal`). Only robot i's own
    observation is used: lambda2 and its gradient come from the teammates' relative
    positions o_p, the rest from its lidar and goal.

    Args:
        obs: ``[..., D]`` observations, each of one robot (e.g. ``[B, N, D]`` for teams,
            ``[D]`` for one robot), D = ``cfg.obs_dim``, laid out as
            `connav_env.config.obs_layout` says.
        cfg: the environment config (R_c, radii, v_max, beams, control period).
        gain: size of the connectivity term in m^2/s: the velocity per unit of gain (C5)
            and of gradient (C4, in 1/m).
        epsilon: the threshold lambda2 must stay above; the gain grows as lambda2 nears it.
        sigma: Gaussian width of the link weights in metres (C1; ``math.inf``: 0/1 links).
        taper_start: fraction of R_c where the link weights start to fall to 0 at R_c (C1).
        max_boost: cap of ``csch^2(lambda2 - epsilon)`` (C5), also used below epsilon.
        lookahead: as `go_to_goal` (corridor length towards the goal, metres).
        margin: as `go_to_goal` (clearance beyond R_r, metres).
        slow_radius: as `go_to_goal` (distance to the goal where the speed starts to drop).
        repulse_gap: as `go_to_goal` (gap in metres below which a hit pushes).
        repulsion: as `go_to_goal` (push at zero gap, as a fraction of v_max).
        brake: as `go_to_goal` (largest fraction of a beam's gap closed per control period).

    Returns:
        ``[..., 2]`` float64 velocities ``(vx, vy)`` in m/s with norm <= v_max.

    Raises:
        ValueError: obs does not have shape ``[..., D]`` or is not finite, or a gain is
            out of range (named).
    """
    if not (math.isfinite(gain) and gain >= 0):
        raise ValueError(f"gain must be a finite number >= 0, got {gain!r}")
    _check_weight_args(cfg.comm_range, sigma, taper_start)
    _check_gain_args(epsilon, max_boost)
    obs = _check_obs(obs, cfg, team_axis=False)

    def ascent(s: _Sensed) -> np.ndarray:
        pos = np.concatenate([np.zeros((s.mates.shape[0], 1, 2)), s.mates], axis=1)  # itself first
        lam, grad = _gradient(pos, cfg.comm_range, sigma, taper_start)
        return gain * connectivity_gain(lam, epsilon, max_boost)[:, None] * grad[:, 0]

    team = ascent if cfg.n_robots > 1 and gain > 0 else None
    return _steer(obs, cfg, team, lookahead, margin, slow_radius, repulse_gap, repulsion, brake)
