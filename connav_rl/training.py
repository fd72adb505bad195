"""Training of the shared team policy, Algorithm 1 of the paper: the library of ``python -m connav_rl.train``.

`run` trains per a `connav_rl.schema.TrainConfig` in a run directory: a `Collector`
gathers ``algo.frames_per_batch`` team timesteps from the env, the frozen expert labels
every robot's observation with pi_E(o~) for the BC term, and `CPOUpdate.step` takes one
CPO / TRPO step and fits both critics by L-BFGS (the critics while the next batch is
collected, ``collect_ahead``). `build` makes the env, the loss module, its update and the
expert; `validate` plays the deterministic policy on the validation maps (model
selection: `BEST_POLICY_FILE`, by `SELECT_BY`); `episode_metrics` gives the paper's
metrics of the episodes that ended in a batch. The run directory's files and the metrics
rows are described with the command, `connav_rl.train`.

Checkpoints are written atomically (`connav_rl.runlog.save_checkpoint`) every
``checkpoint_every`` updates and at the end: actor and both critics, the update and frame
counters, the wall time, the torch and numpy RNG states, the validation state (best actor
and score), the resolved config, the logger's run id (a resumed run continues the same
wandb run at the global step ``frames``) and the J_c window of ``algo.cost_window``;
everything in them loads with ``torch.load(weights_only=True)``. There is no optimiser state to keep: the step is a
trust-region solve and each critic fit builds a fresh L-BFGS. Resuming from one (its
checks, the resumed config, the rows it keeps) is `connav_rl.resume`.
"""

from __future__ import annotations

import dataclasses
import json
import math
import threading
import time
from collections import deque
from pathlib import Path
from typing import TYPE_CHECKING

from omegaconf import DictConfig, OmegaConf

from connav_rl import schema
from connav_rl.resume import VALIDATION_FILE, cli_overrides, load_resume, resumed_config, rows_to_keep, write_kept_rows

if TYPE_CHECKING:
    from collections.abc import Sequence

    from tensordict import TensorDict

    from connav_rl.envs import ConnavEnv
    from connav_rl.objectives.cpo import CPOLoss
    from connav_rl.objectives.cpo_update import CPOUpdate

# torch, torchrl and the simulator are imported where they are used, so that a config
# error is reported before the seconds that importing them takes.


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


def faded_lambda_e(lambda_e: float, fade_frames: int, frames: int) -> float:
    """The BC weight of Eq. (10) after ``frames`` team timesteps under ``algo.lambda_e_fade``.

    Args:
        lambda_e: the configured weight ``algo.lambda_e``.
        fade_frames: ``algo.lambda_e_fade``; 0 keeps ``lambda_e`` constant, as the paper does.
        frames: team timesteps trained before this update.

    Returns:
        ``lambda_e * max(0, 1 - frames / fade_frames)``, a linear fade to 0 (experimental).
    """
    if fade_frames <= 0:
        return lambda_e
    return lambda_e * max(0.0, 1.0 - frames / fade_frames)


def pooled_cost(window: Sequence[tuple[float, float]]) -> float:
    """J_c of the batches in `window` taken as one batch (``algo.cost_window``, experimental).

    Args:
        window: ``(J_c, n)`` per batch: its J_c in the constraint's units and the
            normaliser of that estimate (team timesteps per step, episodes per episode),
            both from `CPOLoss.cost_stats`.

    Returns:
        ``sum_i n_i J_i / sum_i n_i``: the mean cost of all the window's team timesteps
        (per step) or of all its episodes (per episode).
    """
    total = sum(n for _, n in window)
    if not window or total <= 0:
        raise ValueError(f"window: needs a batch with a positive normaliser, got {list(window)}")
    return sum(j * n for j, n in window) / total


def critic_data_state(data: Sequence[TensorDict]) -> list[dict]:
    """The critics' fit data of ``algo.critic_batches`` as a checkpoint holds it.

    Args:
        data: the kept batches, oldest first, each ``[num_envs, T]`` with its critics'
            inputs and targets.

    Returns:
        Per batch, ``{"batch_size": [num_envs, T], "tensors": TensorDict.to_dict()}``, plain
        nested dicts of tensors that a weights-only load reads back (`critic_data_from_state`).
    """
    return [{"batch_size": list(td.batch_size), "tensors": td.to_dict()} for td in data]


def critic_data_from_state(state: Sequence[dict]) -> list[TensorDict]:
    """The batches that `critic_data_state` wrote, oldest first."""
    from tensordict import TensorDict

    return [TensorDict.from_dict(row["tensors"], batch_size=row["batch_size"]) for row in state]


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
        raise schema.ConfigError(f"env: {err}") from err
    env_cfg = env.cfg  # the env's constants (beams, lidar range, ...) shape the networks
    algo = cfg.algo
    loss = CPOLoss.from_config(make_actor(env_cfg), make_critic(env_cfg, "state_value"),
                               make_critic(env_cfg, "cost_value"), algo)
    loss.set_keys(**CONNAV_KEYS)
    update = CPOUpdate.from_config(loss, algo)
    expert = None
    if algo.lambda_e > 0 and cfg.expert == "scripted":  # experimental, not the paper's pi_E
        from connav_rl.expert import ControllerTeacher

        expert = ControllerTeacher(env_cfg)
    elif algo.lambda_e > 0:
        try:
            expert = load_expert(None if cfg.expert == "shipped" else cfg.expert, env_cfg)
        except FileNotFoundError as err:
            raise schema.ConfigError(
               f"expert: {err} (algo {algo.name} needs the BC expert; pass expert=<path to "
               f"expert.pt>, made by python -m connav_rl.train_expert)") from err
    return env, loss, update, expert


ENV_CONFIG_FILE = "env_config.json"
"""The run directory's record of the full `connav_env.EnvConfig` the run trained on."""

CHECKPOINT_KEYS = ("loss", "frames", "updates", "wall_time", "rng", "config")
"""Entries every training checkpoint holds (``validation``, ``logger_id`` and ``cost_window``
may be missing)."""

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
                "action_speed": "action_speed", "expert_speed": "expert_speed", "bc_share": "bc_share",
                "predicted_kl": "predicted_kl", "ev_critic": "ev_critic",
                "ev_cost_critic": "ev_cost_critic", "J_c_window": "J_c_window"}
"""`CPOUpdate.step` outputs logged as ``train/<name>``. ``train/J_c`` is the batch's own
estimate of J_c (`CPOLoss.cost_stats`); with ``algo.cost_window`` > 1, ``train/J_c_window``
is the pooled J_c of the window that the CPO step used instead (and ``constraint_violation``
is that minus d). ``train/episode_cost`` is the mean cost of the episodes that ended."""



BEST_POLICY_FILE = "policy_best.pt"
"""The run directory's actor of the best validation (a policy file like ``policy.pt``; its
``provenance`` holds ``best_validation``: the score, frames and updates)."""

SELECT_BY = "connected_success_rate"
"""The validation metric `policy_best.pt` maximises: success and connectivity in one episode."""

VALIDATION_METRICS = ("success_rate", "connectivity_rate", "connected_success_rate", "travel_time",
                      "collision_rate", "timeout_rate", "disconnected_step_rate")
"""Metrics of `connav_env.evaluation.evaluate` kept in a validation row."""


PRETRAIN_FILE = "bc_pretrain.json"
"""The run directory's record of the DAgger warm start (`connav_rl.bc_pretrain.pretrain`'s rounds)."""


def pretrain_run(cfg: DictConfig, env, actor, expert, path: Path, log_file: Path) -> list[dict]:
    """The DAgger warm start of a fresh run (``algo.bc_pretrain``); its rounds go to `path` and the log.

    Its team timesteps (``rounds x frames``) are not counted in the run's ``frames``. The
    teacher is `expert` (the run's BC expert) or the controller ``algo.bc_pretrain.teacher``
    names.
    """
    from connav_rl import runlog
    from connav_rl.bc_pretrain import BCPretrainConfig, pretrain
    from connav_rl.expert import ControllerTeacher
    from connav_rl.policies import CONTROLLERS

    config = BCPretrainConfig(**OmegaConf.to_container(cfg.algo.bc_pretrain))
    if config.teacher != "expert":
        expert = ControllerTeacher(env.cfg, CONTROLLERS[config.teacher])
    records = pretrain(actor, expert, env, config, say=lambda line: runlog.say(line, log_file))
    runlog.write_atomic(path, json.dumps({"config": dataclasses.asdict(config), "rounds": records},
                                         indent=1) + "\n")
    return records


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
        validation: a `schema.ValidationConfig` (``n_maps``, ``map_seed``).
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


def run(cfg: DictConfig, run_dir: str | Path) -> dict:
    """Train per `cfg` (a `TrainConfig`) in `run_dir`; returns the last metrics row.

    Frames are counted in whole batches: the run stops at the first multiple of
    ``algo.frames_per_batch`` that reaches ``total_frames``.
    """
    schema.validate_train(cfg)
    state = None
    if cfg.resume:  # everything about the checkpoint is checked before any file changes
        resumed_from, state = load_resume(cfg, CHECKPOINT_KEYS)
        cfg = resumed_config(cfg, state["config"], cli_overrides())
        schema.validate_train(cfg)
        kept = rows_to_keep(resumed_from.parent, state["updates"])
    import torch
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
    # (J_c, normaliser) of the last algo.cost_window batches, oldest first (pooled_cost)
    cost_window: deque[tuple[float, float]] = deque(maxlen=cfg.algo.cost_window)
    pool_cost = cfg.algo.cost_window > 1 and loss.cost_critic_network is not None
    # inputs and targets of the last algo.critic_batches batches, the critics' fit data (experimental)
    critic_data: deque = deque(maxlen=cfg.algo.critic_batches)
    critic_keys = {key for _, net, _, target in update._critics() for key in (*net.in_keys, target)}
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
            raise schema.ConfigError(f"resume: {resumed_from} does not fit this run's networks "
                                     f"({str(err).strip().splitlines()[0]})") from err
        frames, updates, wall = state["frames"], state["updates"], state["wall_time"]
        logger_id = state.get("logger_id")
        cost_window.extend(tuple(pair) for pair in state.get("cost_window", []))
        critic_data.extend(critic_data_from_state(state.get("critic_data", [])))
        runlog.set_rng_state(state["rng"])
        env.set_seed(cfg.seed + 1_000_003 * updates)  # fresh episodes, reproducibly
        val.update(state.get("validation") or {})
        run_dir.mkdir(parents=True, exist_ok=True)
        write_kept_rows(kept, resumed_from.parent, run_dir, frames)
        if val["best_actor"] is not None:
            save_policy(run_dir / BEST_POLICY_FILE, val["best_actor"], val["best_frames"], val["best_updates"],
                        best=True)
        elif (run_dir / BEST_POLICY_FILE).exists():
            (run_dir / BEST_POLICY_FILE).unlink()  # written after the checkpoint, or by another run
    else:
        run_dir.mkdir(parents=True, exist_ok=True)
        for path in (metrics_path, validation_path, run_dir / BEST_POLICY_FILE, run_dir / PRETRAIN_FILE):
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
                                      "validation": val, "logger_id": runlog.logger_id(logger),
                                      "cost_window": [list(pair) for pair in cost_window],
                                      "critic_data": critic_data_state(critic_data)})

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

    if state is None and cfg.algo.bc_pretrain.rounds:
        pretrain_run(cfg, env, loss.actor_network, expert, run_dir / PRETRAIN_FILE, log_file)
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
            if cfg.algo.lambda_e_fade:
                loss.lambda_e = faded_lambda_e(cfg.algo.lambda_e, cfg.algo.lambda_e_fade, frames)
            pooled = None
            if pool_cost:
                stats = loss.cost_stats(batch)
                cost_window.append((stats.episode_cost, stats.normaliser))
                pooled = pooled_cost(cost_window)
            out = update.step(batch, episode_cost=pooled, fit_critics=False)
            # the policy has stepped: the next batch is on-policy already, so it is collected
            # while the critics are fitted (collect_ahead; the same batches either way)
            ahead: dict = {}
            worker = threading.Thread(target=_collect_into, args=(batches, ahead)) if cfg.collect_ahead else None
            if worker is not None:
                worker.start()
            t_fit = time.perf_counter()
            try:
                if critic_data.maxlen > 1:
                    critic_data.append(batch.select(*critic_keys, strict=True))
                    fitted = update.fit_critics(torch.cat(list(critic_data), 0))
                else:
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
            if pooled is not None:  # train/J_c stays the batch's own estimate
                values["J_c_window"], values["episode_cost"] = pooled, stats.episode_cost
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
            if cfg.algo.lambda_e_fade:
                row["train/lambda_e"] = loss.lambda_e  # the BC weight this update used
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

