"""experiments/ship_policies.py: the training command it records for a shipped policy."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from connav_rl import schema

SCRIPT = Path(__file__).resolve().parents[2] / "experiments" / "ship_policies.py"


@pytest.fixture(scope="module")
def sp():
    spec = importlib.util.spec_from_file_location("ship_policies", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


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
])
def test_the_recorded_command_composes_the_run_config_again(sp, overrides):
    config = _resolved(*overrides)
    command = sp.train_command(config, "results/runs")
    run = f"{config['algo']['name']}_n{config['n_robots']}_s{config['seed']}"
    assert command.startswith(f"python -m connav_rl.train algo={config['algo']['name']} ")
    assert command.endswith(f"hydra.run.dir=results/runs/{run}")
    args = [a for a in command.split()[3:] if not a.startswith("hydra.")]
    assert _learned(_resolved(*args), sp) == _learned(config, sp)


def test_a_run_older_than_the_warm_start_gets_it_turned_off(sp):
    config = _resolved("algo=cpo_bc", "n_robots=3", "algo.lambda_e=1.0", "algo.cost_limit=0.1")
    del config["algo"]["bc_pretrain"]  # a config written before the option: no warm start
    args = sp.train_command(config, "results/runs").split()[3:]
    assert {"algo.bc_pretrain.rounds=0", "algo.lambda_e=1.0", "algo.cost_limit=0.1"} <= set(args)
    assert _resolved(*[a for a in args if not a.startswith("hydra.")])["algo"]["bc_pretrain"]["rounds"] == 0
