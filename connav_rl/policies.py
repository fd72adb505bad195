"""Team policies as numpy callables, for evaluation, plots and GIFs: `load_policy(checkpoint, n_robots)`.

A policy maps the observations ``float32[B, N, D]`` of a `connav_env.VectorEnv` to
actions ``[B, N, 2]`` (the `connav_env.evaluation.Policy` contract); a trained one acts
deterministically with its mean ``a_mean(o)`` (the environment shrinks it to v_max).
``checkpoint`` names one of:

* a run directory of ``python -m connav_rl.train``: its ``checkpoint.pt`` (always the
  newest weights: it is written at every checkpoint and just before ``policy.pt``), else
  its ``policy.pt``;
* a ``checkpoint.pt`` (the actor is read from its ``loss`` state, the run's options from
  its ``config``);
* a policy file (`connav_rl.policy_file`: a run's ``policy.pt`` or ``policy_best.pt``):
  weights, team size, env constants, model sizes and the run's config in one file;
  nothing beside it is read. A file of the earlier layout, the actor's bare state dict,
  takes its options from the run's ``config.yaml`` and ``env_config.json`` beside it,
  when they are there;
* ``shipped:<algo>`` (``cpo``, ``trpo_bc`` or ``cpo_bc``): the packaged policy of that
  approach and team size, ``connav_rl/data/policy_<algo>_n{N}.pt``, a policy file (a
  seed-0 run's ``policy_best.pt``) whose ``provenance`` holds the command that trained
  it and its ``test_evaluation``; plain ``shipped`` is ``shipped:cpo_bc``, the paper's
  approach;
* ``expert``: the shipped single-robot expert pi_E (`connav_rl.expert.load_expert`)
  driving every robot, blind to its teammates;
* ``scripted``: the go-to-goal controller `connav_env.controllers.go_to_goal`;
* ``lambda2``: the lambda2-gradient connectivity controller
  `connav_env.controllers.lambda2_controller` (its defaults, chosen on the validation maps).

A keyword wins over a file of the same name; write ``./shipped`` for such a path.
``n_robots`` is checked against the checkpoint's (or, for a bare state dict without a
``config.yaml``, against the observation size the weights were built for) when the weights
are read; a mismatch is a `ConfigError` naming both.

`load_actor` is the one loader of trained weights: it returns the TorchRL actor and the
`EnvConfig` it was trained with (a policy file's own; else the run's recorded
``env_config.json``, then its config's ``env`` options), for `load_policy` here and for
`connav_rl.onnx_export`.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from connav_env.config import EnvConfig
from connav_rl import policy_file
from connav_rl.provenance import portable_path
from connav_rl.schema import ConfigError

if TYPE_CHECKING:  # torch is imported only when weights are loaded
    from torchrl.modules import ProbabilisticActor

    from connav_rl.models import ModelConfig

KEYWORDS = ("shipped", "expert", "scripted", "lambda2")
"""Checkpoint names that are not paths (``shipped`` also as ``shipped:<algo>``)."""

SHIPPED_ALGOS = ("cpo", "trpo_bc", "cpo_bc")
"""Approaches with a shipped policy per team size (``shipped:<algo>``)."""

DEFAULT_SHIPPED_ALGO = "cpo_bc"
"""What plain ``shipped`` names: the paper's approach."""

CONTROLLERS = {"scripted": "go_to_goal", "lambda2": "lambda2_controller"}
"""Keywords of the scripted controllers -> their function in `connav_env.controllers` (numpy, no weights)."""

DEFAULT_N_ROBOTS = 4
"""Team size when neither the user nor the checkpoint gives one."""

_ENV_FIELDS = frozenset(policy_file.ENV_FIELDS)
"""The run config's ``env`` keys that shape the task (physics, episode length); map options are dropped."""

ACTOR_PREFIX = "actor_network."
"""Prefix of the actor's entries in a training checkpoint's ``loss`` state dict."""


@dataclass
class LoadedPolicy:
    """A deterministic team policy and what it was trained for.

    Attributes:
        act: observations ``[B, N, D]`` -> actions ``[B, N, 2]`` (numpy in, numpy out).
        n_robots: the team size N it drives.
        env_kwargs: `EnvConfig` fields of the run it came from (e.g. ``max_cycles``),
            without ``n_robots`` and map options; empty for the built-in policies.
        info: JSON-safe description: ``checkpoint`` (as given), ``kind`` (``run``,
            ``checkpoint``, ``policy``, ``shipped``, ``expert``, ``scripted``, ``lambda2``), ``file``
            (the weights read, or None), ``algo`` and ``seed`` (of the run, or None). Paths
            are recorded by `connav_rl.provenance.portable_path`: package data as
            ``connav_rl/data/<file>``, an absolute path below the working directory relative
            to it.
    """

    act: Callable[[np.ndarray], np.ndarray]
    n_robots: int
    env_kwargs: dict = field(default_factory=dict)
    info: dict = field(default_factory=dict)

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        return self.act(obs)


def data_path(name: str) -> Path:
    """Path of a file shipped in ``connav_rl/data`` (without importing torch)."""
    return Path(str(resources.files("connav_rl") / "data" / name))


def shipped_policy_path(n_robots: int, algo: str = DEFAULT_SHIPPED_ALGO) -> Path:
    """Where the shipped policy of an approach and team size lives (it may be absent)."""
    return data_path(f"policy_{algo}_n{n_robots}.pt")


def shipped_team_sizes(algo: str = DEFAULT_SHIPPED_ALGO) -> list[int]:
    """Team sizes with a shipped policy of `algo` in this install."""
    data = shipped_policy_path(DEFAULT_N_ROBOTS, algo).parent
    prefix = f"policy_{algo}_n"
    sizes = []
    for path in data.glob(f"{prefix}*.pt"):
        digits = path.stem[len(prefix):]
        if digits.isdigit():
            sizes.append(int(digits))
    return sorted(sizes)


def shipped_algo(checkpoint: str) -> str | None:
    """The approach a ``shipped`` or ``shipped:<algo>`` name asks for (None: not such a name).

    Raises:
        ConfigError: ``shipped:<algo>`` with an algo that is not shipped.
    """
    if checkpoint == "shipped":
        return DEFAULT_SHIPPED_ALGO
    if not checkpoint.startswith("shipped:"):
        return None
    algo = checkpoint.split(":", 1)[1]
    if algo not in SHIPPED_ALGOS:
        raise ConfigError(f"checkpoint={checkpoint}: no such shipped approach {algo!r} "
                          f"(shipped:{', shipped:'.join(SHIPPED_ALGOS)})")
    return algo


def env_options(run_config: dict | None) -> dict:
    """The `EnvConfig` fields of a run config's ``env`` section (split and map range dropped)."""
    env = (run_config or {}).get("env") or {}
    return {k: v for k, v in env.items() if k in _ENV_FIELDS}


def resolve_n_robots(requested: int | None, trained: int | None, source: str) -> int:
    """The team size to evaluate: the checkpoint's, which `requested` must match.

    Args:
        requested: the user's ``n_robots`` (None: take the checkpoint's).
        trained: the team size the checkpoint was trained for (None: unknown).
        source: what the checkpoint is, for the error message.

    Raises:
        ConfigError: `requested` differs from `trained`.
    """
    if trained is None:
        return DEFAULT_N_ROBOTS if requested is None else int(requested)
    if requested is not None and int(requested) != int(trained):
        raise ConfigError(f"n_robots={requested} does not match the checkpoint: {source} was trained "
                          f"with n_robots={trained} (leave n_robots out or pass n_robots={trained})")
    return int(trained)


def n_robots_of_state_dict(state_dict: dict, n_beams: int) -> int | None:
    """Team size an actor's weights were built for, from its observation scaler's size D.

    D = n_beams + 2 + 2 + 2 (N - 1) (`connav_env.config.obs_layout`); None when the state
    dict has no scaler.
    """
    for key, value in state_dict.items():
        if key.endswith("scaler.scale") and getattr(value, "ndim", 0) == 1:
            extra = int(value.shape[0]) - n_beams - 4
            if extra >= 0 and extra % 2 == 0:
                return extra // 2 + 1
    return None


@dataclass
class Located:
    """Where a checkpoint's weights are, found without torch (so that a bad name fails fast).

    Attributes:
        checkpoint: the name or path as given.
        kind: ``run`` (a directory), ``file`` (a ``checkpoint.pt``, a policy file or a bare
            state dict, told apart when it is read), ``shipped``, ``expert``, ``scripted``
            or ``lambda2``.
        file: the weights to read (None for ``scripted`` and ``lambda2``).
        n_robots: the team size to drive: the one asked for (None: the checkpoint's, found
            when the weights are read); for ``shipped``, the one whose file was picked.
        run_config: the resolved ``config.yaml`` beside the file ({} if none); used only
            for a bare state dict.
    """

    checkpoint: str
    kind: str
    file: Path | None
    n_robots: int | None
    run_config: dict = field(default_factory=dict)


def locate(checkpoint: str, n_robots: int | None = None) -> Located:
    """Resolve `checkpoint` to a file, without torch (the team size is checked when it is read).

    Raises:
        ConfigError: no such file or directory, or no shipped policy for the team size.
    """
    checkpoint = str(checkpoint)
    if checkpoint in CONTROLLERS or checkpoint == "expert":
        file = None if checkpoint in CONTROLLERS else data_path("expert.pt")
        return Located(checkpoint, checkpoint, file, resolve_n_robots(n_robots, None, checkpoint))
    algo = shipped_algo(checkpoint)
    if algo is not None:
        n = resolve_n_robots(n_robots, None, checkpoint)
        path = shipped_policy_path(n, algo)
        if not path.is_file():
            sizes = shipped_team_sizes(algo)
            have = f"shipped team sizes: {', '.join(map(str, sizes))}" if sizes else "none is shipped yet"
            raise ConfigError(f"checkpoint={checkpoint}: no shipped {algo} policy for n_robots={n} "
                              f"({path.name} is missing; {have})")
        return Located(checkpoint, "shipped", path, n)
    path = Path(checkpoint).expanduser()
    if path.is_dir():
        found = [path / name for name in ("checkpoint.pt", "policy.pt") if (path / name).is_file()]
        if not found:
            raise ConfigError(f"checkpoint: the directory {checkpoint} holds neither checkpoint.pt "
                              f"nor policy.pt (is it a run directory of python -m connav_rl.train?)")
        file = found[0]
    elif path.is_file():
        file = path
    else:
        raise ConfigError(f"checkpoint: no run directory or file at {checkpoint} "
                          f"(or use one of {', '.join(KEYWORDS)})")
    n = None if n_robots is None else int(n_robots)
    return Located(checkpoint, "run" if path.is_dir() else "file", file, n, _config_beside(file))


def load_policy(checkpoint: str | Located, n_robots: int | None = None) -> LoadedPolicy:
    """Load a team policy by name or path (see the module docstring for what is accepted).

    Args:
        checkpoint: a run directory, a ``checkpoint.pt`` or ``policy.pt``, one of
            `KEYWORDS`, or what `locate` returned.
        n_robots: team size; None takes the checkpoint's (`DEFAULT_N_ROBOTS` for the
            expert and the controllers). Ignored for a `Located`.

    Returns:
        The `LoadedPolicy`.

    Raises:
        ConfigError: as `locate`, or weights that do not fit the team size.
    """
    loc = checkpoint if isinstance(checkpoint, Located) else locate(checkpoint, n_robots)
    if loc.kind in CONTROLLERS:
        return _controller(loc.kind, loc.n_robots)
    if loc.kind == "expert":
        return _expert(loc.n_robots)
    from connav_rl.models import policy_net

    trained = load_actor(loc)
    return LoadedPolicy(numpy_act(policy_net(trained.actor)), trained.n_robots, trained.env_kwargs,
                        trained.info)


@dataclass
class TrainedActor:
    """A trained team policy as a TorchRL actor, with the task it was trained for.

    Attributes:
        actor: the `connav_rl.models.make_actor` actor holding the run's weights (eval
            mode, no gradients); ``[*, N, D]`` observations -> ``[*, N, 2]`` actions.
        env_cfg: the `EnvConfig` it was trained with (team size, beams, units, limits).
        env_kwargs: the `EnvConfig` fields taken from the run (as `LoadedPolicy.env_kwargs`).
        info: as `LoadedPolicy.info`.
        model_cfg: the `connav_rl.models.ModelConfig` the actor was built with.
    """

    actor: ProbabilisticActor
    env_cfg: EnvConfig
    env_kwargs: dict = field(default_factory=dict)
    info: dict = field(default_factory=dict)
    model_cfg: ModelConfig | None = None

    @property
    def n_robots(self) -> int:
        """The team size N the actor drives."""
        return self.env_cfg.n_robots


def load_actor(checkpoint: str | Located, n_robots: int | None = None) -> TrainedActor:
    """Load the trained actor of a run directory, ``checkpoint.pt``, policy file or ``shipped``.

    Args:
        checkpoint: as `load_policy`, but not ``expert``, ``scripted`` or ``lambda2``.
        n_robots: team size; None takes the checkpoint's. Ignored for a `Located`.

    Returns:
        The `TrainedActor`.

    Raises:
        ConfigError: as `locate`; ``expert``, ``scripted`` or ``lambda2``; an unreadable file; weights
            that do not fit the team size; or weights whose input scaling (v_max, lidar
            range) differs from the run's env constants.
    """
    loc = checkpoint if isinstance(checkpoint, Located) else locate(checkpoint, n_robots)
    if loc.kind == "expert" or loc.kind in CONTROLLERS:
        raise ConfigError(f"checkpoint={loc.kind} is not a trained team policy (name a run directory, "
                          f"a checkpoint.pt or policy.pt, or shipped)")
    state = _load_weights(loc.file)
    if policy_file.is_policy_file(state):
        return _from_policy_file(state, loc)
    if loc.kind == "shipped":
        raise ConfigError(f"checkpoint={loc.checkpoint}: {loc.file} is not a {policy_file.FORMAT} file "
                          f"(ship it again with experiments/ship_policies.py)")
    is_checkpoint = isinstance(state.get("loss"), dict)  # else a policy.pt: the actor's state dict
    kind = "run" if loc.kind == "run" else "checkpoint" if is_checkpoint else "policy"
    run_config = loc.run_config
    if is_checkpoint:
        run_config = state.get("config") or run_config
        state_dict = {k[len(ACTOR_PREFIX):]: v for k, v in state["loss"].items()
                      if k.startswith(ACTOR_PREFIX)}
        if not state_dict:
            raise ConfigError(f"checkpoint: {loc.file} holds no actor weights ({ACTOR_PREFIX}*)")
    else:
        state_dict = state
    env_kwargs = {**recorded_env(loc.file), **env_options(run_config)}
    trained = run_config.get("n_robots")
    if trained is None:
        trained = n_robots_of_state_dict(state_dict, env_kwargs.get("n_beams", EnvConfig.n_beams))
    n = resolve_n_robots(loc.n_robots, trained, loc.checkpoint)
    algo = (run_config.get("algo") or {}).get("name")
    return _build_actor(state_dict, n, env_kwargs, None, loc.file,
                        _info(loc.checkpoint, kind, loc.file, algo, run_config.get("seed")))


def _from_policy_file(state: dict, loc: Located) -> TrainedActor:
    """The actor of a policy file, on its own recorded task (nothing beside the file is read)."""
    try:
        record = policy_file.check_policy_record(state, loc.file)
    except ConfigError as err:
        raise ConfigError(f"{_argument(loc)}: {err}") from err
    n = resolve_n_robots(loc.n_robots, record["n_robots"], loc.checkpoint)
    try:
        model_cfg = policy_file.model_config(record)
    except (TypeError, ValueError) as err:
        raise ConfigError(f"{_argument(loc)}: the model entry of {loc.file} is not usable: {err}") from err
    run = record["run"]
    shipped = loc.kind == "shipped"
    kind = "shipped" if shipped else "run" if loc.kind == "run" else "policy"
    info = _info("shipped" if shipped else loc.checkpoint, kind, loc.file, run.get("algo"), run.get("seed"))
    return _build_actor(record["actor"], n, policy_file.env_kwargs(record), model_cfg, loc.file, info)


def _argument(loc: Located) -> str:
    """How an error message names the checkpoint argument: ``checkpoint=shipped:cpo`` or ``checkpoint``."""
    return f"checkpoint={loc.checkpoint}" if loc.kind == "shipped" else "checkpoint"


def _controller(name: str, n: int) -> LoadedPolicy:
    """The scripted controller `name` (a key of `CONTROLLERS`) with its defaults, for `n` robots."""
    from connav_env import controllers

    act = getattr(controllers, CONTROLLERS[name])
    cfg = EnvConfig(n_robots=n)
    return LoadedPolicy(lambda obs: act(obs, cfg), n, {}, _info(name, name, None, name, None))


def _expert(n: int) -> LoadedPolicy:
    from connav_rl.expert import load_expert, shipped_path

    try:
        expert = load_expert(None, EnvConfig(n_robots=n))
    except FileNotFoundError as err:
        raise ConfigError(f"checkpoint=expert: {err}") from err
    return LoadedPolicy(numpy_act(expert), n, {},
                        _info("expert", "expert", shipped_path(), "expert", None))


def recorded_env(file: Path) -> dict:
    """The env constants recorded beside `file` ({} if none): the run's ``env_config.json``.

    Runs record every `EnvConfig` field, so they are evaluated on their own task even after
    a default changes (``config.yaml`` holds only the options that were set). Read for a
    ``checkpoint.pt`` or a bare state dict; a policy file carries its own.
    """
    path = file.parent / "env_config.json"
    if not path.is_file():
        return {}
    try:
        recorded = json.loads(path.read_text())
    except (OSError, ValueError) as err:
        raise ConfigError(f"checkpoint: cannot read {path} ({err})") from err
    return {k: v for k, v in recorded.items() if k in _ENV_FIELDS}


def _config_beside(file: Path) -> dict:
    """The resolved ``config.yaml`` of the run directory holding `file` ({} if none)."""
    path = file.parent / "config.yaml"
    if not path.is_file():
        return {}
    from omegaconf import OmegaConf

    return OmegaConf.to_container(OmegaConf.load(path), resolve=True)


def _load_weights(file: Path) -> dict:
    import torch

    try:
        state = torch.load(file, map_location="cpu", weights_only=True)
    except Exception as err:  # noqa: BLE001 - any unreadable file is the same user error
        raise ConfigError(f"checkpoint: cannot read {file} as weights saved by connav_rl "
                          f"({type(err).__name__})") from err
    if not isinstance(state, dict):
        raise ConfigError(f"checkpoint: {file} holds a {type(state).__name__}, not a state dict")
    return state


def _build_actor(state_dict: dict, n: int, env_kwargs: dict, model_cfg: ModelConfig | None, file: Path,
                 info: dict) -> TrainedActor:
    """Build the actor for `n` robots with the run's env constants and load `state_dict` into it.

    Args:
        state_dict: the actor's weights.
        n: team size N.
        env_kwargs: the other `EnvConfig` fields of the run.
        model_cfg: the layer sizes; None: ``ModelConfig()`` (what training has always used,
            and so what a file without a ``model`` record was built with).
        file: the file read, for the messages.
        info: as `LoadedPolicy.info`.
    """
    import torch

    from connav_rl.models import ModelConfig, make_actor, policy_net

    model_cfg = model_cfg or ModelConfig()
    try:
        env_cfg = EnvConfig(n_robots=n, **env_kwargs)
    except (TypeError, ValueError) as err:
        raise ConfigError(f"checkpoint: the run config of {file} is not usable: {err}") from err
    actor = make_actor(env_cfg, model_cfg)
    scale = policy_net(actor).scaler.scale.clone()  # what the run's constants give
    try:
        actor.load_state_dict(state_dict)
    except (RuntimeError, KeyError) as err:
        first = str(err).strip().splitlines()
        detail = first[1].strip() if len(first) > 1 else first[0] if first else type(err).__name__
        raise ConfigError(f"checkpoint: the weights in {file} do not fit a policy for n_robots={n} "
                          f"({detail})") from err
    if not torch.allclose(policy_net(actor).scaler.scale, scale, rtol=1e-6, atol=0.0):
        raise ConfigError(f"checkpoint: the input scaling of the weights in {file} does not match the "
                          f"run's max_speed={env_cfg.max_speed}, lidar_range={env_cfg.lidar_range}")
    actor.eval()
    for p in actor.parameters():
        p.requires_grad_(False)
    return TrainedActor(actor, env_cfg, env_kwargs, info, model_cfg)


def numpy_act(module) -> Callable[[np.ndarray], np.ndarray]:
    """``module`` (torch ``[*, D]`` -> ``[*, 2]``) as a numpy function, without autograd."""
    import torch

    def act(obs: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            out = module(torch.as_tensor(np.asarray(obs), dtype=torch.float32))
        return out.numpy().astype(np.float64)

    return act


def _info(checkpoint: str, kind: str, file: Path | None, algo: str | None, seed) -> dict:
    return {"checkpoint": portable_path(checkpoint), "kind": kind,
            "file": None if file is None else portable_path(file),
            "algo": algo if algo is not None else (kind if kind == "expert" or kind in CONTROLLERS else None),
            "seed": None if seed is None else int(seed)}
