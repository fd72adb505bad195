"""Tests of connav_rl.models (paper III-D) and of the package's import guard."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict
from torch import nn
from torchrl.envs.utils import ExplorationType, set_exploration_type

from connav_env.config import EnvConfig, obs_layout
from connav_rl.models import (
    ACTION_KEY,
    COST_VALUE_KEY,
    HIDDEN_GAIN,
    LOC_KEY,
    LOG_PROB_KEY,
    OBS_KEY,
    POLICY_OUT_GAIN,
    SCALE_KEY,
    STATE_VALUE_KEY,
    VALUE_OUT_GAIN,
    LidarEncoder,
    ModelConfig,
    ObservationScaler,
    PolicyNet,
    ValueNet,
    log_std,
    make_actor,
    make_critic,
    policy_net,
    shrink_to_norm,
)

REPO = Path(__file__).resolve().parents[2]
B = 6


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)


def raw_obs(cfg: EnvConfig, *lead: int) -> torch.Tensor:
    """Plausible raw observations [*lead, D] in physical units."""
    layout = obs_layout(cfg.n_robots, cfg.n_beams)
    obs = torch.empty(*lead, cfg.obs_dim)
    obs[..., layout["lidar"]] = torch.rand(*lead, cfg.n_beams)
    obs[..., layout["velocity"]] = (torch.rand(*lead, 2) - 0.5) * cfg.max_speed
    obs[..., layout["goal"]] = (torch.rand(*lead, 2) - 0.5) * 10.0
    obs[..., layout["teammates"]] = (torch.rand(*lead, 2 * (cfg.n_robots - 1)) - 0.5) * 2.4
    return obs


def agents_td(obs: torch.Tensor) -> TensorDict:
    """An env-style tensordict: batch [B], group "agents" [B, N]."""
    b, n = obs.shape[:2]
    return TensorDict({"agents": TensorDict({"observation": obs}, batch_size=[b, n])},
                      batch_size=[b])


# ----------------------------------------------------------------------------- import guard


def test_import_without_rl_extra_fails_with_one_line():
    code = (
        "import sys\n"
        "sys.modules['torchrl'] = None\n"
        "sys.modules['hydra'] = None\n"
        "try:\n"
        "    import connav_rl\n"
        "except ImportError as e:\n"
        "    print(str(e))\n"
        "else:\n"
        "    print('NO ERROR')\n"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True,
                         text=True, check=True).stdout
    message = out.strip()
    assert "\n" not in message
    assert 'pip install "connav_env[rl]"' in message
    assert "torchrl" in message and "hydra-core" in message
    assert "tensordict" not in message


def test_import_guard_is_light():
    code = "import sys, connav_rl; print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True,
                         text=True, check=True).stdout
    assert out.strip() == "False"


# ----------------------------------------------------------------------------- shapes


@pytest.mark.parametrize("n", [1, 3, 4, 5])
def test_actor_and_critic_shapes(n):
    cfg = EnvConfig(n_robots=n)
    td = agents_td(raw_obs(cfg, B, n))
    make_actor(cfg)(td)
    make_critic(cfg, "state_value")(td)
    make_critic(cfg, "cost_value")(td)
    for key in (LOC_KEY, SCALE_KEY, ACTION_KEY):
        assert td[key].shape == (B, n, 2)
    assert td[LOG_PROB_KEY].shape == (B, n)
    assert td[STATE_VALUE_KEY].shape == (B, n, 1)
    assert td[COST_VALUE_KEY].shape == (B, n, 1)
    for key in (LOC_KEY, SCALE_KEY, ACTION_KEY, LOG_PROB_KEY, STATE_VALUE_KEY, COST_VALUE_KEY):
        assert torch.isfinite(td[key]).all()


def test_nets_accept_any_leading_dims():
    cfg = EnvConfig(n_robots=3)
    pi, v = PolicyNet(cfg), ValueNet(cfg)
    obs = raw_obs(cfg, 2, 5, 3)
    loc = pi(obs)
    assert loc.shape == (2, 5, 3, 2)
    assert pi(obs[0, 0, 0]).shape == (2,)
    torch.testing.assert_close(pi(obs[1, 2, 1]), loc[1, 2, 1], rtol=1e-5, atol=1e-6)
    assert v(obs).shape == (2, 5, 3, 1)


def test_architecture_numbers():
    cfg = EnvConfig(n_robots=4)  # D = 90 + 2 + 2 + 6 = 100
    pi = PolicyNet(cfg)
    convs = [m for m in pi.encoder.conv if isinstance(m, nn.Conv1d)]
    assert [(c.out_channels, c.kernel_size[0], c.stride[0]) for c in convs] == [(32, 5, 2),
                                                                                 (32, 3, 2)]
    # 90 beams -> (90 - 5) // 2 + 1 = 43 -> (43 - 3) // 2 + 1 = 21 positions of 32 filters
    assert pi.encoder.fc.in_features == 32 * 21 and pi.encoder.fc.out_features == 256
    linears = [m for m in pi.trunk if isinstance(m, nn.Linear)]
    assert [(m.in_features, m.out_features) for m in linears] == [(256 + 10, 128), (128, 64),
                                                                  (64, 2)]
    actor = make_actor(cfg)
    n_params = sum(p.numel() for p in actor.parameters())
    expected = (5 * 32 + 32) + (32 * 3 * 32 + 32) + (672 * 256 + 256) \
        + (266 * 128 + 128) + (128 * 64 + 64) + (64 * 2 + 2) + 2
    assert n_params == expected == 218_148
    critic = make_critic(cfg)
    assert sum(p.numel() for p in critic.parameters()) == (100 * 128 + 128) + (128 * 64 + 64) \
        + (64 + 1)
    assert not any(isinstance(m, nn.Conv1d) for m in critic.modules())  # an MLP on o


# ----------------------------------------------------------------------------- sharing


@pytest.mark.parametrize("n", [3, 5])
def test_each_robot_depends_only_on_its_own_observation(n):
    cfg = EnvConfig(n_robots=n)
    actor = make_actor(cfg)
    obs = raw_obs(cfg, B, n)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        base = actor(agents_td(obs))[ACTION_KEY]
        for j in range(n):
            perturbed = obs.clone()
            perturbed[:, j] = raw_obs(cfg, B)
            out = actor(agents_td(perturbed))[ACTION_KEY]
            others = [i for i in range(n) if i != j]
            torch.testing.assert_close(out[:, others], base[:, others], rtol=0, atol=1e-7)
            assert (out[:, j] - base[:, j]).abs().max() > 1e-4


def test_cross_robot_jacobian_is_zero():
    cfg = EnvConfig(n_robots=4)
    pi = PolicyNet(cfg)
    obs = raw_obs(cfg, B, 4).requires_grad_(True)
    pi(obs)[:, 1].sum().backward()
    grad = obs.grad.abs().sum(dim=(0, 2))
    assert grad[1] > 0
    assert torch.count_nonzero(grad[[0, 2, 3]]) == 0


def test_one_set_of_parameters_for_all_robots():
    cfg = EnvConfig(n_robots=4)
    actor = make_actor(cfg)
    obs = raw_obs(cfg, B, 4)
    obs[:, 2] = obs[:, 0]
    td = actor(agents_td(obs))
    torch.testing.assert_close(td[LOC_KEY][:, 2], td[LOC_KEY][:, 0], rtol=0, atol=0)


# ----------------------------------------------------------------------------- distribution


def test_log_prob_matches_hand_computed_normal():
    cfg = EnvConfig(n_robots=3)
    actor = make_actor(cfg)
    with torch.no_grad():
        log_std(actor).copy_(torch.tensor([-1.0, -0.3]))
    td = actor(agents_td(raw_obs(cfg, B, 3)))
    loc, scale, action = td[LOC_KEY], td[SCALE_KEY], td[ACTION_KEY]
    torch.testing.assert_close(scale, torch.tensor([-1.0, -0.3]).exp().expand(B, 3, 2))
    expected = torch.distributions.Normal(loc, scale).log_prob(action).sum(-1)
    torch.testing.assert_close(td[LOG_PROB_KEY], expected)
    by_hand = (-0.5 * ((action - loc) / scale) ** 2 - scale.log()
               - 0.5 * math.log(2 * math.pi)).sum(-1)
    torch.testing.assert_close(td[LOG_PROB_KEY], by_hand)
    # what a loss recomputes from the stored sample is what the collector stored
    torch.testing.assert_close(actor.get_dist(td).log_prob(action), td[LOG_PROB_KEY])


def test_log_prob_is_of_the_raw_unshrunk_action():
    cfg = EnvConfig(n_robots=2)
    actor = make_actor(cfg, ModelConfig(init_std_ratio=3.0))  # std 2.1 m/s: many |a| > v_max
    td = actor(agents_td(raw_obs(cfg, 64, 2)))
    norms = torch.linalg.vector_norm(td[ACTION_KEY], dim=-1)
    assert (norms > cfg.max_speed).any()  # the actor writes the raw sample
    expected = torch.distributions.Normal(td[LOC_KEY], td[SCALE_KEY]).log_prob(
        td[ACTION_KEY]).sum(-1)
    torch.testing.assert_close(td[LOG_PROB_KEY], expected)


def test_log_std_is_a_state_independent_parameter():
    cfg = EnvConfig(n_robots=4)
    actor = make_actor(cfg)
    param = log_std(actor)
    assert isinstance(param, nn.Parameter) and param.shape == (2,)
    assert any(p is param for p in actor.parameters())
    torch.testing.assert_close(param.detach(), torch.full((2,), math.log(0.3 * cfg.max_speed)))
    a = actor(agents_td(raw_obs(cfg, B, 4)))[SCALE_KEY]
    b = actor(agents_td(raw_obs(cfg, B, 4) * 2.0))[SCALE_KEY]
    torch.testing.assert_close(a, b, rtol=0, atol=0)
    torch.testing.assert_close(a, param.detach().exp().expand(B, 4, 2))
    # it is updated alone: the mean does not depend on it, it gets a log-prob gradient
    obs = raw_obs(cfg, B, 4)
    loc_before = actor(agents_td(obs))[LOC_KEY]
    with torch.no_grad():
        param.add_(0.5)
    td = actor(agents_td(obs))
    torch.testing.assert_close(td[LOC_KEY], loc_before, rtol=0, atol=0)
    td[LOG_PROB_KEY].sum().backward()
    assert param.grad is not None and torch.isfinite(param.grad).all()


def test_deterministic_mode_returns_loc_and_random_mode_samples():
    cfg = EnvConfig(n_robots=4)
    actor = make_actor(cfg)
    obs = raw_obs(cfg, 1000, 4)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        td = actor(agents_td(obs))
    torch.testing.assert_close(td[ACTION_KEY], td[LOC_KEY], rtol=0, atol=0)
    torch.testing.assert_close(td[LOC_KEY], policy_net(actor)(obs), rtol=0, atol=0)
    td = actor(agents_td(obs))  # default: sample (on-policy exploration)
    noise = (td[ACTION_KEY] - td[LOC_KEY]) / (0.3 * cfg.max_speed)  # 8000 draws of N(0, 1)
    assert noise.abs().min() > 0
    assert abs(noise.std().item() - 1.0) < 0.05
    assert abs(noise.mean().item()) < 4 / math.sqrt(noise.numel())


def test_tanh_mean_bounds_the_mean_per_component():
    cfg = EnvConfig(n_robots=2)
    pi = PolicyNet(cfg, ModelConfig(tanh_mean=True))
    with torch.no_grad():
        pi.trunk[-1].weight.mul_(1e4)
    loc = pi(raw_obs(cfg, 256, 2))
    assert loc.abs().max() <= cfg.max_speed
    assert loc.abs().max() > 0.9 * cfg.max_speed


def test_linear_mean_is_the_default():
    cfg = EnvConfig(n_robots=2)
    pi = PolicyNet(cfg)
    with torch.no_grad():
        pi.trunk[-1].weight.mul_(1e4)
    assert pi(raw_obs(cfg, 256, 2)).abs().max() > cfg.max_speed


# ----------------------------------------------------------------------------- init, scaling


def _gram(weight: torch.Tensor) -> torch.Tensor:
    w = weight.detach().reshape(weight.shape[0], -1).double()
    return w @ w.T if w.shape[0] <= w.shape[1] else w.T @ w


def _check_orthogonal(layer: nn.Module, gain: float) -> None:
    gram = _gram(layer.weight)
    torch.testing.assert_close(gram, gain**2 * torch.eye(gram.shape[0], dtype=torch.float64),
                               rtol=0, atol=1e-5 * max(gain**2, 1.0))
    assert torch.count_nonzero(layer.bias) == 0


@pytest.mark.parametrize("n", [1, 4])
def test_orthogonal_init(n):
    cfg = EnvConfig(n_robots=n)
    pi = PolicyNet(cfg)
    hidden = [m for m in pi.encoder.modules() if isinstance(m, (nn.Conv1d, nn.Linear))]
    trunk = [m for m in pi.trunk if isinstance(m, nn.Linear)]
    assert len(hidden) == 3 and len(trunk) == 3
    for layer in hidden + trunk[:-1]:
        _check_orthogonal(layer, HIDDEN_GAIN)
    _check_orthogonal(trunk[-1], POLICY_OUT_GAIN)
    v = ValueNet(cfg)
    layers = [m for m in v.mlp if isinstance(m, nn.Linear)]
    assert len(layers) == 3  # two hidden FC and the output (D = 94 < 128 for N = 1: tall W)
    for layer in layers[:-1]:
        _check_orthogonal(layer, HIDDEN_GAIN)
    _check_orthogonal(layers[-1], VALUE_OUT_GAIN)


def test_initial_mean_is_small():
    cfg = EnvConfig(n_robots=4)
    loc = PolicyNet(cfg)(raw_obs(cfg, 256, 4))
    assert loc.abs().max() < 0.1 * cfg.max_speed


def test_observation_scaler_constants():
    cfg = EnvConfig(n_robots=3, max_speed=0.5, lidar_range=5.0)
    obs = raw_obs(cfg, 7)
    out = ObservationScaler(cfg)(obs)
    torch.testing.assert_close(out[:, :90], obs[:, :90])
    torch.testing.assert_close(out[:, 90:92], obs[:, 90:92] / 0.5)
    torch.testing.assert_close(out[:, 92:], obs[:, 92:] / 5.0)
    assert "scaler.scale" in PolicyNet(cfg).state_dict()


def test_critics_are_independent():
    cfg = EnvConfig(n_robots=3)
    v, vc = make_critic(cfg, "state_value"), make_critic(cfg, "cost_value")
    assert not {id(p) for p in v.parameters()} & {id(p) for p in vc.parameters()}
    assert v.out_keys == [STATE_VALUE_KEY] and vc.out_keys == [COST_VALUE_KEY]
    assert v.in_keys == [OBS_KEY]


def test_renormalize_keeps_every_value_and_moves_the_output_buffers():
    torch.manual_seed(0)
    net = ValueNet(EnvConfig(n_robots=3))
    obs = torch.rand(64, EnvConfig(n_robots=3).obs_dim, dtype=torch.float64) * 3
    net = net.double()
    for targets in (torch.randn(500, dtype=torch.float64) * 40 + 60,  # rewards-like
                    torch.zeros(7, dtype=torch.float64)):  # all-equal costs: the scale floor
        before = net(obs)
        scale = net.renormalize(targets)
        torch.testing.assert_close(net(obs), before, rtol=1e-12, atol=1e-10)
        assert float(net.out_loc) == pytest.approx(float(targets.mean()))
        assert scale == pytest.approx(max(float(targets.std()), 1.0)) == float(net.out_scale)


def test_centre_inputs_keeps_every_value_and_moves_each_centre_to_its_layers_mean_input():
    torch.manual_seed(0)
    cfg = EnvConfig(n_robots=3)
    net = ValueNet(cfg).double()
    widths = [cfg.obs_dim, *ModelConfig().value_hidden]
    assert [c.shape[0] for c in net.centres()] == widths
    assert all(not c.any() for c in net.centres())  # the paper's plain MLP
    probe = torch.rand(64, cfg.obs_dim, dtype=torch.float64) * 3
    for batch in (torch.rand(2, 50, cfg.obs_dim, dtype=torch.float64) * 5 + 1,
                  torch.rand(300, cfg.obs_dim, dtype=torch.float64)):
        before = net(probe)
        net.centre_inputs(batch)
        torch.testing.assert_close(net(probe), before, rtol=1e-12, atol=1e-10)
        # by hand, through the layers of the plain Sequential: each linear layer's mean input
        x = (batch * net.scaler.scale).reshape(-1, cfg.obs_dim)
        for layer, centre in zip(net.linear_layers, net.centres()):
            torch.testing.assert_close(centre, x.mean(0), rtol=0, atol=1e-12)
            x = torch.tanh(layer(x - centre))


def test_a_state_dict_without_centres_loads_as_the_plain_mlp():
    torch.manual_seed(0)
    cfg = EnvConfig(n_robots=3)
    old = ValueNet(cfg)
    state = {k: v for k, v in old.state_dict().items() if not k.startswith("centre")}  # saved before them
    assert set(old.state_dict()) - set(state) == {"centre0", "centre1", "centre2"}
    new = ValueNet(cfg)
    new.centre_inputs(torch.rand(16, cfg.obs_dim) + 1)
    new.load_state_dict(state)  # strict
    obs = torch.rand(16, cfg.obs_dim)
    assert all(not c.any() for c in new.centres()) and torch.equal(new(obs), old(obs))


def test_a_fit_on_raw_inputs_moves_the_first_layer_along_their_mean_and_a_centred_one_does_not(one_torch_thread):
    """The gradient of Eq. (11) by the first layer's weights is ``sum_i delta_i x_i^T``: with
    inputs of mean m, ``(sum_i delta_i) m`` is nearly all of it and every row moves along m;
    with centred inputs that term is 0 and what is left along m is the inputs' own spread
    (docs/DECISIONS.md, section 27)."""
    from connav_rl.objectives.cpo import CPOLoss
    from connav_rl.objectives.cpo_update import CPOUpdate

    cfg = EnvConfig(n_robots=3)
    obs = torch.rand(256, 3, cfg.obs_dim) * 0.5 + 0.5  # a common mean far from 0, as the lidar's
    td = TensorDict({OBS_KEY: obs}, batch_size=[256])
    target = 5 * torch.tanh(4 * (obs[..., :1] - 0.75)) + 3
    along_mean = {}
    for centre in (False, True):
        torch.manual_seed(0)
        critic = make_critic(cfg, "state_value")
        update = CPOUpdate(CPOLoss(make_actor(cfg), critic, constrained=False, lambda_e=0.0),
                           critic_iters=1, critic_line_search=None, critic_centre_inputs=centre)
        net = critic.module
        mean = (obs * net.scaler.scale).reshape(-1, cfg.obs_dim).mean(0)
        w0 = net.mlp[0].weight.detach().clone()
        update.fit_critic(critic, STATE_VALUE_KEY, target, td)
        if centre:
            torch.testing.assert_close(net.centre0, mean)
        step = net.mlp[0].weight.detach() - w0  # one plain L-BFGS step: minus the gradient, scaled
        along_mean[centre] = float((step @ (mean / mean.norm())).norm() / step.norm())
    assert along_mean[True] < 0.1 and along_mean[False] > 0.99, along_mean


def test_lbfgs_fit_explains_large_offset_returns(one_torch_thread):
    """Returns of mean 60 and std 20 (the scale of real connav returns): the critic must fit
    them, not collapse to a constant (what the unnormalised fit did)."""
    from connav_rl.objectives.cpo import CPOLoss
    from connav_rl.objectives.cpo_update import CPOUpdate

    torch.manual_seed(0)
    cfg = EnvConfig(n_robots=3)
    critic = make_critic(cfg, "state_value")
    update = CPOUpdate(CPOLoss(make_actor(cfg), critic, constrained=False, lambda_e=0.0))
    obs = torch.rand(512, 3, cfg.obs_dim)
    goal = obs[..., obs_layout(3)["goal"]]
    target = (60 + 20 * torch.tanh(3 * (goal[..., :1] - 0.5)) + 10 * goal[..., 1:]).detach()
    td = TensorDict({OBS_KEY: obs}, batch_size=[512])
    for _ in range(8):  # eight updates' fits of 20 iterations each
        update.fit_critic(critic, STATE_VALUE_KEY, target, td)
    with torch.no_grad():
        value = critic(td.copy()).get(STATE_VALUE_KEY)
    explained = 1 - float((target - value).var() / target.var())
    assert explained > 0.9, explained  # the old fit (no normalisation, fixed step) gave < 0


# ----------------------------------------------------------------------------- errors, helpers


def test_wrong_observation_width_is_a_clear_error():
    cfg = EnvConfig(n_robots=4)
    actor = make_actor(cfg)
    with pytest.raises(ValueError, match=r"\[\.\.\., 100\].*N = 4"):
        actor(agents_td(torch.zeros(B, 3, EnvConfig(n_robots=3).obs_dim)))


def test_bad_arguments():
    with pytest.raises(ValueError, match="name"):
        make_critic(EnvConfig(), "value")
    with pytest.raises(ValueError, match="same length"):
        ModelConfig(conv_channels=(32,))
    with pytest.raises(ValueError, match="init_std_ratio"):
        ModelConfig(init_std_ratio=0.0)
    with pytest.raises(ValueError, match="policy_hidden"):
        ModelConfig(policy_hidden=(128, 0))
    with pytest.raises(ValueError, match="too short"):
        LidarEncoder(4)
    cfg = ModelConfig(policy_hidden=[64, 32], conv_channels=[8, 8])  # Hydra hands lists over
    assert cfg.policy_hidden == (64, 32) and cfg.conv_channels == (8, 8)
    actor = make_actor(EnvConfig(n_robots=2), cfg)
    assert actor(agents_td(raw_obs(EnvConfig(n_robots=2), B, 2)))[LOC_KEY].shape == (B, 2, 2)


def test_shrink_to_norm():
    a = torch.tensor([[3.0, 4.0], [0.3, 0.4], [0.0, 0.0], [-0.7, 0.0]])
    out = shrink_to_norm(a, 0.7)
    expected = torch.tensor([[0.42, 0.56], [0.3, 0.4], [0.0, 0.0], [-0.7, 0.0]])
    torch.testing.assert_close(out, expected)
