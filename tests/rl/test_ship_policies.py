"""experiments/ship_policies.py: the training command it records for a shipped policy."""

from __future__ import annotations

import json
import re

import pytest
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from connav_rl import schema


@pytest.fixture(scope="module")
def sp(experiment_script):
    return experiment_script("ship_policies")


def _resolved(*overrides: str) -> dict:
    schema.register()
    with initialize_config_dir(config_dir=schema.CONF_DIR, version_base="1.3"):
        return OmegaConf.to_container(compose("config", overrides=list(overrides)), resolve=True)


def _learned(config: dict, sp) -> dict:
    """The options that shape what a run learns (those the command must reproduce)."""
    return {k: v for k, v in sp._flat(config).items()
            if not any(k == r or k.startswith(r + ".") for r in sp.RUN_ONLY)}


@pytest.mark.parametrize("overrides", [
    ["algo=cpo_bc", "n_robots=3", "seed=2", "total_frames=4096"],
    ["algo=trpo_bc", "n_robots=5", "seed=1", "total_frames=8192", "algo.cost_limit=0.1", "algo.lambda_e=1.0",
     "algo.bc_pretrain.rounds=0", "expert=scripted", "algo.gamma_c=0.95", "env.max_cycles=200"],
    ["algo=cpo", "n_robots=4", "seed=0", "total_frames=2048", "+env.goal_radius=1.2"],  # an option beyond the schema
])
def test_the_recorded_command_composes_the_run_config_again(sp, overrides):
    config = _resolved(*overrides)
    command = sp.train_command(config, "results/runs")
    run = f"{config['algo']['name']}_n{config['n_robots']}_s{config['seed']}"
    assert command.startswith(f"python -m connav_rl.train algo={config['algo']['name']} ")
    assert command.endswith(f"hydra.run.dir=results/runs/{run}")
    args = [a for a in command.split()[3:] if not a.startswith("hydra.")]
    again = _resolved(*args)
    assert _learned(again, sp) == _learned(config, sp)
    assert [again[k] for k in ("n_robots", "seed", "total_frames")] == [config[k] for k in ("n_robots", "seed",
                                                                                          "total_frames")]
    assert len(args) == len(set(a.split("=")[0] for a in args))  # each option once


def test_a_run_older_than_the_warm_start_gets_it_turned_off(sp):
    config = _resolved("algo=cpo_bc", "n_robots=3", "algo.lambda_e=1.0", "algo.cost_limit=0.1")
    del config["algo"]["bc_pretrain"]  # a config written before the option: no warm start
    args = sp.train_command(config, "results/runs").split()[3:]
    assert {"algo.bc_pretrain.rounds=0", "algo.lambda_e=1.0", "algo.cost_limit=0.1"} <= set(args)
    assert _resolved(*[a for a in args if not a.startswith("hydra.")])["algo"]["bc_pretrain"]["rounds"] == 0


@pytest.mark.parametrize(("policy", "weights", "evaluation", "namesake"), [
    ("final", "policy.pt", "cpo_bc_n3_s0.json", "runs_old/cpo_bc_n3_s0"),
    ("best", "policy_best.pt", "best/cpo_bc_n3_s0.json", "runs_old/cpo_bc_n3_s0/policy_best.pt"),
])
def test_a_namesakes_evaluation_is_refused(sp, tmp_path, monkeypatch, policy, weights, evaluation, namesake):
    """Run names repeat across folders: the evaluation must be of this run's own weights."""
    monkeypatch.setattr(sp, "ROOT", tmp_path)
    run = tmp_path / "runs_new" / "cpo_bc_n3_s0"
    run.mkdir(parents=True)
    for name in ("policy_best.pt", "policy.pt", "env_config.json", "validation.jsonl", "metrics.jsonl"):
        (run / name).write_text("{}\n")
    (run / "config.yaml").write_text("algo: {name: cpo_bc}\n")
    (tmp_path / "eval" / "best").mkdir(parents=True)
    (tmp_path / "eval" / evaluation).write_text(json.dumps({"checkpoint": namesake}))
    with pytest.raises(SystemExit, match=re.escape(f"evaluated {namesake}, not runs_new/cpo_bc_n3_s0/{weights}")):
        sp.ship("cpo_bc", 3, 0, policy, data_dir=tmp_path, runs_dir="runs_new", eval_dir="eval")
