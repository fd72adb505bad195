"""`connav_rl.policy_file`: one self-describing file per policy, and its loading by `connav_rl.policies`.

A policy file written from an in-memory actor loads on its own (copied alone into an
empty directory) and acts exactly like the actor; an earlier bare state dict still loads
with its run's ``config.yaml`` beside it; a policy file ignores a ``config.yaml`` beside
it; a wrong ``format`` or ``version`` is refused in one message naming the checkpoint.
"""

from __future__ import annotations

import dataclasses
import shutil

import numpy as np
import pytest
import torch
from omegaconf import OmegaConf

from connav_env.config import EnvConfig
from connav_rl import policies, policy_file
from connav_rl.models import ModelConfig, make_actor, policy_net
from connav_rl.schema import ConfigError

N = 3


@pytest.fixture(scope="module")
def trained(one_torch_thread):
    """An actor on a non-default task (goal radius 0.9, 150 steps) and small layers, scaled up to move."""
    torch.manual_seed(3)
    env_cfg = EnvConfig(n_robots=N, goal_radius=0.9, max_cycles=150)
    model_cfg = ModelConfig(lidar_features=64, policy_hidden=(32, 16))
    actor = make_actor(env_cfg, model_cfg)
    with torch.no_grad():
        policy_net(actor).trunk[-1].weight.mul_(50.0)
    return actor, env_cfg, model_cfg


def _actions(actor, obs: np.ndarray) -> np.ndarray:
    with torch.no_grad():
        return policy_net(actor)(torch.from_numpy(obs)).numpy().astype(np.float64)


def _obs(env_cfg: EnvConfig, batch: int = 6, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.normal(0.0, 2.0, size=(batch, env_cfg.n_robots, env_cfg.obs_dim)).astype(np.float32)


def _save(path, trained, **kw):
    actor, env_cfg, model_cfg = trained
    run = {"algo": "cpo_bc", "seed": 5, "frames": 4096, "updates": 2, "config": {"n_robots": N, "seed": 5}}
    return policy_file.save_policy_file(path, actor, env_cfg, model_cfg, run=run,
                                        provenance={"note": "test", "scores": (0.5, 0.25)}, **kw)


def test_a_saved_policy_loads_alone_and_acts_as_the_actor(trained, tmp_path):
    actor, env_cfg, model_cfg = trained
    written = _save(tmp_path / "made" / "policy.pt", trained)
    alone = tmp_path / "alone"
    alone.mkdir()
    shutil.copyfile(tmp_path / "made" / "policy.pt", alone / "policy.pt")
    assert sorted(p.name for p in (tmp_path / "made").iterdir()) == ["policy.pt"]  # atomic: no .tmp left
    raw = torch.load(alone / "policy.pt", weights_only=True)  # plain values and tensors only
    assert (raw["format"], raw["version"], raw["n_robots"]) == ("connav_policy", 1, N)
    expected_env = dataclasses.asdict(env_cfg)
    del expected_env["n_robots"]
    assert raw["env"] == expected_env
    assert raw["model"] == {**dataclasses.asdict(model_cfg), "conv_channels": [32, 32], "conv_kernels": [5, 3],
                            "conv_strides": [2, 2], "policy_hidden": [32, 16], "value_hidden": [128, 64]}
    assert raw["run"] == {"algo": "cpo_bc", "seed": 5, "frames": 4096, "updates": 2,
                          "config": {"n_robots": N, "seed": 5}}
    assert raw["provenance"] == {"note": "test", "scores": [0.5, 0.25]}
    assert raw.keys() == written.keys() and policy_file.read_policy_file(alone / "policy.pt")["run"] == raw["run"]
    assert policy_file.env_config(raw) == env_cfg and policy_file.model_config(raw) == model_cfg

    loaded = policies.load_policy(str(alone / "policy.pt"))
    assert (loaded.n_robots, loaded.info["kind"], loaded.info["algo"], loaded.info["seed"]) == (N, "policy",
                                                                                             "cpo_bc", 5)
    assert loaded.env_kwargs == expected_env
    obs = _obs(env_cfg)
    np.testing.assert_array_equal(loaded(obs), _actions(actor, obs))
    again = policies.load_actor(str(alone), N)  # a directory holding only a policy file
    assert again.info["kind"] == "run" and again.env_cfg == env_cfg and again.model_cfg == model_cfg
    with pytest.raises(ConfigError, match=r"^n_robots=4 does not match the checkpoint: .* n_robots=3"):
        policies.load_policy(str(alone / "policy.pt"), 4)


def test_a_bare_state_dict_still_loads_with_the_config_beside_it(trained, tmp_path):
    env_cfg = trained[1]
    actor = make_actor(EnvConfig(n_robots=N))  # the earlier files were all built with ModelConfig()
    torch.save(actor.state_dict(), tmp_path / "policy.pt")
    OmegaConf.save(OmegaConf.create({"n_robots": N, "seed": 2, "algo": {"name": "trpo_bc"},
                                     "env": {"split": "train", "max_cycles": 77}}), tmp_path / "config.yaml")
    loaded = policies.load_policy(str(tmp_path / "policy.pt"))
    assert (loaded.n_robots, loaded.info["algo"], loaded.info["seed"]) == (N, "trpo_bc", 2)
    assert loaded.env_kwargs == {"max_cycles": 77}
    obs = _obs(env_cfg)
    np.testing.assert_array_equal(loaded(obs), _actions(actor, obs))


def test_a_policy_file_ignores_a_config_beside_it(trained, tmp_path):
    actor, env_cfg, _ = trained
    _save(tmp_path / "policy.pt", trained)
    OmegaConf.save(OmegaConf.create({"n_robots": 5, "seed": 9, "algo": {"name": "cpo"},
                                     "env": {"split": "train", "max_cycles": 40, "goal_radius": 1.1}}),
                   tmp_path / "config.yaml")
    (tmp_path / "env_config.json").write_text("{not json")  # would be refused if it were read
    for checkpoint, n in ((tmp_path, None), (tmp_path / "policy.pt", N)):
        loaded = policies.load_policy(str(checkpoint), n)
        assert (loaded.n_robots, loaded.info["algo"], loaded.info["seed"]) == (N, "cpo_bc", 5)
        assert (loaded.env_kwargs["max_cycles"], loaded.env_kwargs["goal_radius"]) == (150, 0.9)
        obs = _obs(env_cfg)
        np.testing.assert_array_equal(loaded(obs), _actions(actor, obs))


def test_an_unknown_env_field_is_dropped_with_a_warning_naming_it(trained, tmp_path):
    record = _save(tmp_path / "good.pt", trained)
    torch.save({**record, "env": {**record["env"], "wind_speed": 2.0}}, tmp_path / "newer.pt")
    with pytest.warns(UserWarning, match=r"env fields unknown to this connav_env are ignored: wind_speed"):
        loaded = policies.load_policy(str(tmp_path / "newer.pt"))
    assert loaded.env_kwargs == record["env"]


@pytest.mark.parametrize("change, message", [
    ({"format": "onnx"}, r"is not a connav policy file \(format 'onnx', expected 'connav_policy'\)"),
    ({"version": 2}, r"is a connav_policy file of version 2; this connav_rl reads version 1 "
                     r"\(written by a newer connav_rl"),
    ({"version": "1"}, r"is a connav_policy file of version '1'; this connav_rl reads version 1"),
    ({"env": None}, r"the connav_policy entry 'env' is missing or not a mapping"),
    ({"actor": {"w": 1.0}}, r"the connav_policy entry 'actor' is not a state dict of tensors"),
])
def test_a_wrong_format_or_version_is_refused_naming_the_checkpoint(trained, tmp_path, change, message):
    record = _save(tmp_path / "good.pt", trained)
    torch.save({**record, **change}, tmp_path / "bad.pt")
    with pytest.raises(ConfigError, match=r"^checkpoint: \S*bad\.pt:? " + message):
        policies.load_policy(str(tmp_path / "bad.pt"))
    with pytest.raises(policy_file.PolicyFileError, match=message):
        policy_file.read_policy_file(tmp_path / "bad.pt")


def test_only_plain_values_go_into_a_policy_file(trained, tmp_path):
    record = policy_file.policy_record(trained[0], trained[1], provenance={"score": np.float32(0.5),
                                                                         "count": np.int64(3)})
    assert [type(v) for v in record["provenance"].values()] == [float, int]
    with pytest.raises(TypeError, match=r"provenance\.seen\[1\]: a set cannot go into a policy file"):
        policy_file.save_policy_file(tmp_path / "p.pt", trained[0], trained[1], provenance={"seen": [1, {2}]})
    with pytest.raises(ValueError, match=r"run: unknown keys \['steps'\]"):
        policy_file.save_policy_file(tmp_path / "p.pt", trained[0], trained[1], run={"steps": 3})
    assert not list(tmp_path.iterdir())
