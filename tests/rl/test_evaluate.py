"""``python -m connav_rl.evaluate`` and `connav_rl.policies`: the CLI, its JSON, every checkpoint form, bad inputs.

The metrics are checked against `connav_env.evaluation.evaluate` called directly (and
recomputed from the episode rows). The trained-policy cases use a small run directory
written here in the trainer's format (a real `CPOLoss` state dict in ``checkpoint.pt``,
the actor's state dict in ``policy.pt``, the resolved ``config.yaml``), with random
weights scaled up so that the robots move; episodes are cut at 20 steps.
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from omegaconf import OmegaConf

from connav_env.config import EnvConfig
from connav_env.controllers import go_to_goal, lambda2_controller
from connav_env.evaluation import evaluate
from connav_env.maps import TEST_SEED0
from connav_rl import policies, policy_file
from connav_rl import policy_eval as ev
from connav_rl.schema import ConfigError

REPO = Path(__file__).resolve().parents[2]
KEYS = ("success_rate", "connectivity_rate", "connected_success_rate", "travel_time", "collision_rate",
        "timeout_rate", "disconnected_step_rate", "episodes", "checkpoint", "policy", "algo", "seed", "n_robots",
        "n_maps", "split", "map_seed", "max_cycles", "wall_time_s", "command", "env_config")
EPISODE_KEYS = {"map_seed", "outcome", "steps", "time", "connected", "disconnected_steps", "min_lambda2",
                "return"}
SHORT = 20
"""Episode cut of the trained-policy cases (steps)."""


def _cli(*overrides: str, cwd: Path, timeout: float = 120) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if not k.startswith("HYDRA_")}
    env["PYTHONPATH"] = str(REPO)
    env.setdefault("OMP_NUM_THREADS", "1")
    return subprocess.run([sys.executable, "-m", "connav_rl.evaluate", *overrides], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=timeout, stdin=subprocess.DEVNULL)


def _strict(text: str):
    def no_constant(name):
        raise ValueError(f"non-JSON constant {name}")

    return json.loads(text, parse_constant=no_constant)


def _cfg(**kw):
    return OmegaConf.structured(ev.EvalConfig(**{"out": None, **kw}))


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory, one_torch_thread) -> Path:
    """A 3-robot run directory in the trainer's layout (see the module docstring)."""
    from connav_rl.models import make_actor, make_critic, policy_net
    from connav_rl.objectives.cpo import CPOLoss
    from connav_rl.runlog import save_checkpoint

    torch.manual_seed(0)
    env_cfg = EnvConfig(n_robots=3)
    actor = make_actor(env_cfg)
    with torch.no_grad():
        for p in policy_net(actor).trunk[-1].parameters():
            p.mul_(60.0)  # the orthogonal init's tiny output gain would leave the team standing still
    loss = CPOLoss(actor, make_critic(env_cfg, "state_value"), make_critic(env_cfg, "cost_value"))
    config = {"n_robots": 3, "seed": 7, "algo": {"name": "trpo_bc", "constrained": False, "cost_limit": 0.1},
              "env": {"split": "train", "max_cycles": 300}}
    path = tmp_path_factory.mktemp("runs") / "trpo_bc_n3_s7"
    path.mkdir()
    save_checkpoint(path / "checkpoint.pt", {"loss": loss.state_dict(), "frames": 0, "updates": 0,
                                             "config": config})
    torch.save(actor.state_dict(), path / "policy.pt")
    (path / "config.yaml").write_text(OmegaConf.to_yaml(OmegaConf.create(config)))
    return path


@pytest.fixture(scope="module")
def cli_reports(tmp_path_factory) -> dict:
    """The JSON written by the CLI: ``scripted`` (4 maps), ``expert`` (3 maps, 3 robots), ``lambda2`` (3, 5)."""
    cwd = tmp_path_factory.mktemp("cli")
    out = {}
    for name, extra in (("scripted", ["n_maps=4"]), ("expert", ["n_maps=3", "n_robots=3"]),
                        ("lambda2", ["n_maps=3", "n_robots=5"])):
        proc = _cli(f"checkpoint={name}", *extra, f"out=out/{name}.json", cwd=cwd)
        assert proc.returncode == 0, proc.stderr[-3000:]
        out[name] = (_strict((cwd / "out" / f"{name}.json").read_text()), proc.stdout)
    assert sorted(p.name for p in cwd.iterdir()) == ["out"], "the CLI must write nothing but out="
    return out


def test_cli_on_scripted_expert_and_lambda2_writes_every_key_and_prints_the_summary(cli_reports):
    for name, n_maps, n in (("scripted", 4, 4), ("expert", 3, 3), ("lambda2", 3, 5)):
        report, stdout = cli_reports[name]
        assert set(KEYS) <= set(report), set(KEYS) - set(report)
        assert len(report["episodes"]) == n_maps and all(set(e) == EPISODE_KEYS for e in report["episodes"])
        assert (report["checkpoint"], report["algo"], report["seed"]) == (name, name, None)
        assert (report["n_robots"], report["n_maps"], report["split"], report["map_seed"]) == (n, n_maps, "test",
                                                                                             TEST_SEED0)
        assert report["command"].startswith("python -m connav_rl.evaluate checkpoint=" + name)
        assert report["wall_time_s"] > 0 and report["max_cycles"] == 300
        assert f"{n} robots, {n_maps} maps" in stdout and "success" in stdout and "wrote out/" in stdout
        rates = [report[k] for k in ("success_rate", "collision_rate", "timeout_rate")]
        assert abs(sum(rates) - 1.0) < 1e-9
        episodes = report["episodes"]
        assert report["disconnected_step_rate"] == pytest.approx(
            sum(e["disconnected_steps"] for e in episodes) / sum(e["steps"] for e in episodes))
        assert all((e["disconnected_steps"] == 0) == e["connected"] for e in episodes)


def test_cli_metrics_agree_with_the_env_evaluation_called_directly(cli_reports):
    cfg = EnvConfig(n_robots=5)
    lam = evaluate(lambda obs: lambda2_controller(obs, cfg), n_robots=5, split="test", n_maps=3)
    assert cli_reports["lambda2"][0]["episodes"] == lam["episodes"]  # the controller with its defaults
    report, _ = cli_reports["scripted"]
    cfg = EnvConfig(n_robots=4)
    direct = evaluate(lambda obs: go_to_goal(obs, cfg), n_robots=4, split="test", n_maps=4)
    for key in ev.METRICS:
        assert report[key] == pytest.approx(direct[key], nan_ok=True), key
    assert report["episodes"] == direct["episodes"]
    # and the summary follows from the rows (paper IV-A definitions)
    rows = report["episodes"]
    success = [r for r in rows if r["outcome"] == "success"]
    assert report["success_rate"] == pytest.approx(len(success) / len(rows))
    assert report["connectivity_rate"] == pytest.approx(np.mean([r["connected"] for r in rows]))
    assert report["travel_time"] == pytest.approx(np.mean([r["time"] for r in success]))
    both = [r["outcome"] == "success" and r["connected"] for r in rows]
    assert report["connected_success_rate"] == pytest.approx(np.mean(both))


def test_a_fresh_map_seed_range_is_played_and_differs_from_the_test_split():
    fresh = ev.run(_cfg(checkpoint="scripted", n_robots=3, map_seed=424242, n_maps=3, max_cycles=60))
    assert [e["map_seed"] for e in fresh["episodes"]] == [424242, 424243, 424244]
    assert fresh["split"] is None and fresh["map_seed"] == 424242
    test = ev.run(_cfg(checkpoint="scripted", n_robots=3, n_maps=3, max_cycles=60))
    assert [e["map_seed"] for e in test["episodes"]] == [TEST_SEED0 + k for k in range(3)]
    assert [e["return"] for e in fresh["episodes"]] != [e["return"] for e in test["episodes"]]
    cfg = EnvConfig(n_robots=3)
    direct = evaluate(lambda obs: go_to_goal(obs, cfg), n_robots=3, map_seed=424242, n_maps=3, max_cycles=60)
    assert fresh["episodes"] == direct["episodes"]


def test_run_dir_checkpoint_and_policy_files_load_the_same_policy(run_dir):
    reports = [ev.run(_cfg(checkpoint=str(c), n_maps=3, max_cycles=SHORT))
               for c in (run_dir, run_dir / "checkpoint.pt", run_dir / "policy.pt")]
    assert [r["policy"]["kind"] for r in reports] == ["run", "checkpoint", "policy"]
    for r in reports:
        assert (r["n_robots"], r["algo"], r["seed"]) == (3, "trpo_bc", 7)  # from the run, not the defaults
        assert r["episodes"] == reports[0]["episodes"]
    moved = {e["outcome"] for e in reports[0]["episodes"]} != {"timeout"} or any(
        abs(e["return"]) > 1.0 for e in reports[0]["episodes"])
    assert moved, "the test policy does not move the robots; the comparison would be vacuous"


def test_policy_matches_the_actor_mean_and_a_bare_policy_file_gives_its_team_size(run_dir, tmp_path):
    from connav_rl.models import make_actor, policy_net

    actor = make_actor(EnvConfig(n_robots=3))
    actor.load_state_dict(torch.load(run_dir / "policy.pt", weights_only=True))
    obs = torch.rand(5, 3, EnvConfig(n_robots=3).obs_dim)
    with torch.no_grad():
        expected = policy_net(actor)(obs).numpy()
    bare = tmp_path / "policy.pt"  # no config.yaml beside it: N from the weights' observation size
    bare.write_bytes((run_dir / "policy.pt").read_bytes())
    loaded = policies.load_policy(str(bare))
    assert loaded.n_robots == 3 and loaded.info["algo"] is None
    np.testing.assert_allclose(loaded(obs.numpy()), expected, rtol=1e-6, atol=1e-7)
    with pytest.raises(ConfigError, match=r"^n_robots=4 does not match the checkpoint: .* n_robots=3"):
        policies.load_policy(str(bare), 4)


def _ship(path: Path, run_dir: Path, **env) -> None:
    """The run's actor as a shipped policy file, as experiments/ship_policies.py writes one."""
    policy_file.save_policy_file(path, torch.load(run_dir / "policy.pt", weights_only=True),
                                 EnvConfig(n_robots=3, **env), None,
                                 run={"algo": "cpo_bc", "seed": 1, "config": {"n_robots": 3}})


def test_shipped_loads_the_packaged_file_of_the_approach_and_team_size(run_dir, tmp_path, monkeypatch):
    shipped = tmp_path / "policy_cpo_bc_n3.pt"
    _ship(shipped, run_dir)
    monkeypatch.setattr(policies, "data_path", lambda name: tmp_path / name)
    report = ev.run(_cfg(checkpoint="shipped", n_robots=3, n_maps=2, max_cycles=SHORT))
    direct = ev.run(_cfg(checkpoint=str(run_dir), n_maps=2, max_cycles=SHORT))
    assert report["episodes"] == direct["episodes"]
    assert (report["algo"], report["seed"], report["policy"]["kind"]) == ("cpo_bc", 1, "shipped")
    assert ev.run(_cfg(checkpoint="shipped:cpo_bc", n_robots=3, n_maps=2, max_cycles=SHORT))["episodes"] == \
        direct["episodes"]  # plain shipped is shipped:cpo_bc
    with pytest.raises(ConfigError, match=r"^checkpoint=shipped: no shipped cpo_bc policy for n_robots=4 .*sizes: 3"):
        policies.load_policy("shipped", 4)
    with pytest.raises(ConfigError, match=r"^checkpoint=shipped:cpo: no shipped cpo policy for n_robots=3 .*"
                                          r"none is shipped yet"):
        policies.load_policy("shipped:cpo", 3)
    with pytest.raises(ConfigError, match=r"^checkpoint=shipped:ppo: no such shipped approach 'ppo'"):
        policies.load_policy("shipped:ppo", 3)
    # the file's env entry (written by experiments/ship_policies.py) fixes the task
    _ship(shipped, run_dir, goal_radius=0.9)
    assert policies.load_policy("shipped", 3).env_kwargs["goal_radius"] == 0.9
    torch.save(torch.load(run_dir / "policy.pt", weights_only=True), shipped)  # a bare state dict
    with pytest.raises(ConfigError, match=r"^checkpoint=shipped: .*policy_cpo_bc_n3.pt is not a connav_policy file"):
        policies.load_policy("shipped", 3)


def test_gif_option_renders_the_evaluated_episode(tmp_path):
    from PIL import Image

    gif = tmp_path / "ep.gif"
    report = ev.run(_cfg(checkpoint="scripted", n_robots=3, n_maps=2, max_cycles=25, gif=str(gif), gif_map=1))
    row = report["episodes"][1]
    with Image.open(gif) as im:
        assert im.n_frames == row["steps"] + 1
    episode = ev.record_episode(policies.load_policy("scripted", 3), map_index=1, n_maps=2, max_cycles=25)
    assert (episode["outcome"], episode["steps"], episode["map_seed"]) == (row["outcome"], row["steps"],
                                                                          row["map_seed"])
    assert bool(episode["connected"].all()) == row["connected"]
    assert int((~episode["connected"][1:]).sum()) == row["disconnected_steps"]  # index 0 is the reset
    assert episode["lambda2"].min() == pytest.approx(row["min_lambda2"])


@pytest.mark.parametrize("overrides, message", [
    (["checkpoint=no/such/run"], r"^error: checkpoint: no run directory or file at no/such/run"),
    (["checkpoint={run}", "n_robots=4"], r"^error: n_robots=4 does not match the checkpoint: .* n_robots=3"),
    (["checkpoint=scripted", "n_maps=0"], r"^error: n_maps must be >= 1, got 0"),
    (["checkpoint=shipped", "n_robots=9"], r"^error: checkpoint=shipped: no shipped cpo_bc policy for n_robots=9"),
    (["checkpoint=shipped:ppo"], r"^error: checkpoint=shipped:ppo: no such shipped approach 'ppo'"),
    (["checkpoint=scripted", "n_mapz=3"], r"^error: unknown option n_mapz"),
    (["checkpoint=scripted", "map_seed=abc"], r"^error: map_seed: Value 'abc'"),
])
def test_bad_inputs_fail_in_one_line(overrides, message, run_dir, tmp_path):
    proc = _cli(*[o.format(run=run_dir) for o in overrides], cwd=tmp_path, timeout=60)
    assert proc.returncode != 0
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert re.match(message, lines[0]), lines[0]
    assert not list(tmp_path.iterdir())


def test_a_run_is_evaluated_on_the_env_constants_it_recorded(run_dir, tmp_path):
    """``env_config.json`` (written by the trainer) wins over today's defaults."""

    copy = tmp_path / "run"
    copy.mkdir()
    for name in ("policy.pt", "config.yaml"):
        (copy / name).write_bytes((run_dir / name).read_bytes())
    recorded = dataclasses.asdict(EnvConfig(n_robots=3, goal_radius=0.8, max_cycles=SHORT))
    (copy / "env_config.json").write_text(json.dumps(recorded))
    loaded = policies.load_policy(str(copy))
    assert loaded.env_kwargs["goal_radius"] == 0.8 != EnvConfig.goal_radius
    report = ev.run(_cfg(checkpoint=str(copy), n_maps=2))
    assert report["env_config"]["goal_radius"] == 0.8
    assert report["env_config"]["max_cycles"] == 300  # the run config's env section wins
    (copy / "env_config.json").write_text("{not json")
    with pytest.raises(ConfigError, match="env_config.json"):
        policies.load_policy(str(copy))


def _strings(obj):
    """Every string in a JSON document, keys included."""
    if isinstance(obj, dict):
        for key, value in obj.items():
            yield key
            yield from _strings(value)
    elif isinstance(obj, list):
        for value in obj:
            yield from _strings(value)
    elif isinstance(obj, str):
        yield obj


def test_the_report_holds_no_absolute_path_for_a_checkpoint_below_the_working_directory(run_dir, tmp_path):
    cwd = tmp_path.resolve()
    run = cwd / "runs" / run_dir.name
    run.mkdir(parents=True)
    for name in ("checkpoint.pt", "policy.pt", "config.yaml"):
        (run / name).write_bytes((run_dir / name).read_bytes())
    out = cwd / "out" / "eval.json"
    proc = _cli(f"checkpoint={run}", "n_maps=1", f"max_cycles={SHORT}", f"out={out}", cwd=cwd)  # absolute paths
    assert proc.returncode == 0, proc.stderr[-3000:]
    report = _strict(out.read_text())
    assert report["checkpoint"] == "runs/trpo_bc_n3_s7"
    assert report["policy"]["file"] == "runs/trpo_bc_n3_s7/checkpoint.pt"
    assert report["command"] == ("python -m connav_rl.evaluate checkpoint=runs/trpo_bc_n3_s7 n_maps=1 "
                                 f"max_cycles={SHORT} out=out/eval.json")
    leaked = [s for s in _strings(report) if os.path.isabs(s) or str(cwd) in s or str(REPO) in s]
    assert not leaked, leaked


def test_package_data_is_recorded_relative_to_the_package(cli_reports):
    report, _ = cli_reports["expert"]  # run from a temporary directory outside the repository
    assert report["policy"]["file"] == "connav_rl/data/expert.pt"


@pytest.mark.parametrize("option, message", [
    ({"checkpoint": " "}, r"^checkpoint must name"),
    ({"n_robots": 0}, r"^n_robots must be >= 1, got 0"),
    ({"map_seed": -1}, r"^map_seed must be >= 0, got -1"),
    ({"split": "random"}, r"^split must be one of train, test, got 'random'"),
    ({"n_maps": 101}, r"^n_maps must be <= 100 on the built-in test split, got 101"),
    ({"max_cycles": 0}, r"^max_cycles must be >= 1, got 0"),
    ({"n_maps": 3, "gif_map": 3}, r"^gif_map must be in \[0, n_maps\) = \[0, 3\), got 3"),
    ({"fps": 0.0}, r"^fps must be > 0, got 0.0"),
    ({"threads": 0}, r"^threads must be >= 1, got 0"),
])
def test_each_bad_option_is_named(option, message):
    with pytest.raises(ConfigError, match=message):
        ev.validate_eval(_cfg(**option))


def test_the_defaults_and_a_large_fresh_range_pass_the_checks():
    ev.validate_eval(_cfg())
    ev.validate_eval(_cfg(map_seed=500_000, n_maps=200, gif_map=199))  # no cap off the built-in split


def test_the_demo_plays_a_trained_policy_like_the_evaluation(tmp_path, capsys):
    """``python -m connav_env.demo --policy expert``: the same episode as `evaluate` on map 0."""
    from connav_env import demo

    summary = demo.main(["--policy", "expert", "--n-robots", "3", "--map-index", "0",
                         "--max-steps", "60", "--out", str(tmp_path / "team.gif")])
    direct = evaluate(policies.load_policy("expert", 3), n_robots=3, n_maps=1, max_cycles=60)["episodes"][0]
    assert (summary["outcome"], summary["steps"], summary["map_seed"]) == (
        direct["outcome"], direct["steps"], direct["map_seed"])
    assert summary["return"] == pytest.approx(direct["return"], rel=1e-9)
    assert summary["connected"] == direct["connected"]
    with pytest.raises(SystemExit):
        demo.main(["--policy", str(tmp_path / "missing.pt"), "--out", str(tmp_path / "x.gif")])
    assert "--policy" in capsys.readouterr().err


SHIPPED = [(algo, n) for algo in policies.SHIPPED_ALGOS for n in policies.shipped_team_sizes(algo)]


def test_every_approach_is_shipped_for_3_4_and_5_robots():
    assert sorted(SHIPPED) == sorted((a, n) for a in ("cpo", "trpo_bc", "cpo_bc") for n in (3, 4, 5))


@pytest.mark.parametrize(("algo", "n"), SHIPPED)
def test_each_shipped_policy_reproduces_the_test_evaluation_in_its_provenance(algo, n, one_torch_thread):
    meta = policy_file.read_policy_file(policies.shipped_policy_path(n, algo))
    recorded = meta["provenance"]["test_evaluation"]
    report = ev.run(_cfg(checkpoint=f"shipped:{algo}", n_robots=n, n_maps=recorded["n_maps"]))
    assert report["map_seed"] == recorded["map_seed"] and report["algo"] == meta["run"]["algo"] == algo
    # deterministic, but float32 round-off may differ between CPUs: allow one episode of 100 to flip
    for key in ("success_rate", "connectivity_rate", "collision_rate", "timeout_rate"):
        assert abs(report[key] - recorded[key]) <= 1 / recorded["n_maps"] + 1e-12, key
