"""`CPOLoss`: the terms of CPO (and TRPO) with the behaviour-cloning term of the paper, as a TorchRL loss module.

The loss module holds the shared policy pi_theta, the value net V and the cost-value net
V_c (the shape of ``torchrl/objectives/ppo.py``): `CPOLoss.compute_advantages` writes the
advantages and critic targets, `CPOLoss.forward` returns the surrogate, BC and critic
terms as a TensorDict of ``loss_*`` entries plus detached diagnostics. The Algorithm 1
step that follows these terms (g and b, Fisher-vector products, the CPO step, the line
search, the L-BFGS critic fits) is `connav_rl.objectives.cpo_update.CPOUpdate`. TRPO+BC is
``constrained=False``; plain CPO is ``lambda_e=0``.

Equations (paper = Li, Jie, Kong and Cheng, ICRA 2021, restated in ``docs/PAPER.md``):

* Objective, Eq. (10): ``J~ = J - lambda_e J_BC``; the reward surrogate is
  ``L(theta) = mean_i(rho_i A_i) - lambda_e J_BC(theta)`` with ``rho = pi_theta / pi_old``
  over all robot-transitions i, and, Eq. (9), ``J_BC = mean_i ||pi_E(o~_i) - mu_theta(o_i)||^2``
  with ``mu_theta`` the deterministic (mean) action and ``pi_E(o~_i)`` the expert action
  stored in the batch (``expert_action`` key). ``g = grad L`` at the old parameters.
* Constraint, Eq. (8): ``J_c(theta_k) + E_{d^pi}[rho A_c] / (1 - gamma_c) <= d``, read
  **per step** by default (``cost_units="step"``): both sides are multiplied by
  ``1 - gamma_c``, so ``J_c`` is the expected cost per team timestep (the fraction of
  steps the team is disconnected) and the surrogate is ``E_{d^pi}[rho A_c]``. Estimates
  over the ``T`` team timesteps of the batch:

  - ``J_c = sum_t c_t / T``;
  - cost surrogate ``C(theta) = sum_{t, robots i} rho_{t,i} A_c{t,i} / T``: the robots'
    ratios are *summed*, the first-order expansion of the team's joint ratio
    ``prod_i rho_i``, because the cost is one team signal;
  - ``c = J_c - d`` and ``b = grad C``, in the same unit (cost per step).

  ``cost_units="episode"`` keeps the per-trajectory estimates:
  ``J_c = sum_t gamma_c^tau_t c_t / n_ep`` and ``C = sum_{t,i} gamma_c^tau_t rho A_c / n_ep``
  with ``tau_t`` the step index inside its episode (the ``episode_step`` key, else counted
  from the episode's first step in the batch) and ``n_ep`` the number of episodes that end
  in the batch (or of streams). Why the per-step reading is the default:
  ``docs/DECISIONS.md``.
* Episode ends and the cost (``cost_terminal``): with ``"continue"`` (default) a
  terminal step (collision or success) is a truncation for the cost: V_c bootstraps from
  the final observation, and a collision does not end the cost. With ``"end"`` the cost
  ends with the env's termination, as the reward always does. ``"absorbing"``
  (experimental) charges a collision as a disconnection that lasts forever,
  ``gamma_c / (1 - gamma_c)`` discounted steps on the collision step (`collision_charge`;
  in J_c and A_c alike), and ends the cost at any termination, so that a crash can never
  lower the cost; it is meant for a short cost horizon (gamma_c = 0.95: 19 steps).
* Advantages, Algorithm 1 line 12: GAE(lambda) (``advantage="gae"``, the default;
  TorchRL's ``vec_generalized_advantage_estimate``) or the one-step TD of Algorithm 1,
  ``A = r + gamma V(o') - V(o)`` and ``A_c = c + gamma_c V_c(o') - V_c(o)``
  (``advantage="td0"``, TorchRL's ``td0_advantage_estimate``); gamma = 0.99 and
  gamma_c = 0.999 are separate. A is standardised and A_c centred (not scaled, which would
  change its unit), as the reference CPO code does.
* Critics, Eq. (11): ``L_V = mean (V(o_t) - sum_l gamma^l r_{t+l})^2``, the discounted
  return bootstrapped with V only where the batch cuts an episode or it is truncated
  (TorchRL's ``vec_td1_return_estimate``); V_c the same with the cost and gamma_c.

Batch layout: a TensorDict with batch dims ``[*B, T]``, time last (what TorchRL collectors
produce), with the usual ``"next"`` sub-tensordict. Per-robot entries may carry extra
dims after the batch dims (``("agents", "reward")`` ``[*B, T, N, 1]``); team entries
(``done``, ``terminated``, ``cost``) ``[*B, T, 1]`` are broadcast over the robots. For the
connav TorchRL env and `connav_rl.models` use ``loss.set_keys(**CONNAV_KEYS)``.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import ProbabilisticTensorDictSequential, TensorDictModule
from tensordict.utils import NestedKey
from torch import distributions as D
from torchrl.objectives.common import LossModule
from torchrl.objectives.value.functional import (
    td0_advantage_estimate,
    vec_generalized_advantage_estimate,
    vec_td1_return_estimate,
)

from connav_rl.objectives.trust_region import CPOCase

COST_UNITS = ("step", "episode")
"""Units of J_c, d, c and b (see the module docstring)."""

COST_TERMINALS = ("continue", "end", "absorbing")
"""What an episode's end means for the cost (`CPOLossConfig.cost_terminal`)."""

ADVANTAGES = ("gae", "td0")
"""Advantage estimators (`CPOLossConfig.advantage`)."""


@dataclass
class CPOLossConfig:
    """Settings of the loss terms: the objective, the constraint and the advantages.

    Defaults are the training defaults: Table II of the paper except where the README's
    "Deviations from the paper" gives a measured reason (``cost_limit``, ``advantage``,
    ``cost_units``, ``cost_terminal``).

    Attributes:
        lambda_e: BC weight of Eq. (10) (Table II: 0.1); 0 gives plain CPO / TRPO and
            needs no expert actions.
        constrained: False gives TRPO(+BC): the step ignores the cost.
        cost_limit: d, in the units of ``cost_units`` (0.02 per team step; Table II: 0.1).
        gamma: reward discount (0.99).
        gamma_c: cost discount (0.999), never shared with ``gamma``.
        advantage: ``"gae"`` or ``"td0"`` (Algorithm 1).
        gae_lambda: lambda of GAE.
        cost_gae_lambda: lambda of the cost advantages' GAE (``advantage="gae"`` only);
            None: ``gae_lambda``. 0 is the one-step TD of Algorithm 1 for the cost alone.
        normalize_advantage: standardise A over the batch.
        center_cost_advantage: subtract the batch mean of A_c (no scaling).
        cost_units: ``"step"`` (J_c, d, c and b per team timestep) or ``"episode"`` (per
            trajectory, discounted by gamma_c); see the module docstring.
        cost_terminal: ``"continue"`` (an episode's end is a truncation for the cost: V_c
            bootstraps from the final observation), ``"end"`` (the env's termination, as
            for the reward: a crash ends the cost) or ``"absorbing"`` (experimental: a
            collision costs `collision_charge` and ends the cost, as does a success).
        bc_connected_horizon: experimental (0 = off: Eq. (9) over every sample, as the
            paper does): H > 0 clones pi_E only at the team steps after which the team
            stays connected for H steps of its own episode (`connected_ahead`), so that the
            BC term does not pull towards the single-robot expert where that expert's way
            disconnects the team.
        lagrangian_lr: experimental (0 = off; not the paper's method): with
            ``constrained=False``, a Lagrangian penalty instead of the CPO constraint. Each
            update first raises the multiplier by dual ascent on the measured cost,
            ``kappa <- max(0, kappa + lagrangian_lr (J_c - d))`` (`lagrangian_step`), then
            the TRPO step follows the penalised advantages
            ``(A - kappa A_c / std(A_c)) / (1 + kappa)`` (`penalized_advantage`), and the BC
            term is divided by ``1 + kappa`` too, so that a growing multiplier can outweigh
            BC. The multiplier is the buffer ``lagrange_multiplier`` (in the state dict).
    """

    lambda_e: float = 0.1
    constrained: bool = True
    cost_limit: float = 0.02
    gamma: float = 0.99
    gamma_c: float = 0.999
    advantage: str = "gae"
    gae_lambda: float = 0.95
    cost_gae_lambda: float | None = None
    normalize_advantage: bool = True
    center_cost_advantage: bool = True
    cost_units: str = "step"
    cost_terminal: str = "continue"
    lagrangian_lr: float = 0.0
    bc_connected_horizon: int = 0

    def validate(self, prefix: str = "") -> None:
        """Range checks.

        Args:
            prefix: put before each option's name in the message (e.g. ``"algo."``).

        Raises:
            ValueError: naming the first bad option.
        """
        for name in ("lambda_e", "cost_limit"):
            value = getattr(self, name)
            if not (value >= 0 and math.isfinite(value)):
                raise ValueError(f"{prefix}{name} must be >= 0 and finite, got {value!r}")
        for name in ("gamma", "gamma_c"):
            if not 0 < getattr(self, name) < 1:
                raise ValueError(f"{prefix}{name} must be in (0, 1), got {getattr(self, name)!r}")
        for name in ("gae_lambda", "cost_gae_lambda"):
            value = getattr(self, name)
            if value is not None and not 0 <= value <= 1:
                raise ValueError(f"{prefix}{name} must be in [0, 1], got {value!r}")
        if self.advantage not in ADVANTAGES:
            raise ValueError(f"{prefix}advantage must be gae or td0, got {self.advantage!r}")
        if self.cost_units not in COST_UNITS:
            raise ValueError(f"{prefix}cost_units must be step or episode, got {self.cost_units!r}")
        if self.cost_terminal not in COST_TERMINALS:
            raise ValueError(f"{prefix}cost_terminal must be continue, end or absorbing, got "
                             f"{self.cost_terminal!r}")
        if isinstance(self.bc_connected_horizon, bool) or not isinstance(self.bc_connected_horizon, int) \
                or self.bc_connected_horizon < 0:
            raise ValueError(f"{prefix}bc_connected_horizon must be an int >= 0 (0: BC on every sample), "
                             f"got {self.bc_connected_horizon!r}")
        if not (self.lagrangian_lr >= 0 and math.isfinite(self.lagrangian_lr)):
            raise ValueError(f"{prefix}lagrangian_lr must be >= 0 and finite, got {self.lagrangian_lr!r}")
        if self.lagrangian_lr > 0 and self.constrained:
            raise ValueError(f"{prefix}lagrangian_lr > 0 needs {prefix}constrained=false (the penalty "
                             f"replaces the CPO constraint; algo=trpo_lag_bc)")


CONNAV_KEYS: dict[str, NestedKey] = {
    "action": ("agents", "action"),
    "sample_log_prob": ("agents", "action_log_prob"),
    "reward": ("agents", "reward"),
    "value": ("agents", "state_value"),
    "cost_value": ("agents", "cost_value"),
    "advantage": ("agents", "advantage"),
    "cost_advantage": ("agents", "cost_advantage"),
    "value_target": ("agents", "value_target"),
    "cost_value_target": ("agents", "cost_value_target"),
    "expert_action": ("agents", "expert_action"),
    "episode_step": "episode_length",
}
"""`CPOLoss.set_keys` arguments for the connav TorchRL env and `connav_rl.models`."""


def _expand_like(x: torch.Tensor, ref: torch.Tensor) -> torch.Tensor:
    """Broadcast a team entry ``[*B, T, 1]`` over the robot dims of ``ref`` ``[*B, T, N.., 1]``."""
    if x.shape == ref.shape:
        return x
    extra = ref.ndim - x.ndim
    if extra < 0:
        raise ValueError(f"cannot broadcast {tuple(x.shape)} to {tuple(ref.shape)}")
    x = x.reshape(*x.shape[:-1], *([1] * extra), x.shape[-1])
    return x.expand_as(ref)


def _reduce_to(x: torch.Tensor, shape: torch.Size) -> torch.Tensor:
    """Sum trailing event dims of ``x`` until it has ``shape`` (per-dim log-probs / KLs)."""
    while x.ndim > len(shape):
        x = x.sum(-1)
    if x.shape != shape:
        raise ValueError(f"expected a per-sample tensor of shape {tuple(shape)}, got "
                         f"{tuple(x.shape)}")
    return x


def bc_error(expert: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
    """Eq. (9) per sample: ``||pi_E(o~) - pi_theta(o)||^2`` (J_BC is its mean over the samples).

    Args:
        expert: ``[*, 2]`` expert actions pi_E(o~).
        action: ``[*, 2]`` the student's deterministic actions.

    Returns:
        ``[*]`` squared distances.
    """
    return (expert - action).pow(2).sum(-1)


def deterministic_action(dist: D.Distribution) -> torch.Tensor:
    """The policy's deterministic action: TorchRL's ``deterministic_sample``, else the mean."""
    sample = getattr(dist, "deterministic_sample", None)
    return dist.mean if sample is None else sample


def mean_kl(old: D.Distribution, new: D.Distribution, sample_shape: torch.Size,
            action: torch.Tensor | None = None) -> torch.Tensor:
    """Mean ``KL(old || new)`` over the samples, analytic where torch knows it.

    Falls back, for two transformed distributions with the same bijection (e.g.
    TanhNormal), to the KL of the base distributions (a bijection leaves the KL
    unchanged), and otherwise to the Monte-Carlo estimate
    ``mean(log old(a) - log new(a))`` with the stored actions ``a ~ old``.

    Args:
        old: the distribution of the old policy (detached).
        new: the current policy's distribution.
        sample_shape: shape of one value per sample (the advantage's shape without its
            trailing 1).
        action: the stored actions, for the Monte-Carlo fallback.

    Returns:
        Scalar mean KL.
    """
    try:
        kl = D.kl_divergence(old, new)
    except NotImplementedError:
        base_old, base_new = getattr(old, "base_dist", None), getattr(new, "base_dist", None)
        if base_old is not None and base_new is not None:
            return mean_kl(base_old, base_new, sample_shape)
        if action is None:
            raise
        kl = old.log_prob(action) - new.log_prob(action)
    return _reduce_to(kl, sample_shape).mean()


@dataclass
class CostStats:
    """Per-batch constraint statistics (see the module docstring for the estimators)."""

    normaliser: float  # T team timesteps (per step) or n_ep episodes (per episode)
    weights: torch.Tensor  # [*B, T, 1] ones (per step) or gamma_c ** tau (per episode)
    episode_cost: float  # J_c in the constraint's units


@dataclass
class PreparedBatch:
    """A batch flattened to rows ``R`` (the product of its batch dims), ready for surrogates.

    Per-sample tensors are ``[R, *S]`` with S the per-row sample dims (e.g. ``[N]`` robots).
    """

    td: TensorDictBase  # [R]
    adv: torch.Tensor  # [R, *S] (standardised)
    action: torch.Tensor  # [R, *S, A]
    log_prob_old: torch.Tensor | None  # [R, *S]
    expert: torch.Tensor | None  # [R, *S, A]
    n_samples: int  # R * prod(S): robot-transitions
    cadv: torch.Tensor | None = None  # [R, *S] (centred)
    cost_weights: torch.Tensor | None = None  # [R, *S] gamma_c ** tau
    stats: CostStats | None = None
    split: int = 0  # rows [0, split) and [split, R) are the two halves (whole env streams)
    bc_mask: torch.Tensor | None = None  # [R, *S] 1 where J_BC counts (bc_connected_horizon)


def connected_ahead(cost: torch.Tensor, done: torch.Tensor, horizon: int) -> torch.Tensor:
    """Team steps after which the team stays connected for ``horizon`` steps of its episode.

    Step t is kept when ``c_t = ... = c_{t+H-1} = 0``, counting only the steps of t's own
    episode (up to the first ``done`` at or after t) that the batch holds.

    Args:
        cost: ``[*B, T]`` team cost ``("next", cost)`` per step, time last (> 0: disconnected).
        done: ``[*B, T]`` bool, the step ends its episode.
        horizon: H >= 1.

    Returns:
        ``[*B, T]`` bool.
    """
    t_len = cost.shape[-1]
    keep = cost <= 0
    alive = ~done  # t's episode goes on after step t + k (k = 0)
    for k in range(1, min(horizon, t_len)):
        ahead = torch.ones_like(keep)
        ahead[..., :t_len - k] = cost[..., k:] <= 0
        keep = keep & (ahead | ~alive)
        nxt = torch.zeros_like(alive)
        nxt[..., :t_len - k] = ~done[..., k:]
        alive = alive & nxt
    return keep


def collision_charge(collision: torch.Tensor, gamma_c: float) -> torch.Tensor:
    """The cost put on a step whose collision ends the episode (``cost_terminal="absorbing"``).

    A crashed team is lost to the mission: it is charged as if disconnected at every later
    step, ``K = sum_{k>=1} gamma_c^k = gamma_c / (1 - gamma_c)`` discounted steps (19 for
    gamma_c = 0.95), and the cost ends there.

    Args:
        collision: ``[*]`` bool, the step ended its episode by a collision.
        gamma_c: cost discount, in (0, 1).

    Returns:
        ``[*]`` charges in the default float dtype, 0 where there is no collision.
    """
    charge = gamma_c / (1.0 - gamma_c)
    return collision.to(torch.get_default_dtype()) * charge


def lagrangian_step(multiplier: float, episode_cost: float, cost_limit: float, lr: float) -> float:
    """Dual ascent on the Lagrange multiplier of ``J_c <= d``: ``max(0, kappa + lr (J_c - d))``."""
    return max(0.0, multiplier + lr * (episode_cost - cost_limit))


def penalized_advantage(adv: torch.Tensor, cost_adv: torch.Tensor, multiplier: float) -> torch.Tensor:
    """The Lagrangian's advantage ``(A - kappa A_c / std(A_c)) / (1 + kappa)``, any shape.

    Args:
        adv: ``[*]`` reward advantages (already standardised).
        cost_adv: ``[*']`` cost advantages, broadcastable to ``adv`` (team entries too).
        multiplier: kappa >= 0.
    """
    cost_adv = _expand_like(cost_adv, adv)
    cost_adv = (cost_adv - cost_adv.mean()) / (cost_adv.std() + 1e-8) if cost_adv.numel() > 1 else cost_adv * 0
    return (adv - multiplier * cost_adv) / (1.0 + multiplier)


def sum_kl(old: D.Distribution, new: D.Distribution, sample_shape: torch.Size,
            action: torch.Tensor | None = None) -> torch.Tensor:
    """Sum over the samples of ``KL(old || new)`` (see `mean_kl`)."""
    return mean_kl(old, new, sample_shape, action) * sample_shape.numel()


def entropy_of(dist: D.Distribution, log_prob: torch.Tensor) -> torch.Tensor:
    """Mean entropy, analytic when known, else the estimate ``-mean log pi(a)``."""
    try:
        return _reduce_to(dist.entropy(), log_prob.shape).mean()
    except NotImplementedError:
        return -log_prob.mean()


class CPOLoss(LossModule):
    """Constrained Policy Optimization with a behaviour-cloning term: the loss terms (paper, Algorithm 1).

    Args:
        actor_network: a probabilistic policy (e.g. TorchRL's `ProbabilisticActor`, such
            as `connav_rl.models.make_actor`) with ``get_dist(td)``.
        critic_network: V, a TensorDictModule writing ``value``.
        cost_critic_network: V_c, writing ``cost_value``; may be None only when
            ``constrained=False`` (then no cost terms are computed).
        config: the settings; None: `CPOLossConfig`'s defaults.
        **overrides: `CPOLossConfig` fields that replace ``config``'s (e.g. ``lambda_e=0``).

    Each setting is also a property of the loss that reads and writes ``loss.config``
    (``loss.lambda_e``; a write is validated).

    Raises:
        TypeError: an override that is not a `CPOLossConfig` field.
        ValueError: an out-of-range setting (named) or a missing cost critic.
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable tensordict keys (set with `set_keys`).

        Attributes:
            advantage: reward advantage A, written by `compute_advantages`.
            cost_advantage: cost advantage A_c.
            value_target: target of V (discounted return, Eq. 11).
            cost_value_target: target of V_c.
            value: output of V.
            cost_value: output of V_c.
            sample_log_prob: log-probability of the stored action under pi_old.
            action: the stored action.
            expert_action: the expert's action pi_E(o~) for the BC term.
            reward: per-robot reward, read under ``"next"``.
            cost: team cost, read under ``"next"``.
            done: team done flag, read under ``"next"``.
            terminated: team terminated flag, read under ``"next"``.
            episode_step: optional step index inside the episode, at the root
                (``cost_units="episode"`` only).
            collision: team flag of a collision, read under ``"next"``
                (``cost_terminal="absorbing"`` only).
        """

        advantage: NestedKey = "advantage"
        cost_advantage: NestedKey = "cost_advantage"
        value_target: NestedKey = "value_target"
        cost_value_target: NestedKey = "cost_value_target"
        value: NestedKey = "state_value"
        cost_value: NestedKey = "cost_value"
        sample_log_prob: NestedKey = "action_log_prob"
        action: NestedKey = "action"
        expert_action: NestedKey = "expert_action"
        reward: NestedKey = "reward"
        cost: NestedKey = "cost"
        done: NestedKey = "done"
        terminated: NestedKey = "terminated"
        episode_step: NestedKey = "step_count"
        collision: NestedKey = "collision"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    actor_network: ProbabilisticTensorDictSequential
    critic_network: TensorDictModule
    cost_critic_network: TensorDictModule | None

    def __init__(
        self,
        actor_network: ProbabilisticTensorDictSequential,
        critic_network: TensorDictModule,
        cost_critic_network: TensorDictModule | None = None,
        config: CPOLossConfig | None = None,
        **overrides: Any,
    ) -> None:
        config = dataclasses.replace(config or CPOLossConfig(), **overrides)
        config.validate()
        if config.constrained and cost_critic_network is None:
            raise ValueError("constrained=True needs a cost_critic_network")
        if config.lagrangian_lr > 0 and cost_critic_network is None:
            raise ValueError("lagrangian_lr > 0 needs a cost_critic_network")
        super().__init__()
        self.actor_network = actor_network
        self.critic_network = critic_network
        self.cost_critic_network = cost_critic_network
        self.config = config
        if config.lagrangian_lr > 0:  # only then, so that other checkpoints keep their keys
            self.register_buffer("lagrange_multiplier", torch.zeros(()))
        self._in_keys = None
        self._out_keys = None
        # Match the actor's log-prob / action keys when it advertises them (as PPOLoss does).
        try:
            log_prob_keys = actor_network.log_prob_keys
            action_keys = actor_network.dist_sample_keys
            if len(log_prob_keys) == 1 and len(action_keys) == 1:
                self.set_keys(sample_log_prob=log_prob_keys[0], action=action_keys[0])
        except AttributeError:
            pass

    @classmethod
    def from_config(cls, actor_network: ProbabilisticTensorDictSequential, critic_network: TensorDictModule,
                    cost_critic_network: TensorDictModule | None, cfg: Any) -> CPOLoss:
        """A `CPOLoss` from any object with the `CPOLossConfig` fields (e.g. the ``algo`` config)."""
        fields = {f.name: getattr(cfg, f.name) for f in dataclasses.fields(CPOLossConfig)}
        return cls(actor_network, critic_network, cost_critic_network, CPOLossConfig(**fields))

    # ------------------------------------------------------------------ TorchRL plumbing

    @property
    def functional(self) -> bool:
        """False: the networks keep their own parameters (flat trust-region steps)."""
        return False

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        self._in_keys = None

    def _set_in_keys(self) -> None:
        keys: list[NestedKey] = []
        nets = [self.actor_network, self.critic_network]
        if self.cost_critic_network is not None:
            nets.append(self.cost_critic_network)
        for net in nets:
            for key in net.in_keys:
                keys.append(key)
                keys.append(("next", *((key,) if isinstance(key, str) else key)))
        tk = self.tensor_keys
        keys += [tk.action, tk.sample_log_prob]
        signals = (tk.reward, tk.done, tk.terminated) + ((tk.cost,) if self._has_cost else ())
        if self._has_cost and self.config.cost_terminal == "absorbing":
            signals += (tk.collision,)
        for key in signals:
            keys.append(("next", *((key,) if isinstance(key, str) else key)))
        if self.config.lambda_e > 0:
            keys.append(tk.expert_action)
        self._in_keys = list(dict.fromkeys(keys))

    @property
    def in_keys(self) -> list[NestedKey]:
        if self._in_keys is None:
            self._set_in_keys()
        return self._in_keys

    @in_keys.setter
    def in_keys(self, values) -> None:
        self._in_keys = values

    @property
    def out_keys(self) -> list[str]:
        if self._out_keys is None:
            keys = ["loss_objective", "loss_bc", "loss_critic"]
            if self._has_cost:
                keys += ["loss_cost", "loss_cost_critic", "episode_cost", "constraint_violation"]
            keys += ["kl", "entropy", "bc_mse"]
            self._out_keys = keys
        return self._out_keys

    @out_keys.setter
    def out_keys(self, values) -> None:
        self._out_keys = values

    @property
    def _has_cost(self) -> bool:
        return self.cost_critic_network is not None

    @property
    def actor_params(self) -> list[torch.nn.Parameter]:
        """The policy parameters the trust-region step acts on (flat order)."""
        return list(dict.fromkeys(p for p in self.actor_network.parameters() if p.requires_grad))

    # ------------------------------------------------------------------ advantages

    def _values(self, critic: TensorDictModule, key: NestedKey,
                td: TensorDictBase) -> torch.Tensor:
        """Run a critic on ``td`` (a shallow selection, the input is left untouched)."""
        out = critic(td.select(*critic.in_keys, strict=True).copy())
        return out.get(key)

    def team_cost(self, tensordict: TensorDictBase) -> torch.Tensor:
        """The cost signal ``("next", cost)`` ``[*B, T, 1]`` in the default float dtype.

        With ``cost_terminal="absorbing"`` a step whose collision ends the episode also
        carries `collision_charge`.
        """
        tk = self.tensor_keys
        nxt = tensordict.get("next")
        cost = nxt.get(tk.cost).to(torch.get_default_dtype())
        if self.config.cost_terminal != "absorbing":
            return cost
        crash = nxt.get(tk.collision).bool() & nxt.get(tk.done).bool()
        return cost + collision_charge(crash.reshape(cost.shape), self.config.gamma_c)

    def team_steps(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        """The team cost (`team_cost`) and the team's done flag, both ``[*B, T]``."""
        lead = tensordict.batch_size
        done = tensordict.get("next").get(self.tensor_keys.done).reshape(*lead, -1).any(-1)
        cost = self.team_cost(tensordict).reshape(*lead, -1).mean(-1)  # identical across robots
        return cost, done

    def compute_advantages(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Write A, A_c (Algorithm 1 line 12) and the Eq. (11) targets into ``tensordict``.

        Uses the current critics, without gradients. ``advantage``: one-step TD (or GAE);
        ``value_target``: discounted return bootstrapped by V where the batch cuts an
        episode or it is truncated; the cost with ``gamma_c``.

        Args:
            tensordict: ``[*B, T]`` batch, time last.

        Returns:
            The same tensordict, with ``advantage``, ``value_target`` and (with a cost
            critic) ``cost_advantage``, ``cost_value_target`` set, shaped like the
            critics' outputs.
        """
        if tensordict.ndim < 1:
            raise ValueError("the batch needs a time dimension (batch dims [*B, T])")
        tk = self.tensor_keys
        time_dim = tensordict.ndim - 1
        nxt = tensordict.get("next")
        done = nxt.get(tk.done)
        terminated = nxt.get(tk.terminated)
        jobs = [(self.critic_network, tk.value, nxt.get(tk.reward), self.config.gamma, self.config.gae_lambda,
                 tk.advantage, tk.value_target, terminated)]
        if self._has_cost:
            cost_lambda = self.config.gae_lambda if self.config.cost_gae_lambda is None else self.config.cost_gae_lambda
            # cost_terminal="continue": an episode's end is a truncation for the cost; with
            # "absorbing" the charge in team_cost is the rest of a crash, so the end is terminal
            cost_term = torch.zeros_like(terminated) if self.config.cost_terminal == "continue" else terminated
            jobs.append((self.cost_critic_network, tk.cost_value, self.team_cost(tensordict),
                         self.config.gamma_c, cost_lambda, tk.cost_advantage, tk.cost_value_target,
                         cost_term))
        with torch.no_grad():
            for critic, vkey, signal, gamma, lmbda, akey, tkey, term_flag in jobs:
                value = self._values(critic, vkey, tensordict)
                next_value = self._values(critic, vkey, nxt)
                signal = _expand_like(signal.to(value.dtype), value)
                d = _expand_like(done, value)
                term = _expand_like(term_flag, value)
                if self.config.advantage == "td0" or lmbda == 0.0:  # GAE(0) is the TD error;
                    # TorchRL's vectorised GAE fails on lambda = 0 (torchrl 0.14.1)
                    # A = r + gamma (1 - terminated) V(o') - V(o)   (Algorithm 1, line 12)
                    adv = td0_advantage_estimate(gamma, value, next_value, signal, d, term)
                else:
                    adv, _ = vec_generalized_advantage_estimate(
                        gamma, lmbda, value, next_value, signal, d, term,
                        time_dim=time_dim)
                # Eq. (11) target: sum_l gamma^l r_{t+l}, bootstrapped at cuts / truncation.
                target = vec_td1_return_estimate(gamma, next_value, signal, d, term,
                                                 time_dim=time_dim)
                tensordict.set(akey, adv)
                tensordict.set(tkey, target)
        return tensordict

    def _ensure_advantages(self, tensordict: TensorDictBase) -> None:
        keys = [self.tensor_keys.advantage, self.tensor_keys.value_target]
        if self._has_cost:
            keys += [self.tensor_keys.cost_advantage, self.tensor_keys.cost_value_target]
        if any(tensordict.get(k, None) is None for k in keys):
            self.compute_advantages(tensordict)

    def cost_stats(self, tensordict: TensorDictBase) -> CostStats:
        """J_c of a batch in the constraint's units, with the surrogate's weights and normaliser.

        Per step: weights 1, normaliser T (team timesteps), J_c the mean team cost. Per
        episode: weights ``gamma_c ** tau``, normaliser the episode count, J_c the mean
        discounted episode cost.

        Args:
            tensordict: ``[*B, T]`` batch with ``("next", cost)`` and ``("next", done)``.

        Returns:
            The statistics (see the module docstring for the estimators).
        """
        tk = self.tensor_keys
        lead = tensordict.batch_size
        cost, done = self.team_steps(tensordict)
        if self.config.cost_units == "step":
            return CostStats(float(cost.numel()), torch.ones_like(cost).unsqueeze(-1),
                              float(cost.mean()))
        time_dim = tensordict.ndim - 1
        step = tensordict.get(tk.episode_step, None)
        if step is not None:
            tau = step.reshape(*lead, -1)[..., 0].to(cost.dtype)
        else:
            # tau_t = t - (index of the first step of t's episode inside the batch)
            t_len = lead[time_dim]
            idx = torch.arange(t_len, device=cost.device).expand(*lead)
            starts = torch.zeros_like(done)
            starts.narrow(time_dim, 1, t_len - 1).copy_(done.narrow(time_dim, 0, t_len - 1))
            starts.narrow(time_dim, 0, 1).fill_(True)
            first = torch.where(starts, idx, torch.zeros_like(idx)).cummax(time_dim).values
            tau = (idx - first).to(cost.dtype)
        weights = self.config.gamma_c ** tau
        n_done = float(done.sum())
        n_streams = float(math.prod(lead[:time_dim])) if time_dim > 0 else 1.0
        n_ep = n_done if n_done > 0 else n_streams
        episode_cost = float((weights * cost).sum()) / n_ep
        return CostStats(n_ep, weights.unsqueeze(-1), episode_cost)

    # ------------------------------------------------------------------ surrogates

    def prepare(self, tensordict: TensorDictBase) -> PreparedBatch:
        """Detached, flattened (``[R, ...]``, R = prod of the batch dims) surrogate inputs."""
        tk = self.tensor_keys
        self._ensure_advantages(tensordict)
        rows = tensordict.batch_size.numel()

        def flat(x: torch.Tensor) -> torch.Tensor:
            return x.reshape(rows, *x.shape[tensordict.ndim:])

        adv = tensordict.get(tk.advantage).detach()
        sample_shape = adv.shape[:-1]
        if self.config.normalize_advantage and adv.numel() > 1:
            adv = (adv - adv.mean()) / (adv.std() + 1e-8)
        if self.config.lagrangian_lr > 0:
            adv = penalized_advantage(adv, tensordict.get(tk.cost_advantage).detach(),
                                      float(self.lagrange_multiplier))
        action = tensordict.get(tk.action)
        if action.requires_grad:
            raise RuntimeError(f"the stored {tk.action} requires grad")
        log_prob = tensordict.get(tk.sample_log_prob, None)
        if log_prob is not None:
            if log_prob.requires_grad:
                raise RuntimeError(f"the stored {tk.sample_log_prob} requires grad")
            log_prob = flat(_reduce_to(log_prob, sample_shape))
        expert = tensordict.get(tk.expert_action, None)  # with lambda_e = 0 only J_BC's value is logged
        if expert is None and self.config.lambda_e > 0:
            raise KeyError(
                f"lambda_e = {self.config.lambda_e} > 0 needs the expert action at "
                f"{tk.expert_action!r} (pi_E(o~) of Eq. 9); use lambda_e=0 for plain CPO")
        if expert is not None:
            expert = flat(expert.detach())
        bc_mask = None
        if expert is not None and self.config.bc_connected_horizon > 0:
            safe = connected_ahead(*self.team_steps(tensordict), self.config.bc_connected_horizon)
            bc_mask = flat(_expand_like(safe.unsqueeze(-1), adv)[..., 0]).to(adv.dtype)
        stream_len = tensordict.batch_size[-1]
        n_streams = rows // stream_len
        split = (n_streams // 2) * stream_len if n_streams > 1 else rows // 2
        batch = PreparedBatch(td=tensordict.reshape(rows), adv=flat(adv[..., 0]), action=flat(action),
                       log_prob_old=log_prob, expert=expert, n_samples=adv[..., 0].numel(),
                       split=split, bc_mask=bc_mask)
        if self._has_cost:
            cadv = tensordict.get(tk.cost_advantage).detach()[..., 0]
            if self.config.center_cost_advantage and cadv.numel() > 1:
                cadv = cadv - cadv.mean()
            batch.stats = self.cost_stats(tensordict)
            batch.cadv = flat(cadv)
            # gamma_c ** tau per team step, broadcast over the robots
            batch.cost_weights = flat(_expand_like(batch.stats.weights, cadv.unsqueeze(-1))[..., 0])
        return batch

    def dist_pair(self, td: TensorDictBase,
                   grad: bool = True) -> tuple[D.Distribution, D.Distribution]:
        """The policy distribution on ``td`` and a detached copy (the old policy at theta_old).

        The copy is built from the detached distribution parameters of the same forward
        pass when the actor exposes them (``get_dist_params``), so it costs no extra pass.
        """
        actor = self.actor_network
        prob = actor.module[-1] if hasattr(actor, "get_dist_params") else None
        with torch.set_grad_enabled(grad):
            if prob is not None and hasattr(prob, "get_dist"):
                params_td = actor.get_dist_params(td)
                dist = prob.get_dist(params_td)
                detached = TensorDict({}, batch_size=params_td.batch_size)
                for key in prob.in_keys:
                    detached.set(key, params_td.get(key).detach())
                return dist, prob.get_dist(detached)
            dist = actor.get_dist(td)
        with torch.no_grad():
            return dist, actor.get_dist(td)

    def surrogates(self, dist: D.Distribution, batch: PreparedBatch,
                    rows: slice) -> dict[str, torch.Tensor]:
        """Surrogate terms on the batch rows ``rows``, normalised by whole-batch counts.

        Summing the values of disjoint row chunks gives the whole-batch terms.
        """
        action = batch.action[rows]
        sample_shape = batch.adv[rows].shape
        log_prob = _reduce_to(dist.log_prob(action), sample_shape)
        log_prob_old = log_prob.detach() if batch.log_prob_old is None else batch.log_prob_old[rows]
        ratio = torch.exp(log_prob - log_prob_old)
        n = batch.n_samples
        out = {"surrogate": (ratio * batch.adv[rows]).sum() / n}  # mean_i rho_i A_i
        if batch.expert is not None:
            err = bc_error(batch.expert[rows], deterministic_action(dist))
            if batch.bc_mask is not None:
                err = err * batch.bc_mask[rows]  # bc_connected_horizon (experimental)
            out["bc"] = err.sum() / n  # Eq. (9)
            if self.config.lambda_e == 0:
                out["bc"] = out["bc"].detach()  # measured, not optimised (e.g. a faded BC term)
        else:
            out["bc"] = torch.zeros((), dtype=out["surrogate"].dtype)
        out["objective"] = out["surrogate"] - self.bc_weight() * out["bc"]  # Eq. (10)
        if self._has_cost:
            # Eq. (8), per step: sum_{t,i} rho_{t,i} A_c{t,i} / T (per episode: weights
            # gamma_c^tau and the episode count instead of T)
            weighted = batch.cost_weights[rows] * ratio * batch.cadv[rows]
            out["cost_surrogate"] = weighted.sum() / batch.stats.normaliser
        out["log_prob"] = log_prob
        return out

    def bc_weight(self) -> float:
        """lambda_e, divided by ``1 + kappa`` under the Lagrangian (like the advantages)."""
        if self.config.lagrangian_lr > 0:
            return self.config.lambda_e / (1.0 + float(self.lagrange_multiplier))
        return self.config.lambda_e

    def critic_loss(self, critic: TensorDictModule, key: NestedKey, target: torch.Tensor,
                     tensordict: TensorDictBase) -> torch.Tensor:
        value = self._values(critic, key, tensordict)
        return (value - target.detach()).pow(2).mean()  # Eq. (11), mean over samples

    # ------------------------------------------------------------------ forward

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        """The CPO loss terms at the current parameters.

        Computes advantages and targets first if the batch lacks them. Gradients: the
        actor terms reach only the actor, each critic loss only its critic.

        Args:
            tensordict: ``[*B, T]`` batch (see the module docstring for the keys).

        Returns:
            A TensorDict (batch size ``[]``) with ``loss_objective`` (``-mean rho A``),
            ``loss_bc`` (``lambda_e J_BC``, divided by ``1 + kappa`` under the Lagrangian;
            their sum is ``-L``), ``loss_critic``, and with a cost critic ``loss_cost`` (the
            cost surrogate C, in the units of ``cost_units``),
            ``loss_cost_critic``; detached diagnostics ``kl`` (sample estimate of
            ``KL(pi_old || pi_theta)`` from the stored log-probs), ``entropy``, ``bc_mse``
            (J_BC), and with a cost critic ``episode_cost`` (J_c) and
            ``constraint_violation`` (``c = J_c - d``). `CPOUpdate.step` adds the step's
            ``cpo_case``, ``lambda``, ``nu`` and the measured KL.
        """
        batch = self.prepare(tensordict)
        dist = self.actor_network.get_dist(batch.td)
        surr = self.surrogates(dist, batch, slice(None))
        tk = self.tensor_keys
        out = {
            "loss_objective": -surr["surrogate"],
            "loss_bc": self.bc_weight() * surr["bc"],
            "loss_critic": self.critic_loss(self.critic_network, tk.value,
                                             tensordict.get(tk.value_target), tensordict),
        }
        if self._has_cost:
            out["loss_cost"] = surr["cost_surrogate"]
            out["loss_cost_critic"] = self.critic_loss(
                self.cost_critic_network, tk.cost_value,
                tensordict.get(tk.cost_value_target), tensordict)
            out["episode_cost"] = torch.tensor(batch.stats.episode_cost)
            out["constraint_violation"] = torch.tensor(batch.stats.episode_cost - self.config.cost_limit)
        with torch.no_grad():
            log_prob = surr["log_prob"].detach()
            old = log_prob if batch.log_prob_old is None else batch.log_prob_old
            out["kl"] = (old - log_prob).mean()
            out["entropy"] = entropy_of(dist, log_prob)
            out["bc_mse"] = surr["bc"].detach()
        return TensorDict(out, batch_size=[])


def expose_config(cls: type, config_cls: type) -> None:
    """Give ``cls`` a property per field of ``config_cls`` that reads and writes ``self.config``.

    A write is validated first (`validate` of the changed config), so ``obj.field = value``
    either changes the one record of the setting or raises, leaving it as it was.
    """

    def make(name: str) -> property:
        def get(self):
            return getattr(self.config, name)

        def set_(self, value):
            changed = dataclasses.replace(self.config, **{name: value})
            changed.validate()
            self.config = changed
            if hasattr(self, "_in_keys"):
                self._in_keys = None  # a loss's keys depend on its settings (lambda_e, cost_terminal)

        return property(get, set_, doc=f"`{config_cls.__name__}.{name}` of ``self.config``.")

    for f in dataclasses.fields(config_cls):
        setattr(cls, f.name, make(f.name))


expose_config(CPOLoss, CPOLossConfig)


__all__ = ["ADVANTAGES", "CONNAV_KEYS", "COST_TERMINALS", "COST_UNITS", "CPOCase", "CPOLoss", "CPOLossConfig",
           "CostStats", "PreparedBatch", "bc_error", "collision_charge", "connected_ahead", "deterministic_action",
           "entropy_of", "expose_config", "lagrangian_step", "mean_kl", "penalized_advantage", "sum_kl"]
