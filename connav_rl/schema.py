"""The typed (structured) Hydra schema of the training entry points, and its range checks.

Each entry point's YAML in ``conf/`` extends one of these dataclasses (registered in
Hydra's `ConfigStore` as ``*_schema`` by `register`; the ``algo`` and ``logger`` group
files merge into the typed ``algo`` and ``logger`` fields), so an unknown key or a value of
the wrong type fails at start, before any work is done. Range checks that a type cannot
express live in the ``validate_*`` functions and raise `ConfigError` naming the option.
`register` also installs the resolvers of ``conf/config.yaml`` that keep a resumed run in
its own directory. The evaluation's schema is `connav_rl.policy_eval.EvalConfig`; the
command-line plumbing that turns every config error into one line is `connav_rl.cli`.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from pathlib import Path

from hydra.core.config_store import ConfigStore

from connav_rl.bc_pretrain import BCPretrainConfig
from connav_rl.objectives.cpo import CPOLossConfig
from connav_rl.objectives.cpo_update import CPOUpdateConfig

CONF_DIR = str(
    next(p for p in (Path(__file__).parent / "conf", Path(__file__).parents[1] / "conf")
         if (p / "config.yaml").is_file())
)
"""The YAML configs: ``connav_rl/conf`` in a wheel, the repo's top-level ``conf/`` in a checkout."""


class ConfigError(ValueError):
    """A config value out of range; the message names the option."""


@dataclass
class LoggerConfig:
    """Where metrics go.

    Attributes:
        backend: ``wandb`` (offline by default, never asks to log in), ``csv`` or ``none``.
        project: wandb project.
        mode: wandb mode, ``offline`` or ``online`` (online needs a configured account).
        log_every: log every k-th update / collection batch.
    """

    backend: str = "wandb"
    project: str = "connav"
    mode: str = "offline"
    log_every: int = 1


@dataclass
class ExpertConfig:
    """SAC training of the single-robot expert (`python -m connav_rl.train_expert`).

    Frames count single-robot environment steps.
    """

    seed: int = 0
    total_frames: int = 1_000_000
    num_envs: int = 32
    frames_per_batch: int = 512
    init_random_frames: int = 10_000
    updates_per_batch: int = 128
    batch_size: int = 256
    buffer_size: int = 1_000_000
    lr: float = 3e-4
    gamma: float = 0.99
    tau: float = 0.005
    split: str = "random"
    max_cycles: int = 300
    eval_every: int = 100_000
    eval_maps: int = 100
    checkpoint_every: int = 50
    resume: str | None = None
    progress: str = "auto"
    threads: int = 2
    logger: LoggerConfig = field(default_factory=LoggerConfig)


@dataclass
class AlgoConfig(CPOLossConfig, CPOUpdateConfig):
    """One of the paper's algorithms (section IV-A): ``cpo``, ``trpo_bc`` or ``cpo_bc``.

    Every field but the Attributes below is a field of `connav_rl.objectives.cpo.CPOLossConfig`
    (the loss terms: ``lambda_e``, ``constrained``, ``cost_limit``, the discounts, the
    advantages, ``cost_units``, ``cost_terminal``, ``lagrangian_lr``) or of
    `connav_rl.objectives.cpo_update.CPOUpdateConfig` (the step: ``max_kl``, ``damping``,
    ``cg_iters``, the line search, ``fvp_subsample``, ``fisher``, ``chunk_size``,
    ``debias_dual``, the critic fits), which hold their defaults and checks: the training
    builds `CPOLoss.from_config` and `CPOUpdate.from_config` from this one object. The
    defaults are Table II of the paper except where the README's "Deviations from the
    paper" gives a measured reason.

    Attributes:
        name: the algorithm's name (set by the ``algo`` group's file).
        frames_per_batch: N_batch, team timesteps per update.
        bc_pretrain: the DAgger warm start of the actor before the first update
            (`connav_rl.bc_pretrain`; ``rounds=0``, the paper's Algorithm 1, turns it off).
        lambda_e_fade: experimental, off: team timesteps over which the BC weight falls
            linearly from ``lambda_e`` to 0 (`connav_rl.training.faded_lambda_e`); 0 keeps
            ``lambda_e`` constant, as the paper does.
        cost_window: experimental, off: the CPO step's J_c is that of the last this many
            batches pooled (`connav_rl.training.pooled_cost`), not of its own batch alone;
            1 is the paper's per-batch J_c.
        critic_batches: experimental, off: V and V_c are fitted on the observations and
            targets of the last this many batches together (each batch's targets as computed
            at its own update), not on their own batch alone; 1 is the paper's fit.
    """

    name: str = "cpo_bc"
    frames_per_batch: int = 2048
    bc_pretrain: BCPretrainConfig = field(default_factory=BCPretrainConfig)
    lambda_e_fade: int = 0
    cost_window: int = 1
    critic_batches: int = 1


def validate_algo(algo) -> None:
    """Range checks of the ``algo`` options (the components' own checks, named ``algo.<option>``).

    Raises:
        ConfigError: naming the first bad option.
    """
    for component in (CPOLossConfig, CPOUpdateConfig):
        values = component(**{f.name: algo[f.name] for f in fields(component)})
        try:
            values.validate(prefix="algo.")
        except ValueError as err:
            raise ConfigError(str(err)) from err


@dataclass
class EnvSection:
    """Environment options of a training run (any `connav_env.EnvConfig` field may be added)."""

    split: str = "train"
    max_cycles: int = 300


VALIDATION_SEED0 = 200_000
"""First seed of the trainer's validation maps: disjoint from the train (0..) and test
(100 000..) splits and from the ``random`` pool (1 000 000..) of `connav_env.maps`."""


@dataclass
class ValidationConfig:
    """Periodic deterministic evaluation of a training run on held-out maps (model selection).

    Attributes:
        every: validate after the update that reaches each multiple of this many team
            timesteps, and after the last update; 0 switches validation off.
        n_maps: validation maps, ``map_seed .. map_seed + n_maps - 1`` (one episode each).
        map_seed: first seed of the validation maps; the range may not meet the test split.
    """

    every: int = 50_000
    n_maps: int = 100
    map_seed: int = VALIDATION_SEED0


@dataclass
class TrainConfig:
    """CPO / TRPO+BC / CPO+BC training (`python -m connav_rl.train`).

    Frames count team timesteps (one step of the whole team), the paper's unit. ``seed``
    is in ``[0, 2**32)``; ``progress`` is ``auto`` (a bar on a terminal), ``bar`` or
    ``lines`` (``false`` reads as ``lines``); ``resume`` names a run directory or a
    ``checkpoint.pt`` (see `connav_rl.resume` for what a resumed run may change).
    ``collect_ahead`` collects the next batch in a second thread while the critics are
    fitted (the policy has already stepped, so it is the same on-policy batch: a run is the
    same either way, only faster when a core is free).
    """

    n_robots: int = 4
    seed: int = 0
    total_frames: int = 2_000_000
    num_envs: int = 16
    expert: str = "shipped"
    checkpoint_every: int = 10
    resume: str | None = None
    progress: str = "auto"
    threads: int = 2
    collect_ahead: bool = True
    algo: AlgoConfig = field(default_factory=AlgoConfig)
    env: EnvSection = field(default_factory=EnvSection)
    validation: ValidationConfig = field(default_factory=ValidationConfig)
    logger: LoggerConfig = field(default_factory=LoggerConfig)


def validate_train(cfg) -> None:
    """Range checks of a `TrainConfig`.

    Raises:
        ConfigError: naming the first bad option.
    """
    _check_keys(cfg, TrainConfig)
    _check_keys(cfg.algo, AlgoConfig, "algo.")
    _check_keys(cfg.logger, LoggerConfig, "logger.")
    _check_keys(cfg.validation, ValidationConfig, "validation.")
    _validate_seed(cfg.seed)
    _validate_progress(cfg.progress)
    if "n_robots" in cfg.env:
        raise ConfigError("env.n_robots is not an option; set n_robots")
    if cfg.algo.name not in ("cpo", "trpo_bc", "cpo_bc", "trpo", "trpo_lag_bc", "custom"):
        raise ConfigError(f"algo must be cpo, trpo_bc, cpo_bc or trpo_lag_bc, got {cfg.algo.name!r}")
    if cfg.n_robots < 2:
        raise ConfigError(f"n_robots must be >= 2 for a connectivity task, got {cfg.n_robots}")
    for name in ("total_frames", "num_envs", "checkpoint_every", "threads"):
        if getattr(cfg, name) <= 0:
            raise ConfigError(f"{name} must be > 0, got {getattr(cfg, name)}")
    algo = cfg.algo
    if algo.frames_per_batch <= 0 or algo.frames_per_batch % cfg.num_envs:
        raise ConfigError(f"algo.frames_per_batch must be a positive multiple of num_envs "
                          f"({cfg.num_envs}), got {algo.frames_per_batch}")
    validate_algo(algo)
    if algo.lambda_e_fade < 0:
        raise ConfigError(f"algo.lambda_e_fade must be >= 0 (0: a constant lambda_e), got {algo.lambda_e_fade}")
    if algo.lambda_e_fade > 0 and algo.lambda_e <= 0:
        raise ConfigError(f"algo.lambda_e_fade={algo.lambda_e_fade} fades the BC term, which algo "
                          f"{algo.name} (lambda_e = {algo.lambda_e}) does not have; set algo.lambda_e_fade=0")
    if algo.cost_window < 1:
        raise ConfigError(f"algo.cost_window must be >= 1 (1: each batch's own J_c), got {algo.cost_window}")
    if algo.critic_batches < 1:
        raise ConfigError(f"algo.critic_batches must be >= 1 (1: the critics fit their own batch), "
                          f"got {algo.critic_batches}")
    _check_keys(algo.bc_pretrain, BCPretrainConfig, "algo.bc_pretrain.")
    pre = BCPretrainConfig(**{f.name: algo.bc_pretrain[f.name] for f in fields(BCPretrainConfig)})
    try:
        pre.validate(prefix="algo.bc_pretrain.")
    except ValueError as err:
        raise ConfigError(str(err)) from err
    if pre.rounds and pre.teacher == "expert" and algo.lambda_e <= 0:
        raise ConfigError(f"algo.bc_pretrain.rounds={pre.rounds} needs the BC expert, which "
                          f"algo {algo.name} (lambda_e = {algo.lambda_e}) does not load; set "
                          f"algo.bc_pretrain.rounds=0 or a scripted algo.bc_pretrain.teacher")
    if pre.rounds and pre.frames % cfg.num_envs:  # only a warm start that runs is checked against num_envs
        raise ConfigError(f"algo.bc_pretrain.frames must be a multiple of num_envs "
                          f"({cfg.num_envs}), got {pre.frames}")
    if cfg.env.split not in ("train", "test", "random"):
        raise ConfigError(f"env.split must be train, test or random, got {cfg.env.split!r}")
    if cfg.env.max_cycles <= 0:
        raise ConfigError(f"env.max_cycles must be > 0, got {cfg.env.max_cycles}")
    _validate_validation(cfg.validation)
    _validate_logger(cfg.logger)


def _validate_validation(cfg) -> None:
    from connav_env.maps import N_SPLIT_MAPS, TEST_SEED0

    if cfg.every < 0:
        raise ConfigError(f"validation.every must be >= 0 (0: off), got {cfg.every}")
    if cfg.n_maps < 1:
        raise ConfigError(f"validation.n_maps must be >= 1, got {cfg.n_maps}")
    if cfg.map_seed < 0:
        raise ConfigError(f"validation.map_seed must be >= 0, got {cfg.map_seed}")
    if cfg.map_seed < TEST_SEED0 + N_SPLIT_MAPS and TEST_SEED0 < cfg.map_seed + cfg.n_maps:
        raise ConfigError(f"validation.map_seed: the maps {cfg.map_seed}..{cfg.map_seed + cfg.n_maps - 1} "
                          f"meet the test split ({TEST_SEED0}..{TEST_SEED0 + N_SPLIT_MAPS - 1}); a policy "
                          f"is never selected on the test maps")


def validate_expert(cfg) -> None:
    """Range checks of an `ExpertConfig`.

    Raises:
        ConfigError: naming the first bad option.
    """
    _check_keys(cfg, ExpertConfig)
    _check_keys(cfg.logger, LoggerConfig, "logger.")
    _validate_seed(cfg.seed)
    _validate_progress(cfg.progress)
    positive = ("total_frames", "num_envs", "frames_per_batch", "updates_per_batch",
                "batch_size", "buffer_size", "max_cycles", "eval_every", "eval_maps",
                "checkpoint_every", "threads")
    for name in positive:
        if getattr(cfg, name) <= 0:
            raise ConfigError(f"{name} must be > 0, got {getattr(cfg, name)}")
    if cfg.frames_per_batch % cfg.num_envs:
        raise ConfigError(
            f"frames_per_batch ({cfg.frames_per_batch}) must be a multiple of num_envs ({cfg.num_envs})"
        )
    if not 0 < cfg.gamma < 1:
        raise ConfigError(f"gamma must be in (0, 1), got {cfg.gamma}")
    _validate_logger(cfg.logger)


def _check_keys(node, schema: type, prefix: str = "") -> None:
    """Reject keys that ``+key=value`` forced into a typed section (the schema has no such field)."""
    if not hasattr(node, "keys"):  # a dataclass instance is typed already
        return
    known = {f.name for f in fields(schema)}
    for key in node.keys():
        if key not in known:
            raise ConfigError(f"unknown option {prefix}{key} (not a field of {schema.__name__})")


MAX_SEED = 2**32 - 1
"""Largest ``seed``: torch and numpy's global generator take seeds in ``[0, 2**32)``."""


def _validate_seed(seed) -> None:
    if not 0 <= seed <= MAX_SEED:
        raise ConfigError(f"seed must be an int in [0, 2**32), got {seed}")


def _validate_progress(value) -> None:
    from connav_rl.runlog import progress_mode

    try:
        progress_mode(value)
    except ValueError as err:
        raise ConfigError(str(err)) from err


def _validate_logger(cfg) -> None:
    if cfg.backend not in ("wandb", "csv", "none"):
        raise ConfigError(f"logger.backend must be wandb, csv or none, got {cfg.backend!r}")
    if cfg.mode not in ("offline", "online", "disabled"):
        raise ConfigError(f"logger.mode must be offline, online or disabled, got {cfg.mode!r}")


def resume_run_dir(resume, default: str) -> str:
    """The run directory of a job: the one holding the checkpoint ``resume`` names, else `default`.

    The ``connav_run_dir`` resolver of ``hydra.run.dir`` (``conf/config.yaml``): a resumed
    run continues in its own directory, so its rows, logs and policies stay in one place
    (``hydra.run.dir=`` still picks another). A `resume` that names nothing gives `default`
    (the run then stops with "no checkpoint").
    """
    if resume in (None, ""):
        return default
    path = Path(str(resume))
    if path.is_dir():
        return str(path)
    return str(path.parent) if path.is_file() else default


def resume_output_subdir(resume, stamp: str) -> str:
    """Hydra's record folder of a job: ``.hydra``, or ``.hydra/resume-<stamp>`` for a resumed run.

    The ``connav_hydra_subdir`` resolver of ``hydra.output_subdir``: a resume in the run's
    own directory keeps the first job's ``.hydra`` record and adds its own beside it.
    """
    return ".hydra" if resume in (None, "") else f".hydra/resume-{stamp}"


def register() -> None:
    """Register the schemas in Hydra's ConfigStore and the resolvers of ``conf/`` (idempotent)."""
    from omegaconf import OmegaConf

    cs = ConfigStore.instance()
    cs.store(name="expert_schema", node=ExpertConfig)
    cs.store(name="train_schema", node=TrainConfig)
    OmegaConf.register_new_resolver("connav_run_dir", resume_run_dir, replace=True)
    OmegaConf.register_new_resolver("connav_hydra_subdir", resume_output_subdir, replace=True)
