"""Load a finished training run (policy and both critics) for the diagnostics of this directory."""

from __future__ import annotations

from pathlib import Path


def load_run(run: str | Path, seed_offset: int, num_envs: int | None = None):
    """The config, env, loss module and expert of a run, from its ``checkpoint.pt``.

    Sets one torch thread first (`connav_rl.runlog.set_threads`) and seeds the process with
    the run's seed plus ``seed_offset``, so that each diagnostic draws its own fresh batches.
    Options added after the run was made take the value the run had
    (`connav_rl.resume.recorded_config`).

    Args:
        run: the run directory (``config.yaml`` and ``checkpoint.pt``).
        seed_offset: added to the run's seed.
        num_envs: parallel maps per batch instead of the run's.

    Returns:
        ``(cfg, env, loss, update, expert)`` as `connav_rl.training.build` makes them, with the
        trained weights loaded into ``loss``; ``expert`` is None for plain CPO.
    """
    from connav_rl import runlog

    runlog.set_threads(1)
    from omegaconf import OmegaConf

    from connav_rl.resume import recorded_config
    from connav_rl.training import build

    run = Path(run)
    cfg = OmegaConf.create(recorded_config(OmegaConf.to_container(OmegaConf.load(run / "config.yaml"))))
    if num_envs is not None:
        cfg.num_envs = num_envs
    runlog.setup_process(1, cfg.seed + seed_offset)
    env, loss, update, expert = build(cfg)
    loss.load_state_dict(runlog.load_checkpoint(run / "checkpoint.pt")["loss"])
    return cfg, env, loss, update, expert


def fresh_batches(cfg, env, loss, n_batches: int) -> list:
    """``n_batches`` batches of the run's policy (its ``frames_per_batch`` each), with targets.

    Returns:
        TensorDicts ``[num_envs, T]`` with advantages and the Eq. (11) targets of both critics
        (`CPOLoss.compute_advantages` with the run's critics).
    """
    from torchrl.collectors import Collector

    fpb = cfg.algo.frames_per_batch
    collector = Collector(env, loss.actor_network, frames_per_batch=fpb, total_frames=fpb * n_batches,
                          auto_register_policy_transforms=False)
    batches = [loss.compute_advantages(b).clone() for b in collector]
    collector.shutdown()
    return batches


def fit_and_held_out(cfg, env, loss, n_batches: int, held_out: int):
    """``n_batches`` fresh batches (`fresh_batches`), split into those to fit on and those to test on.

    Returns:
        ``(fit, held)``: the first ``n_batches - held_out`` batches and the last ``held_out``,
        each one TensorDict ``[B, T]`` of the batches' env streams concatenated.
    """
    import torch

    if not 1 <= held_out < n_batches:
        raise ValueError(f"held_out must be in 1..{n_batches - 1} (n_batches = {n_batches}), got {held_out}")
    batches = fresh_batches(cfg, env, loss, n_batches)
    n_fit = sum(b.shape[0] for b in batches[:-held_out])
    td = torch.cat(batches, 0)
    return td[:n_fit], td[n_fit:]


def centred_explained_variance(prediction, target) -> float:
    """``1 - Var(target - prediction) / Var(target)`` over all entries (OpenAI baselines' definition).

    A constant offset of the prediction is not counted as error, unlike the R^2 of
    `connav_rl.objectives.cpo_update.explained_variance` (the training log's ``ev_*``).
    """
    return float(1 - (target - prediction).var() / target.var())


def batch_gradients(loss, update, prepared):
    """``(g, b)`` ``[P]``: the reward-objective and cost-surrogate gradients of a prepared batch.

    Summed over `CPOUpdate.row_chunks` of the whole batch, as the update computes them (without
    the halves of the cross-fitted dual).
    """
    import torch

    from connav_rl.objectives.cpo_update import flat_params
    from connav_rl.objectives.trust_region import flat_grad

    params = loss.actor_params
    g = torch.zeros_like(flat_params(params))
    b = torch.zeros_like(g)
    for rows in update.row_chunks(prepared):
        dist, _ = loss.dist_pair(prepared.td[rows])
        surr = loss.surrogates(dist, prepared, rows)
        g += flat_grad(surr["objective"], params, retain_graph=True)
        b += flat_grad(surr["cost_surrogate"], params)
    return g, b
