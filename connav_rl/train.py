"""Train the shared team policy: ``python -m connav_rl.train algo=cpo_bc n_robots=4``.

Algorithm 1 of the paper on TorchRL: a `Collector` gathers ``algo.frames_per_batch``
team timesteps (Table II: N_batch = 2048) from `ConnavEnv` (the 100 training maps by
default), the frozen expert labels every robot's observation with pi_E(o~) for the BC
term (``algo.lambda_e > 0``), and `CPOUpdate.step` takes one CPO / TRPO step and fits
both critics by L-BFGS. ``algo`` is ``cpo``, ``trpo_bc`` or ``cpo_bc`` (``conf/algo/``).

The run directory (``runs/<algo>_n<N>_s<seed>/<time>`` or a multirun subdir) holds:
``config.yaml`` (resolved), ``metrics.jsonl`` (one row per update: frames, average
episode reward and cost, success / connectivity rates, travel time, KL, CPO case, BC
loss, timesteps per second; ``train/J_c`` is the batch estimate of the constraint value
that the CPO step used), ``checkpoint.pt`` and ``policy.pt`` (the final actor as a policy
file, `connav_rl.policy_file`: weights, env constants, model sizes and the run's config).

Per update, the constraint's log (``train/*``): ``J_c`` (in the units of
``algo.cost_units``; the limit d is ``algo.cost_limit``), ``constraint_violation`` (c),
``cpo_case``, ``lambda``, ``nu``, ``q``, ``r``, ``s`` (one batch) and ``r_dual``,
``s_dual`` (cross-fitted, what the dual used), ``predicted_cost_change`` (``b.x``) and
``predicted_cost_change_dual`` (its cross-fitted estimate), ``J_c_change`` (the measured
change: this batch's J_c minus the previous one's, the effect of the previous row's step),
``kl``, ``predicted_kl``, ``bc_mse`` (J_BC), ``action_speed`` (mean norm of the policy's
deterministic action on the batch, m/s) and ``expert_speed`` (the same of the BC labels).

Validation (``validation.every``, default every 50k team timesteps and after the last
update; ``validation.every=0`` switches it off) plays the deterministic policy on
``validation.n_maps`` held-out maps (seeds from ``validation.map_seed`` = 200 000, which
meet neither the train nor the test split; a range that meets the test split is refused)
with `connav_env.evaluation.evaluate`. Each result is a row of ``validation.jsonl`` and is
logged as ``val/<metric>``; ``policy_best.pt`` is the actor of the validation with the
highest connected-success rate (episodes that reached the zone *and* stayed connected; the
earliest wins a tie), the run's model selection. ``python -m connav_rl.evaluate
checkpoint=<run dir>/policy_best.pt`` evaluates it; ``checkpoint=<run dir>`` stays the last
actor.

``wall_time`` and ``timesteps_per_s`` include the validations (each one's seconds are
``wall_s`` in ``validation.jsonl``). Each row also holds the
seconds of that batch's phases: ``time_collect`` (the collector's rollout),
``time_expert`` (the BC labels) and `CPOUpdate.step`'s ``time_advantages``,
``time_gradients``, ``time_cpo_step``, ``time_line_search`` and ``time_critics``.

Checkpoints are written atomically every ``checkpoint_every`` updates and at the end:
actor and both critics, the update and frame counters, the wall time, the torch and numpy
RNG states, the validation state (best actor and score), the resolved config and the
logger's run id; everything in them loads with
``torch.load(weights_only=True)``. There is no optimiser state to keep: the step is a
trust-region solve and each critic fit builds a fresh L-BFGS.

Resume: ``python -m connav_rl.train resume=<run dir or checkpoint.pt>`` continues from
the last checkpoint in the checkpoint's own run directory (``hydra.run.dir=`` picks
another; the rows up to the checkpoint are then copied there), with the run's options
taken from the checkpoint. Only the `RESUME_MAY_CHANGE` options may be given anew
(``total_frames``, ``checkpoint_every``, ``progress``, ``threads``, ``logger.*`` and
``validation.every``); any other option given on the command line must keep the run's
value, or the resume is refused. The metrics and validation rows (and the CSV logger's
rows) of updates after the checkpoint are dropped and those updates done again, so none is
lost or repeated; a row that a kill cut short is dropped with them (rows are appended in
one write each, `connav_rl.runlog.append_row`). wandb continues the same run id at the
global step ``frames``. A checkpoint that cannot be read (empty, cut short, garbage, a
pickle of other objects: none of it is run) is refused in one line naming the file, before
any file of the run changes.

The run prints its directory (and where the logger writes) at the start, progress lines
(a bar on a terminal) and a JSON summary at the end; the plain progress lines and the
summary also go to the run directory's ``train.log``.
Config errors (a wrong key, type, algo or range) stop the run before any work, in one
line (`connav_rl.configs.cli`).
"""

from __future__ import annotations

import dataclasses
import json
import math
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING

import hydra
from omegaconf import DictConfig, OmegaConf

from connav_rl import configs

if TYPE_CHECKING:
    from tensordict import TensorDict

    from connav_rl.envs import ConnavEnv
    from connav_rl.objectives.cpo import CPOLoss
    from connav_rl.objectives.cpo_update import CPOUpdate

# torch, torchrl and the simulator are imported where they are used, so that a config
# error is reported before the seconds that importing them takes.
configs.register()


def episode_metrics(batch: TensorDict, dt: float) -> dict:
    """Paper metrics of the episodes that ended in a ``[B, T]`` collector batch."""
    nxt = batch.get("next")
    done = nxt.get("done").squeeze(-1)
    if not done.any():
        return {}
    success = nxt.get("success").squeeze(-1)[done]
    length = nxt.get("episode_length").squeeze(-1)[done]
    ep_cost = nxt.get("episode_cost").squeeze(-1)[done]
    out = {
        "train/episode_reward": nxt.get("episode_reward").squeeze(-1)[done].mean().item(),
        "train/episode_cost": ep_cost.mean().item(),
        "train/success_rate": success.float().mean().item(),
        "train/connectivity_rate": (ep_cost == 0).float().mean().item(),
        "train/collision_rate": nxt.get("collision").squeeze(-1)[done].float().mean().item(),
        "train/episodes": float(done.sum().item()),
    }
    if success.any():
        out["train/travel_time"] = (length[success].float().mean() * dt).item()
    return out


def build(cfg: DictConfig) -> tuple[ConnavEnv, CPOLoss, CPOUpdate, object]:
    """The env, the loss module (holding actor and critics), its Algorithm 1 update and the expert (or None).

    Raises:
        ConfigError: the env options are rejected by the env, or the expert is missing.
    """
    from connav_rl.envs import ConnavEnv
    from connav_rl.expert import load_expert
    from connav_rl.models import make_actor, make_critic
    from connav_rl.objectives.cpo import CONNAV_KEYS, CPOLoss
    from connav_rl.objectives.cpo_update import CPOUpdate

    env_kwargs = dict(OmegaConf.to_container(cfg.env))
    try:
        env = ConnavEnv(cfg.num_envs, seed=cfg.seed, n_robots=cfg.n_robots, **env_kwargs)
    except (TypeError, ValueError) as err:
        raise configs.ConfigError(f"env: {err}") from err
    env_cfg = env.cfg  # the env's constants (beams, lidar range, ...) shape the networks
    algo = cfg.algo
    loss = CPOLoss.from_config(make_actor(env_cfg), make_critic(env_cfg, "state_value"),
                               make_critic(env_cfg, "cost_value"), algo)
    loss.set_keys(**CONNAV_KEYS)
    update = CPOUpdate.from_config(loss, algo)
    expert = None
    if algo.lambda_e > 0 and cfg.expert == "scripted":  # experimental, not the paper's pi_E
        from connav_rl.expert import ScriptedTeacher

        expert = ScriptedTeacher(env_cfg)
    elif algo.lambda_e > 0:
        try:
            expert = load_expert(None if cfg.expert == "shipped" else cfg.expert, env_cfg)
        except FileNotFoundError as err:
            raise configs.ConfigError(
                f"expert: {err} (algo {algo.name} needs the BC expert; pass expert=<path to "
                f"expert.pt>, made by python -m connav_rl.train_expert)") from err
    return env, loss, update, expert


ENV_CONFIG_FILE = "env_config.json"
"""The run directory's record of the full `connav_env.EnvConfig` the run trained on."""

RESUME_MAY_CHANGE = ("total_frames", "checkpoint_every", "progress", "threads", "collect_ahead", "logger",
                     "validation.every", "resume")
"""Options a resumed run may set anew (with their sub-options); any other keeps the checkpoint's
value: it shapes the networks, the task, the data or the validation maps."""

CHECKPOINT_KEYS = ("loss", "frames", "updates", "wall_time", "rng", "config")
"""Entries every training checkpoint holds (``validation`` and ``logger_id`` may be missing)."""

LOG_FILE = "train.log"
"""The run directory's log: the start lines, the plain progress lines and the summary."""

LOSS_METRICS = {"kl": "kl", "cpo_case": "cpo_case", "lambda": "lambda", "nu": "nu",
                "bc_mse": "bc_mse", "loss_bc": "loss_bc", "episode_cost": "J_c",
                "constraint_violation": "constraint_violation", "entropy": "entropy",
                "step_accepted": "step_accepted", "loss_critic_fitted": "loss_critic_fitted",
                "loss_cost_critic_fitted": "loss_cost_critic_fitted", "q": "q", "r": "r", "s": "s",
                "expected_improvement": "expected_improvement",
                "surrogate_improvement": "surrogate_improvement",
                "cost_surrogate_change": "cost_surrogate_change",
                "predicted_cost_change": "predicted_cost_change",
                "lagrange_multiplier": "lagrange_multiplier", "r_dual": "r_dual", "s_dual": "s_dual",
                "predicted_cost_change_dual": "predicted_cost_change_dual",
                "action_speed": "action_speed", "expert_speed": "expert_speed",
                "predicted_kl": "predicted_kl"}
"""`CPOUpdate.step` outputs logged as ``train/<name>``. The loss's ``episode_cost`` is the
batch estimate J_c that the CPO step used; ``train/episode_cost`` is the mean cost of the
episodes that ended."""


VALIDATION_FILE = "validation.jsonl"
"""The run directory's validation rows (one per validation)."""

BEST_POLICY_FILE = "policy_best.pt"
"""The run directory's actor of the best validation (a policy file like ``policy.pt``; its
``provenance`` holds ``best_validation``: the score, frames and updates)."""

SELECT_BY = "connected_success_rate"
"""The validation metric `policy_best.pt` maximises: success and connectivity in one episode."""

VALIDATION_METRICS = ("success_rate", "connectivity_rate", "connected_success_rate", "travel_time",
                      "collision_rate", "timeout_rate")
"""Metrics of `connav_env.evaluation.evaluate` kept in a validation row."""


def _collect_into(batches, into: dict) -> None:
    """``into["batch"]``: the collector's next batch (None at the end), ``into["time"]`` its seconds.

    Runs in a worker thread while the critics are fitted; an exception is handed back as
    ``into["error"]``.
    """
    t0 = time.perf_counter()
    try:
        into["batch"] = next(batches, None)
    except BaseException as err:  # re-raised by the training loop
        into["error"] = err
    into["time"] = time.perf_counter() - t0


def validate(actor, n_robots: int, validation: DictConfig, env_kwargs: dict) -> dict:
    """Deterministic episodes of `actor`'s mean on the validation maps.

    Args:
        actor: the training actor (``[*, N, D]`` observations -> ``[*, N, 2]``).
        n_robots: team size N.
        validation: a `configs.ValidationConfig` (``n_maps``, ``map_seed``).
        env_kwargs: the run's ``env`` options (episode length and any `EnvConfig` field).

    Returns:
        The `VALIDATION_METRICS` of `connav_env.evaluation.evaluate` on the maps
        ``map_seed .. map_seed + n_maps - 1``.
    """
    from connav_env.evaluation import evaluate
    from connav_rl.models import policy_net
    from connav_rl.policies import numpy_act

    kwargs = {k: v for k, v in env_kwargs.items() if k != "split"}  # map_seed picks the maps
    result = evaluate(numpy_act(policy_net(actor)), n_robots=n_robots, map_seed=validation.map_seed,
                      n_maps=validation.n_maps, **kwargs)
    return {k: result[k] for k in VALIDATION_METRICS}


def _json_row(row: dict) -> str:
    """A metrics row as strict JSON (non-finite numbers become null)."""
    from connav_rl.runlog import json_line

    return json_line(row)


def _with_added_defaults(saved, default):
    """``saved`` with the schema options added after it was written set to their defaults."""
    if not isinstance(saved, dict) or not isinstance(default, dict):
        return saved
    return {**{k: v for k, v in default.items() if k not in saved}, **saved}


_MISSING = "<unset>"


def _get(tree, path: str):
    """The value at a dotted `path` of nested dicts, or `_MISSING`."""
    for key in path.split("."):
        if not isinstance(tree, dict) or key not in tree:
            return _MISSING
        tree = tree[key]
    return tree


def _may_change(path: str) -> bool:
    return any(path == m or path.startswith(m + ".") for m in RESUME_MAY_CHANGE)


def cli_overrides() -> list[str] | None:
    """The option keys set on the command line of the running Hydra job (None outside a job).

    ``algo=cpo`` gives ``algo`` (a group), ``+env.goal_radius=1.2`` gives ``env.goal_radius``.
    """
    try:
        from hydra.core.hydra_config import HydraConfig

        task = list(HydraConfig.get().overrides.task)
    except ValueError:  # not inside a Hydra job
        return None
    return [item.split("=", 1)[0].lstrip("+~").split("@", 1)[0] for item in task]


def resumed_config(cfg: DictConfig, saved: dict, given: list[str] | None) -> DictConfig:
    """The config a resumed run trains with: the checkpoint's, with the allowed options of `cfg`.

    Args:
        cfg: the config of this invocation (defaults and command-line options).
        saved: the resolved config stored in the checkpoint.
        given: the option keys set on the command line (`cli_overrides`); None (a call
            outside Hydra) counts every option of `cfg` as given.

    Returns:
        `saved` (options added since it was written at their defaults) with the
        `RESUME_MAY_CHANGE` options that were given taken from `cfg`.

    Raises:
        ConfigError: a given option other than `RESUME_MAY_CHANGE` differs from the
            checkpoint's value, or the checkpoint holds an option this version does not know.
    """
    now = OmegaConf.to_container(cfg, resolve=True)
    defaults = OmegaConf.to_container(OmegaConf.structured(configs.TrainConfig), resolve=True)
    if not isinstance(saved, dict):
        raise configs.ConfigError("resume: the checkpoint holds no run config")
    unknown = sorted(set(saved) - set(defaults))
    if unknown:
        raise configs.ConfigError(f"resume: the checkpoint's run has option(s) {unknown} that this version "
                                  f"does not know; resume it with the version that trained it")
    then = {k: _with_added_defaults(saved.get(k, v), v) for k, v in defaults.items()}
    keep = ", ".join(m for m in RESUME_MAY_CHANGE if m != "resume")
    if given is None:  # every option counts as given: compare whole sections
        checks = [k for k in defaults if not _may_change(k) and k != "validation"]
        checks += ["validation.n_maps", "validation.map_seed"]
    else:
        checks = [k for k in given if not _may_change(k)]
    for key in checks:
        old, new = _get(then, key), _get(now, key)
        if old != new:
            if given is None and key.startswith("validation."):  # its best score is only comparable on its maps
                maps_then = {k: v for k, v in then["validation"].items() if k != "every"}
                maps_now = {k: v for k, v in now["validation"].items() if k != "every"}
                raise configs.ConfigError(f"resume: the checkpoint was trained with validation={maps_then}, "
                                          f"this run has validation={maps_now}; its best validation was on "
                                          f"other maps")
            raise configs.ConfigError(f"resume: the checkpoint was trained with {key}={old}, this run has "
                                      f"{key}={new}; leave {key} out (only {keep} may change on resume)")

    def take(path: str, new, old):
        if given is None or any(path == k or path.startswith(k + ".") for k in given):
            return new
        if isinstance(new, dict) and isinstance(old, dict) and any(k.startswith(path + ".") for k in given):
            return {k: take(f"{path}.{k}", new.get(k, _MISSING), old.get(k, _MISSING)) for k in {**old, **new}}
        return old

    merged = dict(then)
    for key in RESUME_MAY_CHANGE:
        section, _, leaf = key.partition(".")
        if leaf:
            merged[section] = {**merged[section], leaf: take(key, now[section][leaf], then[section][leaf])}
        else:
            merged[key] = take(key, now[key], then[key])
    merged["resume"] = now["resume"]
    base = OmegaConf.structured(configs.TrainConfig)
    OmegaConf.set_struct(base.env, False)  # any EnvConfig field may be an env option
    try:
        return OmegaConf.merge(base, merged)
    except Exception as err:  # noqa: BLE001 - an OmegaConf error about the checkpoint's config
        raise configs.ConfigError(f"resume: the checkpoint's run config does not fit this version "
                                  f"({configs.describe_error(err)}); resume it with the version that "
                                  f"trained it") from err


def checkpoint_file(resume: str | Path) -> Path:
    """The checkpoint that ``resume=`` names: ``<run dir>/checkpoint.pt`` or the file itself."""
    path = Path(resume)
    return path / "checkpoint.pt" if path.is_dir() else path


def _check_state(state: dict, file: Path, required: tuple[str, ...]) -> None:
    """Refuse a checkpoint whose entries have the wrong keys or types (before any of it is used)."""
    import torch

    def bad(what: str):
        raise configs.ConfigError(f"resume: {file} is not a checkpoint of connav_rl.train ({what})")

    for key in required:
        if key not in state:
            bad(f"no {key!r} entry")
    for key in ("frames", "updates"):
        if key in state and (type(state[key]) is not int or state[key] < 0):
            bad(f"{key} is {state[key]!r}")
    if "wall_time" in state and not (isinstance(state["wall_time"], (int, float))
                                     and math.isfinite(state["wall_time"])):
        bad(f"wall_time is {state['wall_time']!r}")
    if "config" in state and not isinstance(state["config"], dict):
        bad("its config is not a dict")
    if "loss" in state and not (isinstance(state["loss"], dict) and state["loss"]
                                and all(isinstance(v, torch.Tensor) for v in state["loss"].values())):
        bad("its 'loss' entry is not a state dict of tensors")
    rng = state.get("rng", {})
    if "rng" in state and not (isinstance(rng, dict) and isinstance(rng.get("torch"), torch.Tensor)
                               and rng["torch"].dtype == torch.uint8
                               and isinstance(rng.get("numpy_keys"), torch.Tensor)
                               and rng["numpy_keys"].numel() == 624 and type(rng.get("numpy_pos")) is int
                               and isinstance(rng.get("numpy_gauss"), list) and len(rng["numpy_gauss"]) == 2):
        bad("its 'rng' entry is not the RNG state of a run")
    validation = state.get("validation") or {}
    if not isinstance(validation, dict):
        bad("its 'validation' entry is not a dict")
    best = validation.get("best_actor")
    if best is not None and not (isinstance(best, dict) and all(isinstance(v, torch.Tensor) for v in best.values())):
        bad("its best validation actor is not a state dict of tensors")


def load_resume(cfg: DictConfig, required: tuple[str, ...] = ("updates", "frames")) -> tuple[Path, dict]:
    """Read and check the checkpoint named by ``cfg.resume``; nothing is written.

    Raises:
        ConfigError: no checkpoint there, it cannot be read (one line naming the file), or
            it lacks one of `required` or holds entries of the wrong type.
    """
    from connav_rl import runlog

    ckpt = checkpoint_file(cfg.resume)
    if not ckpt.is_file():
        raise configs.ConfigError(f"resume: no checkpoint at {ckpt}")
    try:
        state = runlog.load_checkpoint(ckpt)
    except runlog.CheckpointError as err:
        raise configs.ConfigError(f"resume: {err}") from err
    _check_state(state, ckpt, required)
    return ckpt, state


def _rows_to_keep(src_dir: Path, updates: int) -> dict[str, list[dict] | None]:
    """The metrics and validation rows of `src_dir` up to update `updates` (None: no such file).

    A last line that a kill cut short is dropped; so are the rows of updates after the
    checkpoint, which the resumed run does again.

    Raises:
        ConfigError: a whole line of one of the files is not a row.
    """
    from connav_rl import runlog

    kept: dict[str, list[dict] | None] = {}
    for name in ("metrics.jsonl", VALIDATION_FILE):
        src = src_dir / name
        if not src.is_file():
            kept[name] = None
            continue
        try:
            rows = runlog.read_rows(src)
        except ValueError as err:
            raise configs.ConfigError(f"resume: {err}") from err
        if not all(type(r.get("update")) is int for r in rows):
            raise configs.ConfigError(f"resume: {src} has a row without its update number")
        kept[name] = [r for r in rows if r["update"] <= updates]
    return kept


def _write_kept_rows(kept: dict[str, list[dict] | None], src_dir: Path, dst_dir: Path, frames: int) -> None:
    """Write the rows `_rows_to_keep` chose into `dst_dir` (atomically), and the CSV logger's rows."""
    from connav_rl import runlog

    for name, rows in kept.items():
        dst = dst_dir / name
        if rows is not None:
            runlog.write_atomic(dst, "".join(runlog.json_line(r) + "\n" for r in rows))
        elif dst.is_file():
            dst.unlink()  # rows of some other run
    runlog.keep_csv_scalars(src_dir / "csv", dst_dir / "csv", frames)


def _resume_state(cfg: DictConfig, metrics_path: Path) -> dict:
    """Load the checkpoint named by ``cfg.resume`` and keep the metrics and validation rows it covers.

    The rows of updates after the checkpoint (written before a kill) are dropped: those
    updates are done again. The rows are copied when resuming into a new directory.

    Raises:
        ConfigError: no checkpoint there, it cannot be read, or `cfg` gives an option
            other than `RESUME_MAY_CHANGE` another value than the checkpoint's run had.
    """
    ckpt, state = load_resume(cfg)
    resumed_config(cfg, state.get("config", {}), cli_overrides())
    kept = _rows_to_keep(ckpt.parent, state["updates"])
    _write_kept_rows(kept, ckpt.parent, metrics_path.parent, state["frames"])
    return state


def run(cfg: DictConfig, run_dir: str | Path) -> dict:
    """Train per `cfg` (a `TrainConfig`) in `run_dir`; returns the last metrics row.

    Frames are counted in whole batches: the run stops at the first multiple of
    ``algo.frames_per_batch`` that reaches ``total_frames``.
    """
    configs.validate_train(cfg)
    state = None
    if cfg.resume:  # everything about the checkpoint is checked before any file changes
        resumed_from, state = load_resume(cfg, CHECKPOINT_KEYS)
        cfg = resumed_config(cfg, state["config"], cli_overrides())
        configs.validate_train(cfg)
        kept = _rows_to_keep(resumed_from.parent, state["updates"])
    from torchrl.collectors import Collector

    from connav_rl import policy_file, runlog
    from connav_rl.models import ModelConfig

    run_dir = Path(run_dir)
    runlog.setup_process(cfg.threads, cfg.seed)
    ckpt = run_dir / "checkpoint.pt"
    metrics_path = run_dir / "metrics.jsonl"
    validation_path = run_dir / VALIDATION_FILE
    log_file = run_dir / LOG_FILE
    env_kwargs = dict(OmegaConf.to_container(cfg.env))
    env, loss, update, expert = build(cfg)
    resolved = OmegaConf.to_container(cfg, resolve=True)
    model_cfg = ModelConfig()  # what build's make_actor(env_cfg) builds the actor with
    frames, updates, wall = 0, 0, 0.0
    logger_id = None
    # validation state: frames of the last validation, best score, its frames, updates and actor's weights
    val: dict = {"frames": 0, "score": None, "best_frames": None, "best_updates": None, "best_actor": None}

    def save_policy(path: Path, actor, at_frames: int | None, at_updates: int | None, best: bool) -> None:
        """Write `actor` (a module or its state dict) as a policy file (`connav_rl.policy_file`)."""
        provenance = {"best_validation": {SELECT_BY: val["score"], "frames": val["best_frames"],
                                          "updates": val["best_updates"]}} if best else {}
        policy_file.save_policy_file(path, actor, env.cfg, model_cfg, provenance=provenance,
                                     run={"algo": cfg.algo.name, "seed": cfg.seed, "frames": at_frames,
                                          "updates": at_updates, "config": resolved})
    if state is not None:
        try:
            loss.load_state_dict(state["loss"])
        except (RuntimeError, KeyError, ValueError) as err:
            raise configs.ConfigError(f"resume: {resumed_from} does not fit this run's networks "
                                      f"({str(err).strip().splitlines()[0]})") from err
        frames, updates, wall = state["frames"], state["updates"], state["wall_time"]
        logger_id = state.get("logger_id")
        runlog.set_rng_state(state["rng"])
        env.set_seed(cfg.seed + 1_000_003 * updates)  # fresh episodes, reproducibly
        val.update(state.get("validation") or {})
        run_dir.mkdir(parents=True, exist_ok=True)
        _write_kept_rows(kept, resumed_from.parent, run_dir, frames)
        if val["best_actor"] is not None:
            save_policy(run_dir / BEST_POLICY_FILE, val["best_actor"], val["best_frames"], val["best_updates"],
                        best=True)
        elif (run_dir / BEST_POLICY_FILE).exists():
            (run_dir / BEST_POLICY_FILE).unlink()  # written after the checkpoint, or by another run
    else:
        run_dir.mkdir(parents=True, exist_ok=True)
        for path in (metrics_path, validation_path, run_dir / BEST_POLICY_FILE):
            if path.exists():
                path.unlink()  # a re-run in the same directory starts fresh files
        runlog.keep_csv_scalars(run_dir / "csv", run_dir / "csv", -1)  # and fresh CSV logs
    runlog.write_atomic(run_dir / "config.yaml", OmegaConf.to_yaml(cfg, resolve=True))
    # every env constant of the task, so a later change of a default cannot silently change it
    runlog.write_atomic(run_dir / ENV_CONFIG_FILE, json.dumps(dataclasses.asdict(env.cfg), indent=1) + "\n")
    logger = runlog.make_logger(cfg.logger, run_dir, exp_name=f"{cfg.algo.name}_n{cfg.n_robots}_s{cfg.seed}",
                                config=resolved, run_id=logger_id)
    runlog.say(f"run directory: {run_dir.resolve()}", log_file)
    if state is not None:
        runlog.say(f"resumed from {resumed_from} at update {updates} ({frames} frames)", log_file)
    where = runlog.logger_location(logger)
    if where:
        runlog.say(where, log_file)

    def checkpoint() -> None:
        runlog.save_checkpoint(ckpt, {"loss": loss.state_dict(), "frames": frames,
                                      "updates": updates, "wall_time": wall,
                                      "rng": runlog.rng_state(), "config": resolved,
                                      "validation": val, "logger_id": runlog.logger_id(logger)})

    def validation_step() -> None:
        """Validate the current actor; keep it as `BEST_POLICY_FILE` when it beats the best."""
        t_val = time.perf_counter()
        metrics = validate(loss.actor_network, cfg.n_robots, cfg.validation, env_kwargs)
        best = val["score"] is None or metrics[SELECT_BY] > val["score"]
        if best:
            actor_state = {k: v.detach().clone() for k, v in loss.actor_network.state_dict().items()}
            val.update(score=metrics[SELECT_BY], best_frames=frames, best_updates=updates, best_actor=actor_state)
            save_policy(run_dir / BEST_POLICY_FILE, actor_state, frames, updates, best=True)
        val["frames"] = frames
        row_v = {"update": updates, "frames": frames, **metrics, "best": best,
                 "best_frames": val["best_frames"], "wall_s": time.perf_counter() - t_val}
        runlog.append_row(validation_path, row_v)
        runlog.log_metrics(logger, {f"val/{k}": v for k, v in metrics.items()}, frames)

    n_batch = cfg.algo.frames_per_batch
    remaining = max(cfg.total_frames - frames, 0)
    progress = runlog.Progress(cfg.total_frames, frames, cfg.progress, log_file=log_file)
    row: dict = {}
    if remaining:
        collector = Collector(env, loss.actor_network, frames_per_batch=n_batch,
                              total_frames=-(-remaining // n_batch) * n_batch,
                              auto_register_policy_transforms=False)
        start_wall, t0 = wall, time.perf_counter()
        prev_j_c = math.nan  # J_c of the previous batch (none before the first one of this process)
        batches = iter(collector)
        t_first = time.perf_counter()
        batch = next(batches, None)
        time_collect = time.perf_counter() - t_first
        while batch is not None:
            t_collected = time.perf_counter()
            if expert is not None:
                batch.set(("agents", "expert_action"), expert(batch.get(("agents", "observation"))))
            t_labelled = time.perf_counter()
            out = update.step(batch, fit_critics=False)
            # the policy has stepped: the next batch is on-policy already, so it is collected
            # while the critics are fitted (collect_ahead; the same batches either way)
            ahead: dict = {}
            worker = threading.Thread(target=_collect_into, args=(batches, ahead)) if cfg.collect_ahead else None
            if worker is not None:
                worker.start()
            t_fit = time.perf_counter()
            try:
                fitted = update.fit_critics(batch)
            finally:
                time_critics = time.perf_counter() - t_fit
                if worker is not None:
                    worker.join()
            if worker is None:
                _collect_into(batches, ahead)
            if "error" in ahead:
                raise ahead["error"]
            values = {**{k: float(v) for k, v in out.items()}, **fitted}
            phases = {"time_collect": time_collect, "time_expert": t_labelled - t_collected,
                      **{k: v for k, v in values.items() if k.startswith("time_")},
                      "time_critics": time_critics}
            frames += batch.numel()
            updates += 1
            wall = start_wall + time.perf_counter() - t0
            row = {"update": updates, "frames": frames, "wall_time": wall,
                   "timesteps_per_s": frames / max(wall, 1e-9)}
            row.update(phases)
            row.update(episode_metrics(batch, env.cfg.dt))
            row.update({f"train/{name}": values[k] for k, name in LOSS_METRICS.items() if k in values})
            if "train/J_c" in row:  # the measured effect of the previous update's step on J_c
                row["train/J_c_change"] = row["train/J_c"] - prev_j_c
                prev_j_c = row["train/J_c"]
            runlog.append_line(metrics_path, _json_row(row))
            if updates % cfg.logger.log_every == 0:
                runlog.log_metrics(logger, {k: v for k, v in row.items() if k != "update"}, frames)
            progress.update(batch.numel(), {k: row[k] for k in
                                            ("train/episode_reward", "train/episode_cost",
                                             "train/success_rate") if k in row})
            every = cfg.validation.every
            if every and frames // every > val["frames"] // every:
                validation_step()
            if updates % cfg.checkpoint_every == 0:
                checkpoint()
            batch, time_collect = ahead["batch"], ahead["time"]
        collector.shutdown()
    progress.close()
    if cfg.validation.every and val["frames"] != frames:
        validation_step()  # the last actor is always a candidate
    checkpoint()
    save_policy(run_dir / "policy.pt", loss.actor_network, frames, updates, best=False)
    runlog.finish_logger(logger)
    best = {} if val["score"] is None else {"best_validation": {SELECT_BY: val["score"],
                                                                "frames": val["best_frames"]}}
    runlog.say(json.dumps({"run_dir": str(run_dir), "update": updates, "frames": frames,
                           **{k: v for k, v in row.items() if not k.startswith("train/") or "rate" in k},
                           **best}), log_file)
    return row


@hydra.main(version_base="1.3", config_path=configs.CONF_DIR, config_name="config")
def main(cfg: DictConfig) -> None:
    """Hydra entry point (config errors become one line, see `configs.run_job`)."""
    configs.run_job(run, cfg)


if __name__ == "__main__":
    configs.cli(main)
