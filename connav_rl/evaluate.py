"""Evaluate a team policy on unseen maps: ``python -m connav_rl.evaluate checkpoint=<run dir>``.

One deterministic episode per map (`connav_env.evaluation.evaluate`, all maps at once in
one `VectorEnv`) and the paper's metrics (section IV-A): ``success_rate`` (the whole team
in the zone without a collision), ``connectivity_rate`` (episodes whose communication
graph stayed connected at every step), ``travel_time`` (mean duration in seconds of the
successful episodes; null when none succeeds), plus ``connected_success_rate``
(episodes that did both: success and connected throughout), ``collision_rate``,
``timeout_rate`` and ``episodes`` (one row per map: seed, outcome, steps, time,
connected, min lambda2, return). Options (Hydra overrides, typed by
`connav_rl.policy_eval.EvalConfig`):

* ``checkpoint=``: a run directory, a ``checkpoint.pt`` or ``policy.pt``; ``shipped:cpo``,
  ``shipped:trpo_bc`` or ``shipped:cpo_bc`` (the packaged seed-0 policy of that approach
  and team size; plain ``shipped`` is ``shipped:cpo_bc``), ``expert`` (the shipped expert on every
  robot), ``scripted`` (the go-to-goal controller) or ``lambda2`` (the lambda2-gradient
  connectivity controller). See `connav_rl.policies`.
* ``n_robots=``: team size (default: the run's; 4 for the built-in policies). A value
  that differs from the run's is refused.
* ``n_maps=`` (default 100), ``map_seed=`` (first seed of a fresh range of maps
  ``map_seed .. map_seed + n_maps - 1``; default: the built-in split, ``split=test``).
* ``max_cycles=``: episode length (default: the run's, else 300).
* ``out=``: the JSON path (default ``eval.json``); the summary is also printed.
* ``gif=path.gif``: also render the episode on map ``gif_map`` (default 0) of the range.
* ``threads=``: torch threads (default 1).

Besides the metrics the JSON records ``checkpoint``, ``policy`` (kind, file, algo, seed
of the run), ``algo``, ``seed``, ``n_robots``, ``n_maps``, ``split`` (null for a fresh
range), ``map_seed`` (first seed played), ``max_cycles``, ``env`` (the run's env
options), ``env_config`` (every constant of the evaluation env, e.g. the goal radius),
``wall_time_s`` (the episodes) and ``command``. Paths in it (``checkpoint``, ``policy.file``,
``command``) hold no absolute path of the machine where one can be avoided: package data is
``connav_rl/data/<file>``, a path below the working directory is relative to it
(`connav_rl.provenance`). An unknown option, a value of
the wrong type or out of range, an unknown checkpoint or a team size that does not match
it stops the command at start, in one line, with exit status 1.
"""

from __future__ import annotations

import hydra
from omegaconf import DictConfig

from connav_rl import cli, policy_eval, schema

policy_eval.register()


@hydra.main(version_base="1.3", config_path=schema.CONF_DIR, config_name="evaluate")
def main(cfg: DictConfig) -> None:
    """Hydra entry point (config errors become one line, see `connav_rl.cli.run_job`)."""
    cli.run_job(policy_eval.run, cfg)


if __name__ == "__main__":
    cli.cli(main)
