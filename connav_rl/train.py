"""Train the shared team policy: ``python -m connav_rl.train algo=cpo_bc n_robots=4``.

Algorithm 1 of the paper on TorchRL: a `Collector` gathers ``algo.frames_per_batch``
team timesteps (Table II: N_batch = 2048) from `ConnavEnv` (the 100 training maps by
default), the frozen expert labels every robot's observation with pi_E(o~) for the BC
term (``algo.lambda_e > 0``), and `CPOUpdate.step` takes one CPO / TRPO step and fits
both critics by L-BFGS (`connav_rl.training`). ``algo`` is ``cpo``, ``trpo_bc`` or
``cpo_bc`` (``conf/algo/``); the options are the typed `connav_rl.schema.TrainConfig`
(``conf/config.yaml``).

The run directory (``runs/<algo>_n<N>_s<seed>/<time>`` or a multirun subdir) holds:
``config.yaml`` (resolved), ``metrics.jsonl`` (one row per update: frames, average
episode reward and cost, success / connectivity rates, travel time, KL, CPO case, BC
loss, timesteps per second; ``train/J_c`` is the batch's estimate of the constraint value,
the one the CPO step used unless ``algo.cost_window`` > 1 pools it with the previous batches'
as ``train/J_c_window``), ``checkpoint.pt`` and ``policy.pt`` (the final actor as a policy
file, `connav_rl.policy_file`: weights, env constants, model sizes and the run's config),
and with ``algo.bc_pretrain.rounds > 0`` ``bc_pretrain.json`` (the warm start's rounds,
`connav_rl.bc_pretrain.pretrain`).

Per update, the constraint's log (``train/*``): ``J_c`` (in the units of
``algo.cost_units``; the limit d is ``algo.cost_limit``), ``constraint_violation`` (c, the
step's: from ``J_c_window`` where it is logged),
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
``wall_s`` in ``validation.jsonl``). Each row also holds the seconds of that batch's
phases: ``time_collect`` (the collector's rollout), ``time_expert`` (the BC labels) and
`CPOUpdate.step`'s ``time_advantages``, ``time_gradients``, ``time_cpo_step``,
``time_line_search`` and ``time_critics``.

Checkpoints (``checkpoint.pt``) are written atomically every ``checkpoint_every`` updates
and at the end (what they hold: `connav_rl.training`).

Resume: ``python -m connav_rl.train resume=<run dir or checkpoint.pt>`` continues from
the last checkpoint in the checkpoint's own run directory (``hydra.run.dir=`` picks
another; the rows up to the checkpoint are then copied there), with the run's options
taken from the checkpoint. Only ``total_frames``, ``checkpoint_every``, ``progress``,
``threads``, ``collect_ahead``, ``logger.*`` and ``validation.every`` may be given anew
(`connav_rl.resume.RESUME_MAY_CHANGE`); any other option given on the command line must
keep the run's value, or the resume is refused. The updates after the checkpoint are done
again (their rows dropped), so none is lost or repeated; a checkpoint that cannot be read
is refused in one line naming the file, before any file of the run changes
(`connav_rl.resume`).

The run prints its directory (and where the logger writes) at the start, progress lines
(a bar on a terminal) and a JSON summary at the end; the plain progress lines and the
summary also go to the run directory's ``train.log``.
Config errors (a wrong key, type, algo or range) stop the run before any work, in one
line (`connav_rl.cli.cli`).
"""

from __future__ import annotations

import hydra
from omegaconf import DictConfig

from connav_rl import cli, schema, training

schema.register()


@hydra.main(version_base="1.3", config_path=schema.CONF_DIR, config_name="config")
def main(cfg: DictConfig) -> None:
    """Hydra entry point (config errors become one line, see `connav_rl.cli.run_job`)."""
    cli.run_job(training.run, cfg)


if __name__ == "__main__":
    cli.cli(main)
