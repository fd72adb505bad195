"""`CPOLoss` and its `CPOUpdate` on small stand-in networks: advantages and targets by hand,
episode statistics, the BC term, gradient isolation, the measured KL of a real update, exact
restoration on a rejected step, multi-robot layouts, and a constrained bandit where CPO keeps
the cost within the limit and TRPO does not.

The losses here use Table II's lambda_e = 0.1 and Algorithm 1's one-step TD advantages
unless a test says otherwise (`make_loss`).
"""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import (
    AddStateIndependentNormalScale,
    NormalParamExtractor,
    TensorDictModule,
)
from torch import nn
from torchrl.envs.utils import ExplorationType
from torchrl.modules import MLP, IndependentNormal, ProbabilisticActor, TanhNormal, ValueOperator

from connav_rl.objectives import CONNAV_KEYS, CPOCase, CPOLoss, CPOUpdate, CPOUpdateConfig
from connav_rl.objectives import cpo_update as update_module

UPDATE_FIELDS = {f.name for f in dataclasses.fields(CPOUpdateConfig)}

OBS, ACT = 5, 2
pytestmark = pytest.mark.usefixtures("one_torch_thread")


def make_actor(obs_dim=OBS, act_dim=ACT, group=None, dist=IndependentNormal, seed=0):
    torch.manual_seed(seed)
    key = (lambda k: k) if group is None else (lambda k: (group, k))
    net = nn.Sequential(MLP(in_features=obs_dim, out_features=2 * act_dim, num_cells=[16]),
                        NormalParamExtractor())
    module = TensorDictModule(net, in_keys=[key("observation")],
                              out_keys=[key("loc"), key("scale")])
    return ProbabilisticActor(module, in_keys={"loc": key("loc"), "scale": key("scale")},
                              out_keys=[key("action")], distribution_class=dist,
                              return_log_prob=True, log_prob_key=key("action_log_prob"),
                              default_interaction_type=ExplorationType.RANDOM)


def make_si_actor(obs_dim=OBS, act_dim=ACT, group=None, seed=0, extra=None):
    """N(MLP(obs), exp(log_std)) with a state-independent log std (the paper's head);
    ``extra`` is put between the MLP's layers (e.g. a LayerNorm the layerwise form refuses)."""
    torch.manual_seed(seed)
    key = (lambda k: k) if group is None else (lambda k: (group, k))
    layers = [nn.Linear(obs_dim, 16), nn.Tanh()] + ([extra] if extra is not None else []) + [
        nn.Linear(16, act_dim), AddStateIndependentNormalScale(act_dim, init_value=-0.5)]
    module = TensorDictModule(nn.Sequential(*layers), in_keys=[key("observation")],
                              out_keys=[key("loc"), key("scale")])
    return ProbabilisticActor(module, in_keys={"loc": key("loc"), "scale": key("scale")},
                              out_keys=[key("action")], distribution_class=IndependentNormal,
                              return_log_prob=True, log_prob_key=key("action_log_prob"),
                              default_interaction_type=ExplorationType.RANDOM)


def make_critic(out_key, obs_dim=OBS, group=None, seed=1):
    torch.manual_seed(seed)
    key = (lambda k: k) if group is None else (lambda k: (group, k))
    return ValueOperator(MLP(in_features=obs_dim, out_features=1, num_cells=[16]),
                         in_keys=[key("observation")], out_keys=[key(out_key)])


def constant_critic(value, out_key, obs_dim=OBS):
    lin = nn.Linear(obs_dim, 1)
    with torch.no_grad():
        lin.weight.zero_()
        lin.bias.fill_(value)
    return ValueOperator(lin, in_keys=["observation"], out_keys=[out_key])


def make_batch(actor, b=4, t=32, n_agents=None, seed=0, obs_dim=OBS, act_dim=ACT):
    """A rollout-shaped batch [B, T] (optionally with an agents group [B, T, N])."""
    g = torch.Generator().manual_seed(seed)
    lead = (b, t) if n_agents is None else (b, t, n_agents)
    obs = torch.randn(b, t + 1, *lead[2:], obs_dim, generator=g)
    done = torch.rand(b, t, 1, generator=g) < 0.1
    terminated = done & (torch.rand(b, t, 1, generator=g) < 0.5)
    reward = torch.randn(*lead, 1, generator=g)
    cost = (torch.rand(b, t, 1, generator=g) < 0.2).float()
    expert = 0.5 * torch.randn(*lead, act_dim, generator=g)
    if n_agents is None:
        td = TensorDict({"observation": obs[:, :-1], "expert_action": expert}, [b, t])
        nxt = {"observation": obs[:, 1:], "reward": reward}
    else:
        td = TensorDict({"agents": TensorDict({"observation": obs[:, :-1],
                                               "expert_action": expert}, lead)}, [b, t])
        nxt = {"agents": TensorDict({"observation": obs[:, 1:], "reward": reward}, lead)}
    nxt.update(cost=cost, done=done, terminated=terminated)
    td["next"] = TensorDict(nxt, [b, t])
    with torch.no_grad():
        actor(td)
    return td


def make_loss(actor=None, **kwargs):
    """A `CPOLoss` with lambda_e = 0.1 and one-step TD advantages unless ``kwargs`` say otherwise."""
    actor = actor or make_actor()
    kwargs = {"lambda_e": 0.1, "advantage": "td0", **kwargs}
    return CPOLoss(actor, make_critic("state_value", seed=1), make_critic("cost_value", seed=2),
                   **kwargs)


def make_update(actor=None, **kwargs):
    """A `CPOUpdate` of `make_loss`; ``kwargs`` go to the update's config or to the loss."""
    step = {k: kwargs.pop(k) for k in list(kwargs) if k in UPDATE_FIELDS}
    return CPOUpdate(make_loss(actor, **kwargs), **step)


def actor_state(loss):
    return [p.detach().clone() for p in loss.actor_network.parameters()]


def normal_params(actor, td):
    with torch.no_grad():
        dist = actor.get_dist(td.clone())
    return dist.base_dist.loc, dist.base_dist.scale


# ---------------------------------------------------------------- settings


def test_settings_have_one_source_the_algo_config_is_the_two_component_configs():
    from connav_rl.objectives import CPOLossConfig
    from connav_rl.schema import AlgoConfig

    loss_fields = [f.name for f in dataclasses.fields(CPOLossConfig)]
    own = {f.name for f in dataclasses.fields(AlgoConfig)} - set(loss_fields) - UPDATE_FIELDS
    # the training schedule, not the step
    assert own == {"name", "frames_per_batch", "bc_pretrain", "lambda_e_fade", "cost_window", "critic_batches"}
    assert not set(loss_fields) & UPDATE_FIELDS
    # from_config copies every field: a config whose every value differs from the defaults
    algo = AlgoConfig(lambda_e=0.3, constrained=False, cost_limit=0.2, gamma=0.9, gamma_c=0.95,
                      advantage="td0", gae_lambda=0.5, cost_gae_lambda=0.25, normalize_advantage=False,
                      center_cost_advantage=False, cost_units="episode", cost_terminal="end",
                      lagrangian_lr=0.5, bc_connected_horizon=7, max_kl=0.02, damping=0.2, cg_iters=4,
                      backtrack_coeff=0.5, max_backtracks=3, fvp_subsample=2, fisher="autograd", chunk_size=64,
                      debias_dual=False, recovery_fraction=0.5, infeasible_step="hold", critic_lr=0.2,
                      critic_iters=3, critic_history=4, critic_line_search=None, critic_centre_inputs=True)
    defaults = AlgoConfig()
    assert all(getattr(algo, f.name) != getattr(defaults, f.name) for f in dataclasses.fields(AlgoConfig)
               if f.name not in own)
    actor = make_actor()
    loss = CPOLoss.from_config(actor, make_critic("state_value"), make_critic("cost_value"), algo)
    update = CPOUpdate.from_config(loss, algo)
    for name in loss_fields:
        assert getattr(loss, name) == getattr(loss.config, name) == getattr(algo, name), name
    for name in UPDATE_FIELDS:
        assert getattr(update, name) == getattr(update.config, name) == getattr(algo, name), name


def test_bad_settings_are_named_and_change_nothing():
    loss = make_loss()
    with pytest.raises(TypeError, match="max_kl"):
        make_loss(max_kl=0.01)  # a step setting is not a loss setting
    with pytest.raises(TypeError, match="lambda_e"):
        CPOUpdate(loss, lambda_e=0.1)
    before = loss.config
    with pytest.raises(ValueError, match="^gamma must be in"):
        loss.gamma = 1.5
    assert loss.config is before and loss.gamma == 0.99
    loss.gamma = 0.5  # a valid write changes the one record
    assert loss.config.gamma == 0.5
    update = CPOUpdate(loss)
    with pytest.raises(ValueError, match="^max_kl must be > 0"):
        update.max_kl = -1.0
    assert update.config.max_kl == 0.01
    with pytest.raises(ValueError, match="^critic_centre_inputs must be true or false, got 'yes'"):
        update.critic_centre_inputs = "yes"
    assert update.config.critic_centre_inputs is False


# ---------------------------------------------------------------- advantages / targets / J_c


def test_one_step_td_advantages_and_discounted_return_targets_by_hand():
    gamma, gamma_c, v0, w0 = 0.5, 0.9, 2.0, 0.3
    actor = make_actor()
    loss = CPOLoss(actor, constant_critic(v0, "state_value"),
                   constant_critic(w0, "cost_value"), gamma=gamma, gamma_c=gamma_c,
                   cost_terminal="end", advantage="td0")
    r = torch.tensor([1.0, 2.0, 3.0, 4.0])
    c = torch.tensor([1.0, 0.0, 1.0, 1.0])
    done = torch.tensor([False, True, False, True])  # t=1 terminated, t=3 truncated
    term = torch.tensor([False, True, False, False])
    td = TensorDict({"observation": torch.randn(1, 4, OBS),
                     "next": {"observation": torch.randn(1, 4, OBS),
                              "reward": r.view(1, 4, 1), "cost": c.view(1, 4, 1),
                              "done": done.view(1, 4, 1), "terminated": term.view(1, 4, 1)}},
                    [1, 4])
    loss.compute_advantages(td)
    adv = r + gamma * (~term).float() * v0 - v0  # Algorithm 1, line 12
    cadv = c + gamma_c * (~term).float() * w0 - w0
    torch.testing.assert_close(td["advantage"].view(4), adv)
    torch.testing.assert_close(td["cost_advantage"].view(4), cadv)
    # Eq. (11): returns per episode; the truncated one bootstraps with V(o')
    g3 = r[3] + gamma * v0
    target = torch.stack([r[0] + gamma * r[1], r[1], r[2] + gamma * g3, g3])
    torch.testing.assert_close(td["value_target"].view(4), target)
    h3 = c[3] + gamma_c * w0
    ctarget = torch.stack([c[0] + gamma_c * c[1], c[1], c[2] + gamma_c * h3, h3])
    torch.testing.assert_close(td["cost_value_target"].view(4), ctarget)
    # the cost really uses gamma_c: with gamma it would differ
    assert not torch.allclose(ctarget, torch.stack(
        [c[0] + gamma * c[1], c[1], c[2] + gamma * (c[3] + gamma * w0), c[3] + gamma * w0]))
    # cost_terminal="continue" (default): the terminal step t=1 bootstraps V_c like a truncation
    loss.cost_terminal = "continue"
    loss.compute_advantages(td)
    torch.testing.assert_close(td["advantage"].view(4), adv)  # the reward keeps the termination
    torch.testing.assert_close(td["cost_advantage"].view(4), c + gamma_c * w0 - w0)
    h1 = c[1] + gamma_c * w0
    torch.testing.assert_close(td["cost_value_target"].view(4),
                               torch.stack([c[0] + gamma_c * h1, h1, c[2] + gamma_c * h3, h3]))


def test_gae_option_uses_torchrl_gae():
    from torchrl.objectives.value.functional import vec_generalized_advantage_estimate

    actor = make_actor()
    loss = make_loss(actor, advantage="gae", gae_lambda=0.9)
    td = make_batch(actor)
    loss.compute_advantages(td)
    with torch.no_grad():
        v = loss.critic_network(td.select("observation").copy())["state_value"]
        nv = loss.critic_network(td["next"].select("observation").copy())["state_value"]
    adv, _ = vec_generalized_advantage_estimate(
        0.99, 0.9, v, nv, td["next", "reward"], td["next", "done"], td["next", "terminated"],
        time_dim=1)
    torch.testing.assert_close(td["advantage"], adv)


def test_cost_gae_lambda_sets_the_cost_estimator_alone():
    """cost_gae_lambda=0: reward advantages GAE(0.9), cost advantages the one-step TD error."""
    from torchrl.objectives.value.functional import vec_generalized_advantage_estimate

    actor = make_actor()
    loss = make_loss(actor, advantage="gae", gae_lambda=0.9, cost_gae_lambda=0.0)
    td = make_batch(actor)
    loss.compute_advantages(td)
    nxt = td["next"]
    with torch.no_grad():
        v = loss.critic_network(td.select("observation").copy())["state_value"]
        nv = loss.critic_network(nxt.select("observation").copy())["state_value"]
        vc = loss.cost_critic_network(td.select("observation").copy())["cost_value"]
        nvc = loss.cost_critic_network(nxt.select("observation").copy())["cost_value"]
    adv, _ = vec_generalized_advantage_estimate(
        0.99, 0.9, v, nv, nxt["reward"], nxt["done"], nxt["terminated"], time_dim=1)
    torch.testing.assert_close(td["advantage"], adv)
    # by hand: A_c = c + gamma_c (1 - terminated) V_c(o') - V_c(o)
    td_error = nxt["cost"] + 0.999 * nvc - vc  # cost_terminal="continue": no terminal for the cost
    torch.testing.assert_close(td["cost_advantage"], td_error)
    # None follows gae_lambda for both
    same = make_loss(actor, advantage="gae", gae_lambda=0.9)
    same.cost_critic_network.load_state_dict(loss.cost_critic_network.state_dict())
    same.compute_advantages(td2 := make_batch(actor))
    cadv, _ = vec_generalized_advantage_estimate(
        0.999, 0.9, vc, nvc, nxt["cost"], nxt["done"], torch.zeros_like(nxt["terminated"]), time_dim=1)
    torch.testing.assert_close(td2["cost_advantage"], cadv)
    with pytest.raises(ValueError, match="cost_gae_lambda"):
        make_loss(actor, cost_gae_lambda=1.5)


def test_lagrangian_step_and_penalized_advantage_by_hand():
    from connav_rl.objectives.cpo import lagrangian_step, penalized_advantage

    assert lagrangian_step(0.5, 30.1, 0.1, 0.01) == pytest.approx(0.8)  # 0.5 + 0.01 * 30
    assert lagrangian_step(0.1, 0.0, 0.1, 2.0) == 0.0  # never below zero
    adv, cadv = torch.tensor([1.0, -1.0]), torch.tensor([2.0, 0.0])
    torch.testing.assert_close(penalized_advantage(adv, cadv, 0.0), adv)
    h = 1 / math.sqrt(2)  # A_c centred [1, -1], divided by its std sqrt(2)
    torch.testing.assert_close(penalized_advantage(adv, cadv, 1.0), torch.tensor([(1 - h) / 2, (-1 + h) / 2]))
    team = torch.tensor([[[2.0]], [[0.0]]])  # a team entry [T, 1, 1] broadcast over 3 robots
    out = penalized_advantage(torch.zeros(2, 3, 1), team, 3.0)
    z = 1 / math.sqrt(6 / 5)  # the 6 broadcast entries, centred to +-1, std sqrt(6 / 5)
    torch.testing.assert_close(out, torch.tensor([-3 * z / 4, 3 * z / 4]).view(2, 1, 1).expand(2, 3, 1))


def test_lagrangian_update_raises_the_multiplier_and_steps_on_the_penalised_advantages():
    actor = make_actor()
    with pytest.raises(ValueError, match="lagrangian_lr"):
        make_loss(actor, lagrangian_lr=0.1)  # constrained=True: the penalty or CPO, not both
    assert "lagrange_multiplier" not in make_loss(actor, constrained=False).state_dict()
    lag = make_loss(actor, constrained=False, lagrangian_lr=0.5, cost_limit=0.1)
    batch = make_batch(actor, b=8, t=64)
    j_c = lag.cost_stats(batch).episode_cost
    kappa = 0.5 * (j_c - 0.1)  # one dual-ascent step from 0
    assert kappa > 0
    # the BC term is divided by 1 + kappa like the advantages, so the penalty can outweigh it
    ref = make_loss(make_actor(), constrained=False, normalize_advantage=False,
                    lambda_e=0.1 / (1 + kappa))
    ref.actor_network.load_state_dict(actor.state_dict())
    lag.compute_advantages(batch)
    adv = batch["advantage"]
    manual = batch.clone()
    manual["advantage"] = penalized_advantage_reference(
        (adv - adv.mean()) / (adv.std() + 1e-8), batch["cost_advantage"], kappa)
    out = CPOUpdate(lag).step(batch, fit_critics=False)
    assert float(out["lagrange_multiplier"]) == pytest.approx(kappa)
    assert float(lag.state_dict()["lagrange_multiplier"]) == pytest.approx(kappa)
    assert int(out["cpo_case"]) == CPOCase.TRPO and bool(out["step_accepted"])
    # the same TRPO update on the hand-made advantages lands on the same parameters
    ref.compute_advantages = lambda td: td  # keep them
    CPOUpdate(ref).step(manual, fit_critics=False)
    moved = False
    for p_lag, p_ref, p0 in zip(lag.actor_network.parameters(), ref.actor_network.parameters(),
                                make_actor().parameters(), strict=True):
        torch.testing.assert_close(p_lag, p_ref, rtol=1e-4, atol=1e-6)
        moved |= not torch.equal(p_lag, p0)
    assert moved


def penalized_advantage_reference(adv, cadv, kappa):
    """float64 reference of the penalised advantage (element loops, no broadcasting helper)."""
    a = adv.double().flatten().tolist()
    c = cadv.double().expand_as(adv).flatten().tolist()
    mean = sum(c) / len(c)
    std = math.sqrt(sum((x - mean) ** 2 for x in c) / (len(c) - 1))
    out = [(ai - kappa * (ci - mean) / (std + 1e-8)) / (1 + kappa) for ai, ci in zip(a, c, strict=True)]
    return torch.tensor(out, dtype=adv.dtype).view_as(adv)


def test_per_episode_statistics_count_episodes_and_discount_inside_each_episode():
    loss = make_loss(gamma_c=0.9, cost_units="episode")
    cost = torch.tensor([[1.0, 1.0, 0.0, 1.0, 1.0], [0.0, 1.0, 0.0, 0.0, 1.0]])
    done = torch.zeros(2, 5, dtype=torch.bool)
    done[0, 1] = done[0, 4] = True  # stream 0: episodes [0, 1] and [2, 4]
    td = TensorDict({"next": {"cost": cost.unsqueeze(-1), "done": done.unsqueeze(-1)}}, [2, 5])
    stats = loss.cost_stats(td)
    tau = torch.tensor([[0, 1, 0, 1, 2], [0, 1, 2, 3, 4]], dtype=torch.float32)
    assert stats.normaliser == 2.0
    torch.testing.assert_close(stats.weights[..., 0], 0.9**tau)
    assert stats.episode_cost == pytest.approx(float((0.9**tau * cost).sum()) / 2)
    # an explicit step counter (TorchRL's StepCounter) wins over counting inside the batch
    td["step_count"] = (tau + 10).unsqueeze(-1)
    assert loss.cost_stats(td).episode_cost == pytest.approx(
        float((0.9 ** (tau + 10) * cost).sum()) / 2)
    # no episode ends: every stream counts as one (partial) trajectory
    td = TensorDict({"next": {"cost": cost.unsqueeze(-1),
                              "done": torch.zeros(2, 5, 1, dtype=torch.bool)}}, [2, 5])
    assert loss.cost_stats(td).normaliser == 2.0


def test_per_step_statistics_are_the_fraction_of_disconnected_team_steps():
    loss = make_loss(gamma_c=0.9)  # cost_units="step" by default
    cost = torch.tensor([[1.0, 1.0, 0.0, 1.0, 1.0], [0.0, 1.0, 0.0, 0.0, 1.0]])
    done = torch.zeros(2, 5, 1, dtype=torch.bool)
    done[0, 1] = True
    td = TensorDict({"next": {"cost": cost.unsqueeze(-1), "done": done}}, [2, 5])
    stats = loss.cost_stats(td)
    assert stats.episode_cost == pytest.approx(6 / 10)  # 6 of the 10 team steps disconnected
    assert stats.normaliser == 10.0
    torch.testing.assert_close(stats.weights, torch.ones(2, 5, 1))
    with pytest.raises(ValueError, match="cost_units"):
        make_loss(cost_units="trajectory")
    with pytest.raises(ValueError, match="cost_terminal"):
        make_loss(cost_terminal="stop")


def test_collision_charge_by_hand_and_against_a_float64_sum():
    from connav_rl.objectives.cpo import collision_charge

    out = collision_charge(torch.tensor([True, False, True]), gamma_c=0.95)
    assert out.tolist() == pytest.approx([19.0, 0.0, 19.0])  # 0.95 / 0.05
    series = math.fsum(0.9**k for k in range(1, 2000))  # disconnected at every later step
    assert collision_charge(torch.tensor([True]), gamma_c=0.9).item() == pytest.approx(series, rel=1e-6)


def test_absorbing_is_the_end_rule_with_the_charge_added_to_the_cost():
    actor = make_actor()
    loss = make_loss(actor, advantage="gae", cost_terminal="absorbing", gamma_c=0.95)
    plain = make_loss(actor, advantage="gae", cost_terminal="end", gamma_c=0.95)
    plain.load_state_dict(loss.state_dict())
    td = make_batch(actor, b=3, t=32)
    g = torch.Generator().manual_seed(5)
    nxt = td["next"]
    nxt["collision"] = nxt["terminated"] | (torch.rand(3, 32, 1, generator=g) < 0.05)  # not done: no charge
    added = td.clone()
    for i in range(3):
        for t in range(32):
            if bool(nxt["collision"][i, t, 0] and nxt["done"][i, t, 0]):
                added["next", "cost"][i, t, 0] += 0.95 / 0.05
    assert int((nxt["collision"] & nxt["done"]).sum()) > 0
    assert loss.cost_stats(td).episode_cost == pytest.approx(plain.cost_stats(added).episode_cost, rel=1e-6)
    assert loss.cost_stats(td).episode_cost > plain.cost_stats(td).episode_cost
    loss.compute_advantages(td)
    plain.compute_advantages(added)
    for key in ("cost_advantage", "cost_value_target", "advantage", "value_target"):
        torch.testing.assert_close(td[key], added[key])
    assert ("next", "collision") in loss.in_keys and ("next", "collision") not in plain.in_keys


# ---------------------------------------------------------------- forward


def test_forward_terms_bc_term_and_detached_diagnostics():
    actor = make_actor()
    loss = make_loss(actor, lambda_e=0.3, cost_limit=0.1)
    td = make_batch(actor)
    out = loss(td)
    assert set(loss.out_keys) <= set(out.keys())
    for key in ("kl", "entropy", "bc_mse", "episode_cost", "constraint_violation"):
        assert not out[key].requires_grad, key
    for key in ("loss_objective", "loss_bc", "loss_cost", "loss_critic", "loss_cost_critic"):
        assert out[key].requires_grad and torch.isfinite(out[key]), key
    loc, _ = normal_params(actor, td)
    bc = (td["expert_action"] - loc).pow(2).sum(-1).mean()  # Eq. (9)
    torch.testing.assert_close(out["bc_mse"], bc)
    torch.testing.assert_close(out["loss_bc"].detach(), 0.3 * bc)
    # at the old parameters rho = 1 and the standardised advantage has mean 0
    assert abs(float(out["loss_objective"].detach())) < 1e-5
    assert abs(float(out["kl"])) < 1e-6
    assert float(out["constraint_violation"]) == pytest.approx(float(out["episode_cost"]) - 0.1)


def connected_ahead_loops(cost, done, horizon):
    """Slow reference of `connected_ahead`: walk each step's own episode forward in Python."""
    b, t_len = cost.shape
    out = torch.zeros(b, t_len, dtype=torch.bool)
    for i in range(b):
        for t in range(t_len):
            keep = True
            for k in range(horizon):
                if t + k >= t_len:
                    break
                if cost[i, t + k] > 0:
                    keep = False
                    break
                if done[i, t + k]:
                    break
            out[i, t] = keep
    return out


def test_connected_ahead_by_hand_and_against_python_loops():
    from connav_rl.objectives.cpo import connected_ahead

    cost = torch.tensor([[0., 0., 0., 1., 0., 0.]])
    done = torch.tensor([[False, True, False, False, False, False]])
    # H = 2: t = 0 sees 0, 0; t = 1 ends its episode; t = 2 sees the disconnection at 3
    assert connected_ahead(cost, done, 2).tolist() == [[True, True, False, False, True, True]]
    assert connected_ahead(cost, done, 1).tolist() == [[True, True, True, False, True, True]]
    g = torch.Generator().manual_seed(3)
    for horizon in (1, 2, 5, 40):
        cost = (torch.rand(6, 30, generator=g) < 0.1).float()
        done = torch.rand(6, 30, generator=g) < 0.15
        assert torch.equal(connected_ahead(cost, done, horizon), connected_ahead_loops(cost, done, horizon))


def test_bc_connected_horizon_counts_j_bc_only_where_the_team_stays_connected():
    actor = make_actor(group="agents")
    loss = CPOLoss(actor, make_critic("state_value", group="agents"),
                   make_critic("cost_value", group="agents", seed=2), lambda_e=0.1, advantage="td0",
                   bc_connected_horizon=3)
    loss.set_keys(**{k: v for k, v in CONNAV_KEYS.items() if k != "episode_step"})
    td = make_batch(actor, n_agents=3)
    out = loss(td.clone())
    with torch.no_grad():
        loc = actor.get_dist(td.clone()).base_dist.loc  # [B, T, N, A]
    err = (td["agents", "expert_action"] - loc).pow(2).sum(-1)  # Eq. (9) per robot-transition
    keep = connected_ahead_loops(td["next", "cost"][..., 0], td["next", "done"][..., 0], 3)
    assert 0 < float(keep.float().mean()) < 1  # the batch has both kinds of step
    expected = (err * keep[..., None]).sum() / err.numel()
    torch.testing.assert_close(out["bc_mse"], expected)
    assert float(out["bc_mse"]) < float(err.mean())
    res = CPOUpdate(loss).step(td.clone())
    assert float(res["bc_share"]) == pytest.approx(float(keep.float().mean()))
    with pytest.raises(ValueError, match="bc_connected_horizon"):
        make_loss(bc_connected_horizon=-1)


def test_lambda_e_zero_needs_no_expert_and_positive_lambda_e_does():
    actor = make_actor()
    td = make_batch(actor)
    del td["expert_action"]
    out = make_loss(actor, lambda_e=0.0)(td.clone())
    assert float(out["loss_bc"]) == 0.0
    with pytest.raises(KeyError, match="expert"):
        make_loss(actor, lambda_e=0.1)(td.clone())
    with pytest.raises(ValueError):
        CPOLoss(actor, make_critic("state_value"), None, constrained=True)


def test_lambda_e_zero_with_an_expert_measures_bc_and_takes_no_gradient_from_it():
    """A faded BC term (lambda_e = 0, expert actions still labelled): J_BC is logged, -L is the surrogate's."""
    actor = make_actor()
    td = make_batch(actor)
    loss = make_loss(actor, lambda_e=0.0)
    out = loss(td.clone())
    loc, _ = normal_params(actor, td)
    torch.testing.assert_close(out["bc_mse"], (td["expert_action"] - loc).pow(2).sum(-1).mean())  # Eq. (9)
    assert float(out["bc_mse"]) > 0 and float(out["loss_bc"]) == 0.0
    assert not out["loss_bc"].requires_grad  # detached: no backward through the BC error
    assert tuple(loss.in_keys).count("expert_action") == 0
    loss.lambda_e = 0.1  # a write resets the keys, which then ask for the expert action
    assert "expert_action" in loss.in_keys
    loss.lambda_e = 0.0

    def actor_grad(batch):
        for p in loss.parameters():
            p.grad = None
        terms = loss(batch)
        (terms["loss_objective"] + terms["loss_bc"]).backward()
        return [p.grad.clone() for p in loss.actor_network.parameters()]

    without = td.clone()
    del without["expert_action"]
    for with_expert, alone in zip(actor_grad(td.clone()), actor_grad(without), strict=True):
        torch.testing.assert_close(with_expert, alone)


def test_gradient_isolation():
    actor = make_actor()
    loss = make_loss(actor, lambda_e=0.2)
    td = make_batch(actor)
    groups = {
        "actor": list(loss.actor_network.parameters()),
        "critic": list(loss.critic_network.parameters()),
        "cost_critic": list(loss.cost_critic_network.parameters()),
    }
    reaches = {"loss_objective": "actor", "loss_bc": "actor", "loss_cost": "actor",
               "loss_critic": "critic", "loss_cost_critic": "cost_critic"}
    for key, owner in reaches.items():
        for p in loss.parameters():
            p.grad = None
        out = loss(td.clone())
        out[key].backward()
        for name, params in groups.items():
            touched = any(p.grad is not None and p.grad.abs().sum() > 0 for p in params)
            assert touched is (name == owner), (key, name)


# ---------------------------------------------------------------- update


@pytest.mark.parametrize("kwargs", [dict(), dict(constrained=False), dict(fvp_subsample=1),
                                    dict(chunk_size=None), dict(lambda_e=0.0, advantage="gae"),
                                    dict(actor="si"), dict(actor="si", fvp_subsample=1),
                                    dict(actor="si", fisher="analytic"), dict(debias_dual=False)],
                         ids=["cpo_bc", "trpo_bc", "exact_fvp", "one_chunk", "cpo_gae",
                              "layerwise_fisher", "layerwise_exact_fvp", "analytic_fisher", "same_sample_dual"])
def test_real_update_keeps_the_measured_kl_within_eta(kwargs):
    kwargs = dict(kwargs)
    actor = make_si_actor() if kwargs.pop("actor", None) == "si" else make_actor()
    update = make_update(actor, max_kl=0.01, **kwargs)
    td = make_batch(actor, b=8, t=64)
    loc0, scale0 = normal_params(actor, td)
    out = update.step(td)
    loc1, scale1 = normal_params(actor, td)
    kl = torch.distributions.kl_divergence(torch.distributions.Normal(loc0, scale0),
                                           torch.distributions.Normal(loc1, scale1))
    kl = float(kl.sum(-1).mean())  # measured independently of the loss module
    assert bool(out["step_accepted"])
    assert 1e-4 < kl <= 0.01 * (1 + 1e-5)
    assert float(out["kl"]) == pytest.approx(kl, rel=1e-4)
    assert float(out["surrogate_improvement"]) > 0 or not CPOCase(
        int(out["cpo_case"])).current_policy_feasible
    if kwargs.get("constrained", True) is False:
        assert int(out["cpo_case"]) == CPOCase.TRPO
    assert float(out["loss_critic_fitted"]) < float(out["loss_critic"])
    assert float(out["loss_cost_critic_fitted"]) < float(out["loss_cost_critic"])


def test_explained_variance_hand_computed():
    target = torch.tensor([0.0, 2.0])  # population variance 1
    assert update_module.explained_variance(0.5, target) == pytest.approx(0.5)
    assert update_module.explained_variance(1.0, target) == pytest.approx(0.0)
    assert update_module.explained_variance(3.0, target) == pytest.approx(-2.0)
    assert update_module.explained_variance(0.0, torch.ones(3)) == 0.0
    assert update_module.explained_variance(0.1, torch.ones(3)) == float("-inf")


def test_step_reports_the_critics_explained_variance_before_their_fit():
    import copy

    import numpy as np
    actor = make_actor()
    update = make_update(actor, max_kl=0.01)
    loss, tk = update.loss, update.loss.tensor_keys
    td = make_batch(actor, b=8, t=64)
    critics = {"critic": (copy.deepcopy(loss.critic_network), tk.value, tk.value_target),
               "cost_critic": (copy.deepcopy(loss.cost_critic_network), tk.cost_value,
                               tk.cost_value_target)}
    out = update.step(td)
    for name, (critic0, vkey, tkey) in critics.items():
        with torch.no_grad():
            pred = critic0(td.select(*critic0.in_keys).clone()).get(vkey).double().numpy().ravel()
        target = td.get(tkey).double().numpy().ravel()  # the targets the step computed
        expected = 1.0 - np.mean((pred - target) ** 2) / np.var(target)
        assert float(out[f"ev_{name}"]) == pytest.approx(expected, rel=1e-4, abs=1e-5)


def test_chunked_update_equals_the_one_chunk_update():
    import copy

    actor = make_actor()
    base = make_update(actor, lambda_e=0.2, fvp_subsample=2)
    td = make_batch(actor)
    results, states = [], []
    for chunk_size in (None, 24):  # 24 samples: chunks of 24 rows, uneven last chunk
        update = copy.deepcopy(base)
        update.config.chunk_size = chunk_size
        results.append(update.step(td.clone(), fit_critics=False))
        states.append([p.detach().clone() for p in update.loss.actor_network.parameters()])
    for key in ("loss_objective", "loss_bc", "loss_cost", "lambda", "nu", "kl", "step_fraction",
                "entropy"):
        torch.testing.assert_close(results[0][key], results[1][key], rtol=1e-4, atol=1e-6)
    for p, q in zip(*states):
        torch.testing.assert_close(p, q, rtol=1e-4, atol=1e-6)
    # and update's pre-step terms are forward's
    out = copy.deepcopy(base.loss)(td.clone())
    for key in ("loss_objective", "loss_bc", "loss_cost", "bc_mse", "entropy"):
        torch.testing.assert_close(out[key].detach(), results[0][key], rtol=1e-4, atol=1e-6)


def test_debiased_dual_on_a_batch_of_two_identical_halves_is_the_plain_update():
    """With the second half of the streams a copy of the first, both halves' g and b equal
    the whole batch's, so the cross-fitted r and s are the sample ones and every output and
    the new parameters match the same-sample update; on a generic batch they differ."""
    import copy

    actor = make_actor()
    one = make_batch(actor, b=2, t=48)
    twin = torch.cat([one, one.clone()], 0)  # [4, 48]: envs 2, 3 repeat envs 0, 1
    base = make_update(actor, lambda_e=0.2, chunk_size=48, debias_dual=False)
    outs, states = [], []
    for debias in (False, True):
        update = copy.deepcopy(base)
        update.config.debias_dual = debias
        outs.append(update.step(twin.clone(), fit_critics=False))
        states.append([p.detach().clone() for p in update.loss.actor_network.parameters()])
    for key in ("q", "r", "s", "lambda", "nu", "kl", "cpo_case", "step_fraction"):
        torch.testing.assert_close(outs[0][key], outs[1][key], rtol=1e-4, atol=1e-7)
    torch.testing.assert_close(outs[1]["r_dual"], outs[1]["r"], rtol=1e-4, atol=1e-7)
    torch.testing.assert_close(outs[1]["s_dual"], outs[1]["s"], rtol=1e-4, atol=1e-7)
    for p, q in zip(*states):
        torch.testing.assert_close(p, q, rtol=1e-4, atol=1e-6)
    generic = make_batch(actor, b=4, t=48)
    update = copy.deepcopy(base)
    update.config.debias_dual = True
    res = update.step(generic.clone(), fit_critics=False)
    # independent halves: no same-sample term, so s~ is far below the one-batch s
    assert float(res["s_dual"]) < 0.5 * float(res["s"])


def test_rejected_step_restores_the_actor_bit_for_bit_and_critic_fits_touch_only_critics(
        monkeypatch):
    actor = make_actor()
    loss = make_loss(actor)
    td = make_batch(actor)
    real_step = update_module.cpo_step

    def huge_step(*args, **kwargs):
        x, case, info = real_step(*args, **kwargs)
        return 1e4 * x, case, info  # far outside the trust region at every backtrack

    monkeypatch.setattr(update_module, "cpo_step", huge_step)
    before = actor_state(loss)
    critics = [p.detach().clone() for p in loss.critic_network.parameters()]
    out = CPOUpdate(loss).step(td)
    assert not bool(out["step_accepted"]) and float(out["kl"]) == 0.0
    for p, q in zip(loss.actor_network.parameters(), before):
        assert torch.equal(p.detach().view(torch.int32), q.view(torch.int32))
    assert any(not torch.equal(p, q) for p, q in zip(loss.critic_network.parameters(), critics))


def test_hold_keeps_the_actor_bit_for_bit_where_the_recovery_step_moves_it():
    # J_c = 0.2 per step against d = 0.02 with a tiny trust region: no point is feasible
    outs, moved = {}, {}
    for mode in ("recovery", "hold"):
        actor = make_actor()
        update = make_update(actor, max_kl=1e-6, infeasible_step=mode)
        before = actor_state(update.loss)
        outs[mode] = update.step(make_batch(actor), fit_critics=False)
        moved[mode] = any(not torch.equal(p.detach(), q) for p, q in zip(actor.parameters(), before))
    assert int(outs["recovery"]["cpo_case"]) == CPOCase.INFEASIBLE_RECOVERY and moved["recovery"]
    assert bool(outs["recovery"]["step_accepted"]) and float(outs["recovery"]["kl"]) > 0
    hold = outs["hold"]
    assert int(hold["cpo_case"]) == CPOCase.HOLD and not moved["hold"]
    assert not bool(hold["step_accepted"]) and int(hold["backtracks"]) == 0 and float(hold["kl"]) == 0.0
    assert float(hold["predicted_kl"]) == 0.0 and float(hold["surrogate_improvement"]) == 0.0
    assert float(hold["cost_surrogate_change"]) == 0.0
    for key in ("episode_cost", "q", "s", "s_dual"):  # the same batch statistics either way
        assert float(hold[key]) == float(outs["recovery"][key])


def test_bc_only_update_moves_the_mean_towards_the_expert():
    actor = make_actor()
    loss = make_loss(actor, lambda_e=1.0, constrained=False)
    td = make_batch(actor)
    td["next", "reward"].zero_()  # no RL signal: g is the BC gradient alone
    loss.critic_network = constant_critic(0.0, "state_value")
    bc0 = float(loss(td.clone())["bc_mse"])
    CPOUpdate(loss).step(td, fit_critics=False)
    assert float(loss(td.clone())["bc_mse"]) < bc0


def test_multi_robot_layout_sums_robot_ratios_in_the_cost_surrogate():
    n = 3
    actor = make_actor(group="agents")
    loss = CPOLoss(actor, make_critic("state_value", group="agents"),
                   make_critic("cost_value", group="agents", seed=2),
                   center_cost_advantage=False, cost_units="episode", lambda_e=0.1, advantage="td0")
    loss.set_keys(**{k: v for k, v in CONNAV_KEYS.items() if k != "episode_step"})
    td = make_batch(actor, n_agents=n)
    out = loss(td.clone())
    loss.compute_advantages(td)
    assert td["agents", "cost_advantage"].shape == (4, 32, n, 1)
    stats = loss.cost_stats(td)
    # rho = 1 at the old parameters: C = sum_{t, i} gamma_c^tau A_c{t,i} / n_episodes
    expected = (stats.weights.unsqueeze(-2) * td["agents", "cost_advantage"]).sum()
    torch.testing.assert_close(out["loss_cost"].detach(), expected / stats.normaliser)
    # per step: C = sum_{t, i} A_c{t,i} / T, the robots summed, the team steps averaged
    loss.config.cost_units = "step"
    out = loss(td.clone())
    torch.testing.assert_close(out["loss_cost"].detach(),
                               td["agents", "cost_advantage"].sum() / (4 * 32))
    res = CPOUpdate(loss).step(td)
    assert bool(res["step_accepted"]) and float(res["kl"]) <= 0.01


def test_tanh_normal_actor_plugs_in():
    actor = make_actor(dist=TanhNormal)
    update = make_update(actor, lambda_e=0.0)
    out = update.step(make_batch(actor))
    assert 0.0 < float(out["kl"]) <= 0.01


# ---------------------------------------------------------------- Fisher products


def test_auto_fisher_picks_the_product_that_fits_the_policy():
    from connav_rl.objectives.fisher import UnsupportedPolicy

    cases = [(make_si_actor(), "layerwise"), (make_actor(), "autograd"),
             (make_actor(dist=TanhNormal), "autograd"),
             (make_si_actor(extra=nn.LayerNorm(16)), "analytic")]
    for actor, expected in cases:
        update = make_update(actor, lambda_e=0.0)
        update.step(make_batch(actor), fit_critics=False)
        assert update.last_fisher == expected
    with pytest.raises(UnsupportedPolicy):
        actor = make_actor()
        make_update(actor, fisher="layerwise").step(make_batch(actor), fit_critics=False)
    with pytest.raises(ValueError, match="fisher"):
        make_update(fisher="exact")


@pytest.mark.parametrize("k", [1, 3])
def test_every_fisher_product_gives_the_same_step_on_every_kth_timestep(monkeypatch, k):
    import copy

    actor = make_si_actor()
    base = make_update(actor, lambda_e=0.2, fvp_subsample=k, chunk_size=40)
    td = make_batch(actor, b=4, t=30)
    captured = {}
    real_step = update_module.cpo_step

    def spy(g, b, c, fvp, max_kl, **kwargs):  # at theta_old, before the line search
        captured["hv"] = fvp(v)
        out = real_step(g, b, c, fvp, max_kl, **kwargs)
        captured["x"] = out[0]
        return out

    monkeypatch.setattr(update_module, "cpo_step", spy)
    # the truth: the KL Hessian by double backward on rows 0, k, 2k, ... of the flat batch
    rows = td.reshape(-1)[::k]
    dist = actor.get_dist(rows.clone())
    with torch.no_grad():
        old = actor.get_dist(rows.clone())
    kl = torch.distributions.kl_divergence(old, dist).mean()
    params = list(actor.parameters())
    grad = torch.autograd.grad(kl, params, create_graph=True)
    grad = torch.cat([gr.reshape(-1) for gr in grad])
    v = torch.randn(grad.numel(), generator=torch.Generator().manual_seed(0))
    truth = torch.cat([h.reshape(-1) for h in torch.autograd.grad(grad @ v, params)])
    steps, states = {}, {}
    for fisher in ("layerwise", "analytic", "autograd"):
        update = copy.deepcopy(base)
        update.config.fisher = fisher
        update.step(td.clone(), fit_critics=False)
        assert update.last_fisher == fisher
        torch.testing.assert_close(captured["hv"], truth, rtol=1e-4, atol=1e-6)
        steps[fisher] = captured["x"]
        states[fisher] = [p.detach().clone() for p in update.loss.actor_network.parameters()]
    for fisher in ("analytic", "autograd"):
        torch.testing.assert_close(steps[fisher], steps["layerwise"], rtol=1e-4, atol=1e-6)
        for p, q in zip(states[fisher], states["layerwise"]):
            torch.testing.assert_close(p, q, rtol=1e-4, atol=1e-6)
    if k > 1:  # the subsample is really used: the full-batch Fisher differs
        full = copy.deepcopy(base)
        full.config.fvp_subsample = 1
        full.step(td.clone(), fit_critics=False)
        assert not torch.allclose(captured["hv"], truth, rtol=1e-3, atol=1e-5)


# ---------------------------------------------------------------- constrained bandit


def _bandit_actor(mu0=-1.0, sigma0=0.5):
    lin = nn.Linear(1, 1)
    with torch.no_grad():
        lin.weight.zero_()
        lin.bias.fill_(mu0)
    head = AddStateIndependentNormalScale(1, scale_mapping="exp", init_value=math.log(sigma0))
    module = TensorDictModule(nn.Sequential(lin, head), in_keys=["observation"],
                              out_keys=["loc", "scale"])
    return ProbabilisticActor(module, in_keys=["loc", "scale"], out_keys=["action"],
                              distribution_class=IndependentNormal, return_log_prob=True,
                              default_interaction_type=ExplorationType.RANDOM)


def _bandit_batch(actor, n=1000):
    """One-step episodes: reward = a (bigger is better), cost = 1[a > 0] (limit d = 0.1)."""
    td = TensorDict({"observation": torch.zeros(1, n, 1)}, [1, n])
    with torch.no_grad():
        actor(td)
    a = td["action"]
    td["next"] = TensorDict({"observation": torch.zeros(1, n, 1), "reward": a.clone(),
                             "cost": (a > 0).float(), "done": torch.ones(1, n, 1, dtype=bool),
                             "terminated": torch.ones(1, n, 1, dtype=bool)}, [1, n])
    return td


def _cost_rate(actor):
    td = TensorDict({"observation": torch.zeros(1, 1)}, [1])
    with torch.no_grad():
        dist = actor.get_dist(td)
    mu, sigma = float(dist.base_dist.loc), float(dist.base_dist.scale)
    return 0.5 * (1 + math.erf(mu / (sigma * math.sqrt(2)))), mu  # P(a > 0), E[reward]


def _train_bandit(constrained, iters=25):
    torch.manual_seed(0)
    actor = _bandit_actor()
    critic = ValueOperator(nn.Linear(1, 1), in_keys=["observation"], out_keys=["state_value"])
    cost_critic = ValueOperator(nn.Linear(1, 1), in_keys=["observation"], out_keys=["cost_value"])
    loss = CPOLoss(actor, critic, cost_critic, lambda_e=0.0, constrained=constrained, cost_limit=0.1,
                   advantage="td0")
    update = CPOUpdate(loss, max_kl=0.01, critic_iters=5)
    for _ in range(iters):
        update.step(_bandit_batch(actor))
    return _cost_rate(actor)


def test_fisher_product_is_taken_undamped_at_the_old_parameters_and_damped_once(monkeypatch):
    actor = _bandit_actor()
    loss = CPOLoss(actor, constant_critic(0.0, "state_value", obs_dim=1),
                   constant_critic(0.0, "cost_value", obs_dim=1), lambda_e=0.0, advantage="td0")
    captured = {}
    real_step = update_module.cpo_step

    def spy(g, b, c, fvp, max_kl, **kwargs):
        captured.update(kwargs, fvp=fvp)
        return real_step(g, b, c, fvp, max_kl, **kwargs)

    monkeypatch.setattr(update_module, "cpo_step", spy)
    log_std = loss.actor_network.module[0].module[1].state_independent_scale
    sigma = float(log_std.detach().exp())  # at theta_old, before the step
    CPOUpdate(loss, damping=0.25).step(_bandit_batch(actor, n=400), fit_critics=False)
    assert captured["damping"] == 0.25
    # params: [weight, bias, log_std]; obs = 0 so the weight has zero Fisher information
    e = torch.eye(3)
    hv = torch.stack([captured["fvp"](e[i]) for i in range(3)])
    torch.testing.assert_close(hv[0], torch.zeros(3))  # no damping inside the product
    # Gaussian Fisher at theta_old: 1 / sigma^2 for the mean, 2 for log sigma (no cross term)
    torch.testing.assert_close(hv[1:, 1:], torch.diag(torch.tensor([1 / sigma**2, 2.0])),
                               rtol=1e-5, atol=1e-6)


def test_bandit_cpo_stays_within_the_cost_limit_where_trpo_does_not():
    p0, mu0 = _cost_rate(_bandit_actor())
    assert p0 < 0.1  # the initial policy is feasible
    p_cpo, mu_cpo = _train_bandit(constrained=True)
    p_trpo, mu_trpo = _train_bandit(constrained=False)
    assert p_trpo > 0.5 and mu_trpo > 0  # TRPO follows the reward across the limit
    assert p_cpo <= 0.1 + 0.03  # CPO ends at the limit (within sampling noise)
    assert mu_cpo > mu0 + 0.2  # ... while still improving the reward
