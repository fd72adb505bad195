"""The DAgger warm start (`connav_rl.bc_pretrain`): Eq. (9)'s error, the fit, the rounds, the options."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from connav_env.config import EnvConfig
from connav_rl import schema, training
from connav_rl.bc_pretrain import BCPretrainConfig, fit_mean, pretrain
from connav_rl.envs import ConnavEnv
from connav_rl.expert import ControllerTeacher, ExpertNet, save_expert
from connav_rl.models import make_actor
from connav_rl.objectives.cpo import bc_error

TINY = ["num_envs=2", "algo.frames_per_batch=64", "algo.critic_iters=2", "algo.cg_iters=3",
        "env.max_cycles=20", "threads=1", "validation.every=0", "logger=none", "progress=false"]
OFF = "algo.bc_pretrain.rounds=0"
"""Algorithm 1 from a fresh actor (the warm start is on by default)."""


def _compose(*overrides: str):
    schema.register()
    with initialize_config_dir(config_dir=schema.CONF_DIR, version_base="1.3"):
        return compose("config", overrides=list(overrides))


def test_bc_error_is_the_squared_distance_of_eq_9():
    expert = torch.tensor([[0.3, -0.4], [0.0, 0.0], [0.5, 0.5]])
    action = torch.tensor([[0.0, 0.0], [0.1, 0.2], [0.5, 0.5]])
    # by hand: 0.09 + 0.16, 0.01 + 0.04, 0
    torch.testing.assert_close(bc_error(expert, action), torch.tensor([0.25, 0.05, 0.0]))


def test_fit_mean_fits_a_network_to_a_known_target(one_torch_thread):
    gen = torch.Generator().manual_seed(0)
    obs = torch.randn(512, 6, generator=gen)
    labels = torch.stack([obs[:, 0] * 0.5, -obs[:, 1] * 0.3], dim=-1)  # a linear target
    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(6, 32), torch.nn.Tanh(), torch.nn.Linear(32, 2))
    with torch.no_grad():
        before = bc_error(labels, net(obs)).mean().item()
    last = fit_mean(net, obs, labels, epochs=40, lr=1e-2, minibatch=64, generator=gen)
    with torch.no_grad():
        after = bc_error(labels, net(obs)).mean().item()
    assert after < before / 20  # 0.19 -> below 0.01
    assert abs(last - after) < 0.5 * before  # the reported loss is that of the data set


def test_pretrain_rounds_move_the_mean_towards_the_expert(tmp_path, one_torch_thread):
    torch.manual_seed(0)
    env = ConnavEnv(2, seed=0, n_robots=3, max_cycles=20)
    expert = ControllerTeacher(env.cfg)  # a teacher that drives at speed, without trained weights
    actor = make_actor(env.cfg)
    log_std_before = [p.clone() for n, p in actor.named_parameters() if "scale" in n]
    lines: list[str] = []
    records = pretrain(actor, expert, env, BCPretrainConfig(rounds=2, frames=64, epochs=30, lr=3e-3,
                                                            minibatch=64), say=lines.append)
    assert [r["round"] for r in records] == [0, 1] and len(lines) == 2
    assert [r["samples"] for r in records] == [64 * 3, 2 * 64 * 3]  # aggregated over the rounds
    first = records[0]
    # round 0 is scored before its fit: the initial mean is near rest, so its error is about
    # the expert's squared speed; the fit brings it well below
    assert first["student_speed"] < 0.1 * first["expert_speed"]
    assert first["fit_bc_mse"] < 0.3 * first["onpolicy_bc_mse"]
    # on the states the student itself reaches in round 1 the expert's labels are fitted too
    assert records[1]["onpolicy_bc_mse"] < first["onpolicy_bc_mse"]
    log_std_after = [p for n, p in actor.named_parameters() if "scale" in n]
    assert log_std_before and all(torch.equal(a, b) for a, b in zip(log_std_before, log_std_after))


def test_a_run_with_the_warm_start_records_its_rounds(tmp_path):
    expert = tmp_path / "expert.pt"
    torch.manual_seed(0)
    save_expert(ExpertNet(EnvConfig(n_robots=1)), expert)
    cfg = _compose("algo=cpo_bc", f"expert={expert}", *TINY, "total_frames=64",
                   "algo.bc_pretrain.rounds=2", "algo.bc_pretrain.frames=64", "algo.bc_pretrain.epochs=1")
    row = training.run(cfg, tmp_path / "run")
    assert row["frames"] == 64  # the warm start's timesteps are not counted in the run's frames
    record = json.loads((tmp_path / "run" / training.PRETRAIN_FILE).read_text())
    assert record["config"]["rounds"] == 2 and [r["round"] for r in record["rounds"]] == [0, 1]
    assert (tmp_path / "run" / "train.log").read_text().count("bc_pretrain round=") == 2
    # a run without it in the same directory leaves no stale record
    cfg = _compose("algo=cpo_bc", f"expert={expert}", *TINY, "total_frames=64", OFF)
    training.run(cfg, tmp_path / "run")
    assert not (tmp_path / "run" / training.PRETRAIN_FILE).exists()


@pytest.mark.parametrize(("overrides", "message"), [
    (["algo.bc_pretrain.rounds=-1"], r"^algo\.bc_pretrain\.rounds must be >= 0"),
    (["algo.bc_pretrain.epochs=0"], r"^algo\.bc_pretrain\.epochs must be > 0"),
    (["algo.bc_pretrain.lr=0"], r"^algo\.bc_pretrain\.lr must be > 0"),
    (["algo.bc_pretrain.rounds=2", "algo.bc_pretrain.frames=100"],
     r"^algo\.bc_pretrain\.frames must be a multiple of num_envs \(16\)"),
    (["algo=cpo", "algo.bc_pretrain.rounds=2", "algo.bc_pretrain.teacher=expert"],
     r"^algo\.bc_pretrain\.rounds=2 needs the BC expert"),
    (["algo.bc_pretrain.teacher=sac"], r"^algo\.bc_pretrain\.teacher must be one of expert, scripted, lambda2, "
                                        r"got 'sac'"),
])
def test_bad_warm_start_options_are_named(overrides, message):
    with pytest.raises(schema.ConfigError, match=message):
        schema.validate_train(_compose(*overrides))


def test_the_warm_start_off_does_not_constrain_num_envs():
    schema.validate_train(_compose("num_envs=12", "algo.frames_per_batch=2040", OFF))  # 16384 % 12 != 0
    with pytest.raises(schema.ConfigError, match=r"^algo\.bc_pretrain\.frames must be a multiple of num_envs \(12\)"):
        schema.validate_train(_compose("num_envs=12", "algo.frames_per_batch=2040"))  # on by default


def test_a_scripted_teacher_drives_and_labels_the_warm_start(tmp_path, monkeypatch):
    import connav_rl.bc_pretrain as bc_pretrain
    from connav_env.controllers import lambda2_controller
    from connav_rl.policies import CONTROLLERS

    assert bc_pretrain.TEACHERS == ("expert", *CONTROLLERS)  # every controller keyword is a teacher
    seen = []
    real = bc_pretrain.pretrain

    def spy(actor, teacher, env, config, say=None):
        seen.append(teacher)
        return real(actor, teacher, env, config, say)

    monkeypatch.setattr(bc_pretrain, "pretrain", spy)
    # algo=cpo loads no BC expert: a scripted teacher needs none
    cfg = _compose("algo=cpo", *TINY, "total_frames=64", "algo.bc_pretrain.rounds=1",
                   "algo.bc_pretrain.frames=64", "algo.bc_pretrain.epochs=1", "algo.bc_pretrain.teacher=lambda2")
    schema.validate_train(cfg)
    training.run(cfg, tmp_path / "run")
    (teacher,) = seen
    assert isinstance(teacher, ControllerTeacher) and teacher.act is lambda2_controller
    env = ConnavEnv(2, seed=3, n_robots=cfg.n_robots, max_cycles=20)
    obs = env.reset().get(("agents", "observation"))  # [2, N, D]
    np.testing.assert_allclose(teacher(obs).numpy(), lambda2_controller(obs.numpy(), env.cfg), rtol=1e-6, atol=1e-7)
    record = json.loads((tmp_path / "run" / training.PRETRAIN_FILE).read_text())
    assert record["config"]["teacher"] == "lambda2"
    with pytest.raises(ValueError, match="^controller must be one of go_to_goal, lambda2_controller, got 'lambda2'"):
        ControllerTeacher(env.cfg, "lambda2")  # the keyword is not the function's name


@pytest.mark.parametrize("algo", ["cpo", "trpo_bc", "cpo_bc", "trpo_lag_bc"])
def test_every_algo_starts_from_the_lambda2_warm_start_with_d_002(algo):
    """The training defaults (README, "Deviations"): one warm start and one d for every approach."""
    cfg = _compose(f"algo={algo}")
    schema.validate_train(cfg)
    assert (cfg.algo.bc_pretrain.rounds, cfg.algo.bc_pretrain.epochs, cfg.algo.bc_pretrain.teacher) == (4, 5, "lambda2")
    assert cfg.algo.cost_limit == 0.02
    assert cfg.algo.lambda_e == (0.0 if algo == "cpo" else 0.1)  # Table II's lambda_e


def test_the_three_approaches_differ_only_in_their_switch():
    """Section IV-A: CPO is CPO+BC with lambda_e = 0, TRPO+BC is CPO+BC without the constraint."""
    full = {a: OmegaConf.to_container(_compose(f"algo={a}").algo) for a in ("cpo", "trpo_bc", "cpo_bc")}
    differ = {a: {k for k in full["cpo_bc"] if full[a][k] != full["cpo_bc"][k]} for a in ("cpo", "trpo_bc")}
    assert differ == {"cpo": {"name", "lambda_e"}, "trpo_bc": {"name", "constrained"}}
