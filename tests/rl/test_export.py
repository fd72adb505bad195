"""`python -m connav_rl.export`: the ONNX file acts like the torch actor and carries its spec.

The policies are untrained actors (`make_actor`), saved the way `connav_rl.training` saves
them, with the last layer scaled up so that the mean often leaves the v_max disc and the
limit is exercised. The truth is the TorchRL actor itself (deterministic mode), shrunk here
with an independent numpy formula.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import onnx
import onnxruntime
import pytest
import torch
from omegaconf import OmegaConf
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from connav_env import deploy
from connav_env.config import EnvConfig, obs_layout
from connav_env.maps import MapSet, generate_map
from connav_env.sim import Simulator
from connav_rl import export, onnx_export, policies, runlog
from connav_rl.models import ACTION_KEY, OBS_KEY, make_actor, make_critic, policy_net
from connav_rl.objectives.cpo import CPOLoss
from connav_rl.policy_file import save_policy_file
from connav_rl.schema import ConfigError

try:
    from tests.env.test_deploy import raycast_scan
except ImportError:  # tests/ is not a package
    from test_deploy import raycast_scan

N = 3


def bold_actor(n_robots: int, seed: int = 0):
    """An untrained actor whose mean is often beyond v_max (last layer gain 0.01 -> 1)."""
    torch.manual_seed(seed)
    actor = make_actor(EnvConfig(n_robots=n_robots))
    with torch.no_grad():
        policy_net(actor).trunk[-1].weight.mul_(100.0)
        policy_net(actor).trunk[-1].bias.normal_(0.0, 0.3)
    return actor


def save_run(run_dir, actor, n_robots: int):
    """A run directory as `connav_rl.training.run` leaves it: config.yaml and policy.pt."""
    run_dir.mkdir(parents=True, exist_ok=True)
    OmegaConf.save(OmegaConf.create({"n_robots": n_robots, "seed": 0,
                                     "env": {"split": "train", "max_cycles": 300}}), run_dir / "config.yaml")
    torch.save(actor.state_dict(), run_dir / "policy.pt")
    return run_dir


def actor_actions(actor, obs: np.ndarray, v_max: float) -> tuple[np.ndarray, np.ndarray]:
    """(raw mean, mean shrunk to the v_max disc) of the TorchRL actor, deterministic."""
    td = TensorDict({OBS_KEY: torch.from_numpy(obs)[:, None]}, [obs.shape[0]])
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        raw = actor(td).get(ACTION_KEY)[:, 0].double().numpy()
    norm = np.sqrt((raw**2).sum(axis=1, keepdims=True))
    return raw, np.where(norm > v_max, raw * v_max / norm, raw)


@pytest.fixture(scope="module")
def exported(tmp_path_factory, one_torch_thread):
    actor = bold_actor(N)
    run_dir = save_run(tmp_path_factory.mktemp("run"), actor, N)
    res = export.main([str(run_dir)])
    return actor, run_dir, res


def test_cli_writes_beside_the_run_and_agrees_with_torch(exported, capsys):
    actor, run_dir, res = exported
    assert res["out"] == str(run_dir / "policy.onnx")
    assert (run_dir / "policy.onnx").is_file() and not list(run_dir.glob("*.tmp"))
    assert res["max_abs_diff"] <= 1e-5


def test_onnx_action_is_the_actors_mean_limited_to_v_max(exported):
    actor, run_dir, _ = exported
    cfg = EnvConfig(n_robots=N)
    obs = onnx_export.random_observations(cfg, 400, seed=11)
    raw, want = actor_actions(actor, obs, cfg.max_speed)
    over = np.linalg.norm(raw, axis=1) > cfg.max_speed
    assert 20 < over.sum() < len(over) - 20  # both sides of the limit
    session = onnxruntime.InferenceSession(str(run_dir / "policy.onnx"), providers=["CPUExecutionProvider"])
    (graph,) = session.run(["action"], {"observation": obs})
    np.testing.assert_allclose(graph, want, rtol=0, atol=1e-5)  # the limit is inside the graph
    runtime = deploy.PolicyRuntime(run_dir / "policy.onnx", n_robots=N)
    np.testing.assert_allclose(runtime.policy(obs), want, rtol=0, atol=1e-5)
    np.testing.assert_allclose(runtime.policy(obs[7]), want[7], rtol=0, atol=1e-5)


def test_metadata_records_layout_team_and_limits(exported):
    _, run_dir, _ = exported
    props = {p.key: p.value for p in onnx.load(str(run_dir / "policy.onnx")).metadata_props}
    cfg = EnvConfig(n_robots=N)
    assert props["format"] == "connav-policy" and props["format_version"] == "1"
    assert json.loads(props["obs_layout"]) == {k: [s.start, s.stop] for k, s in obs_layout(N, 90).items()}
    assert int(props["n_robots"]) == N and int(props["n_beams"]) == cfg.n_beams
    assert int(props["obs_dim"]) == cfg.obs_dim
    for key in ("lidar_range", "max_speed", "robot_radius", "comm_range", "dt"):
        assert float(props[key]) == getattr(cfg, key), key
    assert props["source"].endswith("policy.pt")
    with pytest.raises(ValueError, match="exported for a team of N = 3"):
        deploy.PolicyRuntime(run_dir / "policy.onnx", n_robots=4)


def test_robot_sensors_to_command_match_the_actor_on_simulator_geometry(exported):
    """End to end: a scan ray-cast from a test map, rotated robots, body-frame commands."""
    actor, run_dir, _ = exported
    cfg = EnvConfig(n_robots=N)
    m = generate_map(100_003, cfg)
    sim = Simulator(cfg, MapSet.from_maps([m]), 1)
    sim.vel[0] = [[0.3, -0.2], [0.0, 0.5], [-0.6, 0.1]]
    obs = sim.observe()[0]
    _, want = actor_actions(actor, obs, cfg.max_speed)
    runtime = deploy.PolicyRuntime(run_dir / "policy.onnx", n_robots=N)
    pos = sim.pos[0].copy()
    for i, yaw in enumerate((0.0, 2 * math.pi / 720 * 131, -2 * math.pi / 720 * 250)):
        scan = raycast_scan(m, cfg, pos, i, yaw, 720)
        cmd = runtime.act(scan, (*pos[i], yaw), sim.vel[0, i], m.goal, np.delete(pos, i, axis=0))
        np.testing.assert_allclose(deploy.body_to_world(cmd, yaw), want[i], rtol=0, atol=1e-5)


def test_checkpoint_and_bare_policy_sources(tmp_path, one_torch_thread):
    actor = bold_actor(N, seed=1)
    cfg = EnvConfig(n_robots=N)
    obs = onnx_export.random_observations(cfg, 64, seed=2)
    _, want = actor_actions(actor, obs, cfg.max_speed)
    loss = CPOLoss(actor, make_critic(cfg, "state_value"), make_critic(cfg, "cost_value"))
    ckpt = tmp_path / "ckpt" / "checkpoint.pt"
    ckpt.parent.mkdir()
    runlog.save_checkpoint(ckpt, {"loss": loss.state_dict(), "config": {"n_robots": N, "env": {}}})
    bare = tmp_path / "bare" / "weights.pt"
    bare.parent.mkdir()
    torch.save(actor.state_dict(), bare)
    for source, n in ((ckpt, None), (ckpt.parent, N), (bare, None), (bare, N)):
        net, got_cfg, label = onnx_export.load_net(source, n)
        assert got_cfg.n_robots == N and label.endswith(("checkpoint.pt", "weights.pt"))
        out = onnx_export.DeployablePolicy(net, got_cfg.max_speed)(torch.from_numpy(obs)).detach().numpy()
        np.testing.assert_allclose(out, want, rtol=0, atol=1e-6)
    with pytest.raises(ConfigError, match="n_robots=4 does not match the checkpoint: .*trained with n_robots=3"):
        onnx_export.load_net(ckpt, 4)
    with pytest.raises(ConfigError, match="n_robots=4 does not match the checkpoint: .*trained with n_robots=3"):
        onnx_export.load_net(bare, 4)  # N read from the width of the weights' input
    torch.save({"weights": torch.zeros(3)}, tmp_path / "junk.pt")
    with pytest.raises(ConfigError, match="junk.pt do not fit a policy"):
        onnx_export.load_net(tmp_path / "junk.pt")
    with pytest.raises(ConfigError, match="no run directory or file at"):
        onnx_export.load_net(tmp_path / "nowhere")
    for name in ("scripted", "lambda2"):
        with pytest.raises(ConfigError, match=f"checkpoint={name} is not a trained team policy"):
            onnx_export.load_net(name)


def test_the_runs_recorded_constants_are_exported_and_a_mismatch_is_refused(tmp_path, one_torch_thread):
    """A run trained at v_max = 0.5 exports v_max = 0.5 (from env_config.json), in the graph too."""
    import dataclasses

    slow = EnvConfig(n_robots=N, max_speed=0.5)
    torch.manual_seed(4)
    actor = make_actor(slow)
    with torch.no_grad():
        policy_net(actor).trunk[-1].weight.mul_(100.0)
    run_dir = save_run(tmp_path / "slow", actor, N)
    (run_dir / "env_config.json").write_text(json.dumps(dataclasses.asdict(slow)))
    res = export.main([str(run_dir), "--out", str(tmp_path / "slow.onnx")])
    assert float(res["spec"]["max_speed"]) == 0.5
    obs = onnx_export.random_observations(slow, 200, seed=5)
    raw, want = actor_actions(actor, obs, 0.5)
    assert (np.linalg.norm(raw, axis=1) > 0.5).sum() > 20
    runtime = deploy.PolicyRuntime(tmp_path / "slow.onnx", n_robots=N)
    np.testing.assert_allclose(runtime.policy(obs), want, rtol=0, atol=1e-5)
    (run_dir / "env_config.json").unlink()  # today's default v_max = 0.7 no longer fits the weights
    with pytest.raises(SystemExit, match="input scaling of the weights .* max_speed=0.7"):
        export.main([str(run_dir), "--out", str(tmp_path / "wrong.onnx")])
    assert not (tmp_path / "wrong.onnx").exists()


def test_shipped_resolves_policy_algo_n_and_says_when_absent(tmp_path, monkeypatch, one_torch_thread):
    monkeypatch.setattr(policies, "data_path", lambda name: tmp_path / name)
    with pytest.raises(ConfigError, match=r"no shipped cpo_bc policy for n_robots=2 .*policy_cpo_bc_n2\.pt is missing"):
        onnx_export.load_net("shipped", 2)
    actor = bold_actor(2, seed=3)
    save_policy_file(tmp_path / "policy_cpo_n2.pt", actor, EnvConfig(n_robots=2))  # as ship_policies.py writes it
    net, cfg, label = onnx_export.load_net("shipped:cpo", 2)
    assert cfg.n_robots == 2 and label == "shipped:policy_cpo_n2.pt"
    obs = onnx_export.random_observations(cfg, 16)
    _, want = actor_actions(actor, obs, cfg.max_speed)
    out = onnx_export.DeployablePolicy(net, cfg.max_speed)(torch.from_numpy(obs)).detach().numpy()
    np.testing.assert_allclose(out, want, rtol=0, atol=1e-6)
    assert onnx_export.default_out("shipped:cpo", 2) == Path("policy_cpo_n2.onnx")
    assert onnx_export.default_out("shipped", 2) == Path("policy_cpo_bc_n2.onnx")
    with pytest.raises(SystemExit, match="connav_rl.export: checkpoint: no run directory or file at"):
        export.main([str(tmp_path / "missing")])
