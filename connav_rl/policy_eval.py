"""Evaluation of a team policy on unseen maps: the library of ``python -m connav_rl.evaluate``.

`run` evaluates per an `EvalConfig` (the typed options, ConfigStore ``evaluate_schema``,
``conf/evaluate.yaml``): it checks the options (`validate_eval`) and the output paths
(`check_writable`) before any work, loads the policy (`connav_rl.policies`), plays one
deterministic episode per map with `connav_env.evaluation.evaluate` (`run_evaluation`),
and writes the report (`build_report`, `to_json`; its keys are listed with the command,
`connav_rl.evaluate`) and the summary line. `record_episode` plays one episode step by
step (lambda2, positions, frames) for Fig. 5c and the GIF (`save_episode_gif`).
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from hydra.core.config_store import ConfigStore
from omegaconf import DictConfig

from connav_rl.provenance import portable_command
from connav_rl.schema import ConfigError

METRICS = ("success_rate", "connectivity_rate", "connected_success_rate", "travel_time", "collision_rate",
           "timeout_rate", "disconnected_step_rate")
"""The summary metrics, in the order they are printed."""

SPLITS = ("train", "test")
"""Built-in map splits an evaluation may use (the ``random`` pool is for training)."""


@dataclass
class EvalConfig:
    """Options of ``python -m connav_rl.evaluate`` (see `connav_rl.evaluate`)."""

    checkpoint: str = "shipped"
    n_robots: int | None = None
    n_maps: int = 100
    map_seed: int | None = None
    split: str = "test"
    max_cycles: int | None = None
    out: str | None = "eval.json"
    gif: str | None = None
    gif_map: int = 0
    fps: float = 10.0
    threads: int = 1


def register() -> None:
    """Register `EvalConfig` as ``evaluate_schema`` in Hydra's ConfigStore (idempotent)."""
    ConfigStore.instance().store(name="evaluate_schema", node=EvalConfig)


def validate_eval(cfg) -> None:
    """Range checks of an `EvalConfig`.

    Raises:
        ConfigError: naming the first bad option.
    """
    from connav_env.maps import N_SPLIT_MAPS

    if not str(cfg.checkpoint).strip():
        raise ConfigError("checkpoint must name a run directory, a .pt file, shipped[:<algo>], expert, scripted "
                          "or lambda2")
    if cfg.n_robots is not None and cfg.n_robots < 1:
        raise ConfigError(f"n_robots must be >= 1, got {cfg.n_robots}")
    if cfg.n_maps < 1:
        raise ConfigError(f"n_maps must be >= 1, got {cfg.n_maps}")
    if cfg.map_seed is not None and cfg.map_seed < 0:
        raise ConfigError(f"map_seed must be >= 0, got {cfg.map_seed}")
    if cfg.split not in SPLITS:
        raise ConfigError(f"split must be one of {', '.join(SPLITS)}, got {cfg.split!r}")
    if cfg.map_seed is None and cfg.n_maps > N_SPLIT_MAPS:
        raise ConfigError(f"n_maps must be <= {N_SPLIT_MAPS} on the built-in {cfg.split} split, got {cfg.n_maps} "
                          f"(pass map_seed= for a larger fresh range)")
    if cfg.max_cycles is not None and cfg.max_cycles < 1:
        raise ConfigError(f"max_cycles must be >= 1, got {cfg.max_cycles}")
    if not 0 <= cfg.gif_map < cfg.n_maps:
        raise ConfigError(f"gif_map must be in [0, n_maps) = [0, {cfg.n_maps}), got {cfg.gif_map}")
    if not cfg.fps > 0:
        raise ConfigError(f"fps must be > 0, got {cfg.fps}")
    if cfg.threads < 1:
        raise ConfigError(f"threads must be >= 1, got {cfg.threads}")


def check_writable(option: str, path: str | Path) -> None:
    """Refuse an output path that cannot be written, before any work is done.

    The file's folder (created when missing, as the writers do) must be, or be below, a
    writable directory; the check writes and removes a temporary file there, so it holds
    for any user and file system. A ``gif`` also needs pillow (the ``render`` extra).

    Raises:
        ConfigError: naming `option` and the path.
    """
    import tempfile

    path = Path(path)
    if path.is_dir():
        raise ConfigError(f"{option}: cannot write {path}: it is a directory")
    folder = path.parent
    while not folder.exists() and folder != folder.parent:
        folder = folder.parent  # the nearest existing folder; the rest is created
    if not folder.is_dir():
        raise ConfigError(f"{option}: cannot write {path}: {folder} is not a directory")
    try:
        with tempfile.TemporaryFile(dir=folder):
            pass
    except OSError as err:
        raise ConfigError(f"{option}: cannot write {path}: {folder} is not writable ({err.strerror})") from err
    if option == "gif":
        from importlib.util import find_spec

        if find_spec("PIL") is None:
            raise ConfigError('gif: rendering needs the "render" extra: pip install "connav_env[render]"')


def map_range(split: str, map_seed: int | None, n_maps: int) -> dict:
    """Keyword arguments of the env that select the evaluation maps."""
    return {"split": split, "map_seed": map_seed, "n_maps": n_maps}


def env_kwargs_for(policy, max_cycles: int | None = None) -> dict:
    """The env options of an evaluation: the policy's run options, `max_cycles` overriding."""
    kwargs = dict(policy.env_kwargs)
    if max_cycles is not None:
        kwargs["max_cycles"] = int(max_cycles)
    return kwargs


def run_evaluation(policy, maps: dict, env_kwargs: dict) -> tuple[dict, float]:
    """`connav_env.evaluation.evaluate` of `policy` on `maps`; returns (result, wall seconds).

    Raises:
        ConfigError: the env rejects the options.
    """
    from connav_env.evaluation import evaluate

    t0 = time.perf_counter()
    try:
        result = evaluate(policy, n_robots=policy.n_robots, **maps, **env_kwargs)
    except ValueError as err:
        raise ConfigError(f"env: {err}") from err
    return result, time.perf_counter() - t0


def build_report(result: dict, policy, maps: dict, env_kwargs: dict, wall: float,
                 command: str | None = None) -> dict:
    """The JSON document of one evaluation: metrics first, then what was evaluated where."""
    from connav_env.config import EnvConfig

    info = dict(policy.info)
    return {
        **{k: result[k] for k in METRICS},
        "n_episodes": result["n_episodes"],
        "checkpoint": info["checkpoint"],
        "policy": info,
        "algo": info.get("algo"),
        "seed": info.get("seed"),
        "n_robots": policy.n_robots,
        "n_maps": maps["n_maps"],
        "split": None if maps["map_seed"] is not None else maps["split"],
        "map_seed": result["episodes"][0]["map_seed"],
        "max_cycles": env_kwargs.get("max_cycles", EnvConfig.max_cycles),
        "env": env_kwargs,
        "env_config": asdict(EnvConfig(n_robots=policy.n_robots, **env_kwargs)),
        "wall_time_s": wall,
        "command": command,
        "episodes": result["episodes"],
    }


def to_json(obj) -> str:
    """Strict JSON (NaN and infinities become null), indented."""
    def clean(x):
        if isinstance(x, float) and not math.isfinite(x):
            return None
        if isinstance(x, dict):
            return {k: clean(v) for k, v in x.items()}
        if isinstance(x, (list, tuple)):
            return [clean(v) for v in x]
        return x

    return json.dumps(clean(obj), indent=1, allow_nan=False) + "\n"


def summary_line(report: dict) -> str:
    """One line: what was evaluated where, and the metrics."""
    first, n = report["map_seed"], report["n_maps"]
    where = (f"{report['split']} split" if report["split"] else "fresh maps") + f", seeds {first}-{first + n - 1}"
    tt = report["travel_time"]
    travel = "n/a" if tt is None or (isinstance(tt, float) and math.isnan(tt)) else f"{tt:.2f} s"
    return (f"{report['checkpoint']} ({report['policy']['kind']}), {report['n_robots']} robots, {n} maps "
            f"({where}): success {report['success_rate']:.2f}, connectivity {report['connectivity_rate']:.2f}, "
            f"both {report['connected_success_rate']:.2f}, "
            f"travel time {travel}, collisions {report['collision_rate']:.2f}, timeouts "
            f"{report['timeout_rate']:.2f}, disconnected steps {report['disconnected_step_rate']:.3f} "
            f"[{report['wall_time_s']:.1f} s]")


def record_episode(policy, map_index: int = 0, split: str = "test", map_seed: int | None = None,
                   n_maps: int | None = None, render: bool = False, size: int = 512,
                   **env_kwargs) -> dict:
    """Play one deterministic episode of `policy` on map `map_index` of a range, step by step.

    The episode is the one `connav_env.evaluation.evaluate` plays on that map.

    Args:
        policy: a `connav_rl.policies.LoadedPolicy` (or anything with ``n_robots`` and a
            numpy ``__call__``).
        map_index: which map of the range.
        split: built-in split, used when `map_seed` is None.
        map_seed: first seed of a fresh range.
        n_maps: maps in the range (default: the split's, or ``map_index + 1``).
        render: also render a frame per step (`connav_env.render.render_frame`).
        size: frame side in pixels.
        **env_kwargs: further env options (e.g. ``max_cycles``).

    Returns:
        ``{"map_seed", "outcome" ("success" | "collision" | "timeout"), "steps", "dt",
        "time" [T+1] s, "lambda2" [T+1], "connected" [T+1] bool, "positions" [T+1, N, 2],
        "frames" (list of uint8 [H, W, 3], empty unless `render`)}``, index 0 being the
        state after reset.
    """
    from connav_env.vector import VectorEnv

    if n_maps is None and map_seed is not None:
        n_maps = map_index + 1
    venv = VectorEnv(1, n_robots=policy.n_robots, split=split, map_seed=map_seed, n_maps=n_maps,
                     **env_kwargs)
    obs, infos = venv.reset(seed=0, options={"map_index": np.array([map_index])})
    lam, cost, pos, frames = [], [], [], []

    def record(infos) -> None:
        lam.append(float(infos["lambda2"][0]))
        cost.append(float(infos["cost"][0]))
        pos.append(infos["position"][0].copy())
        if render:
            from connav_env.render import render_frame

            frames.append(render_frame(venv.mapset, map_index, pos[-1], venv.cfg, size=size))

    record(infos)
    while True:
        obs, _, _, terminated, truncated, infos = venv.step(np.asarray(policy(obs), dtype=np.float64))
        record(infos)
        if terminated[0] or truncated[0]:
            break
    collided = bool(infos["collided"][0].any())
    outcome = "collision" if collided else "success" if bool(infos["in_goal"][0].all()) else "timeout"
    steps = len(lam) - 1
    return {"map_seed": int(infos["map_seed"][0]), "outcome": outcome, "steps": steps,
            "dt": venv.cfg.dt, "time": np.arange(steps + 1) * venv.cfg.dt, "lambda2": np.array(lam),
            "connected": np.array(cost) == 0, "positions": np.stack(pos), "frames": frames}


def save_episode_gif(policy, path: str | Path, fps: float = 10.0, **episode_kwargs) -> dict:
    """Render one episode of `policy` (`record_episode` options) into a GIF; returns the episode."""
    from connav_env.render import save_gif

    episode = record_episode(policy, render=True, **episode_kwargs)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    save_gif(episode["frames"], path, fps=fps)
    return episode


def episode_line(episode: dict) -> str:
    """One line describing a recorded episode."""
    held = "yes" if episode["connected"].all() else f"no ({int((~episode['connected']).sum())} steps disconnected)"
    return (f"map seed {episode['map_seed']}: {episode['outcome']} after {episode['steps']} steps "
            f"({episode['steps'] * episode['dt']:.1f} s); connectivity held: {held}")


def _command() -> str | None:
    """The command line of the running Hydra job, for the record."""
    try:
        from hydra.core.hydra_config import HydraConfig

        overrides = list(HydraConfig.get().overrides.task)
    except ValueError:  # not inside a Hydra job
        return None
    return portable_command("python -m connav_rl.evaluate", overrides)


def run(cfg: DictConfig, output_dir: str | None = None) -> dict:
    """Evaluate per `cfg` (an `EvalConfig`), write the JSON (and GIF) and print the summary.

    Returns:
        The report written to ``cfg.out``.
    """
    validate_eval(cfg)
    for option in ("out", "gif"):  # a path that cannot be written fails now, not after the episodes
        if getattr(cfg, option):
            check_writable(option, getattr(cfg, option))
    from connav_rl.policies import load_policy, locate

    found = locate(cfg.checkpoint, cfg.n_robots)  # a bad name fails before torch is imported
    from connav_rl import runlog

    runlog.set_threads(cfg.threads)
    policy = load_policy(found)
    maps = map_range(cfg.split, cfg.map_seed, cfg.n_maps)
    env_kwargs = env_kwargs_for(policy, cfg.max_cycles)
    result, wall = run_evaluation(policy, maps, env_kwargs)
    report = build_report(result, policy, maps, env_kwargs, wall, _command())
    print(summary_line(report), flush=True)
    if cfg.out:
        out = Path(cfg.out)
        runlog.write_atomic(out, to_json(report))  # creates the folder; a kill leaves no half file
        print(f"wrote {out}")
    if cfg.gif:
        episode = save_episode_gif(policy, cfg.gif, fps=cfg.fps, map_index=cfg.gif_map, **maps, **env_kwargs)
        print(f"{episode_line(episode)}; wrote {cfg.gif} ({len(episode['frames'])} frames)")
    return report
