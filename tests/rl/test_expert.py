"""The SAC expert: training smoke run, resume, the shipped weights, shapes, determinism."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir

from connav_env.config import EnvConfig, obs_layout
from connav_rl import schema
from connav_rl.expert import ExpertNet, expert_view, load_expert, save_expert, shipped_path
from connav_rl.expert_training import run


def _cfg(*overrides):
    schema.register()
    with initialize_config_dir(config_dir=schema.CONF_DIR, version_base="1.3"):
        return compose("expert", overrides=list(overrides))


TINY = ("total_frames=1024", "num_envs=8", "frames_per_batch=256", "init_random_frames=256",
        "updates_per_batch=2", "batch_size=64", "buffer_size=4096", "eval_every=512",
        "eval_maps=3", "checkpoint_every=2", "logger=csv", "max_cycles=50")


def test_training_smoke_run_writes_weights_and_metadata(tmp_path):
    meta = run(_cfg(*TINY), tmp_path)
    assert meta["frames"] == 1024 and meta["updates"] > 0
    assert (tmp_path / "expert.pt").is_file() and (tmp_path / "checkpoint.pt").is_file()
    saved = json.loads((tmp_path / "expert.json").read_text())
    assert set(saved["test_split_evaluation"]) >= {"success_rate", "collision_rate", "travel_time"}
    expert = load_expert(tmp_path / "expert.pt")
    assert expert(torch.zeros(5, 94)).shape == (5, 2)
    assert list((tmp_path / "csv").rglob("*.csv"))


def test_resume_continues_the_frame_count(tmp_path, monkeypatch):
    run(_cfg(*TINY), tmp_path / "a")
    monkeypatch.chdir(tmp_path)
    meta = run(_cfg(*TINY, "total_frames=1536", f"resume={tmp_path.resolve() / 'a'}"), tmp_path / "b")
    assert meta["frames"] == 1536
    assert meta["config"]["resume"] == "a"  # recorded relative to the working directory


def test_bad_config_names_the_option(tmp_path):
    with pytest.raises(schema.ConfigError, match="num_envs"):
        run(_cfg("num_envs=0"), tmp_path)
    with pytest.raises(Exception, match="not_a_key"):
        _cfg("not_a_key=3")


@pytest.mark.parametrize("n_robots", [1, 3, 4, 5])
def test_expert_reads_its_view_from_any_team_size(n_robots):
    cfg = EnvConfig(n_robots=n_robots)
    torch.manual_seed(0)
    net = ExpertNet(cfg)
    obs = torch.rand(7, n_robots, cfg.obs_dim)
    single = torch.cat([obs[..., obs_layout(n_robots)["lidar"]],
                        obs[..., obs_layout(n_robots)["velocity"]],
                        obs[..., obs_layout(n_robots)["goal"]]], dim=-1)
    assert torch.equal(expert_view(obs), single)
    act = net.act(obs)
    assert act.shape == (7, n_robots, 2)
    assert (act.norm(dim=-1) <= cfg.max_speed + 1e-6).all()
    if n_robots > 1:  # teammates' positions do not change the expert's action
        moved = obs.clone()
        moved[..., obs_layout(n_robots)["teammates"]] += 1.0
        assert torch.equal(net.act(moved), act)


def test_save_load_roundtrip_is_deterministic(tmp_path):
    torch.manual_seed(1)
    net = ExpertNet(EnvConfig(n_robots=1))
    save_expert(net, tmp_path / "e.pt", {"seed": 1})
    a, b = load_expert(tmp_path / "e.pt"), load_expert(tmp_path / "e.pt")
    obs = torch.rand(11, 94)
    assert torch.equal(a(obs), b(obs)) and torch.equal(a(obs), net.act(obs))
    assert not any(p.requires_grad for p in a.parameters())
    with pytest.raises(FileNotFoundError):
        load_expert(tmp_path / "missing.pt")


def test_shipped_expert_loads_and_has_its_provenance():
    expert = load_expert()
    meta = json.loads(shipped_path("expert.json").read_text())
    assert meta["command"].startswith("python -m connav_rl.train_expert")
    assert {"config", "seed", "frames", "wall_time_s", "test_split_evaluation"} <= set(meta)
    obs = torch.as_tensor(np.random.default_rng(0).uniform(0, 1, (4, 3, 98)), dtype=torch.float32)
    assert expert(obs).shape == (4, 3, 2)
