"""Behaviour-cloning warm start of the team policy by DAgger (a deviation from the paper).

The paper uses pi_E only inside the RL objective (Eq. 10), where the trust region lets
the policy mean move about ``sigma sqrt(2 eta)`` per update, so a student that starts at
rest needs hundreds of updates to reach the expert's speed. `pretrain` first fits the
actor's mean ``a_mean(o)`` to the expert's actions ``pi_E(o~)`` by DAgger (Ross, Gordon
and Bagnell, AISTATS 2011):

- round 0 lets the expert itself drive every robot of the team env (pi_E sees no
  teammates, so these teams disconnect freely);
- each later round lets the current student drive, with its stochastic policy as in
  training;
- every visited observation is labelled by pi_E and added to the data set, and the mean
  is fitted to all of it by Adam on Eq. (9)'s squared error, `bc_error`.

The log std is untouched, and so are the critics: the CPO+BC training that follows is
Algorithm 1 from a warm actor (``docs/DECISIONS.md``, section 11, has the measurement of
the warm start towards pi_E).

The teacher that drives round 0 and labels every round is either pi_E
(``algo.bc_pretrain.teacher=expert``) or a scripted controller of `connav_env.controllers`
(``scripted``, ``lambda2``; `connav_rl.expert.ControllerTeacher`), which sees the
teammates. The training default is 4 rounds of 5 epochs from ``lambda2``: the student
starts from a team that stays connected (``docs/DECISIONS.md``, sections 13 and 21), while
the BC term of the training that follows still clones the run's ``expert``.
``algo.bc_pretrain.rounds=0`` is the paper's Algorithm 1 from a fresh actor.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import torch
from tensordict.nn import TensorDictModule
from torch import nn

from connav_rl.models import ACTION_KEY, OBS_KEY
from connav_rl.objectives.cpo import bc_error

TEACHERS = ("expert", "scripted", "lambda2")
"""The warm start's teachers: the run's BC expert, or a scripted controller (`BCPretrainConfig.teacher`)."""


@dataclass
class BCPretrainConfig:
    """Settings of `pretrain` (the ``algo.bc_pretrain.*`` options).

    Defaults are the training defaults: a warm start from the lambda2 controller, a
    deviation from the paper (README, "Deviations from the paper").

    Attributes:
        rounds: DAgger rounds (0: no warm start, the paper's Algorithm 1).
        frames: team timesteps collected per round.
        epochs: passes of Adam over the aggregated data after each round.
        lr: Adam's learning rate.
        minibatch: robot samples per Adam step.
        teacher: who drives round 0 and labels the data, one of `TEACHERS`: ``expert``
            (the run's BC expert, pi_E), ``scripted`` (`connav_env.controllers.go_to_goal`)
            or ``lambda2`` (`connav_env.controllers.lambda2_controller`).
    """

    rounds: int = 4
    frames: int = 16_384
    epochs: int = 5
    lr: float = 1e-3
    minibatch: int = 1024
    teacher: str = "lambda2"

    def validate(self, prefix: str = "") -> None:
        """Range checks.

        Raises:
            ValueError: naming the first bad option (``prefix`` + its name).
        """
        if self.rounds < 0:
            raise ValueError(f"{prefix}rounds must be >= 0, got {self.rounds}")
        for name in ("frames", "epochs", "minibatch"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{prefix}{name} must be > 0, got {getattr(self, name)}")
        if not self.lr > 0:
            raise ValueError(f"{prefix}lr must be > 0, got {self.lr}")
        if self.teacher not in TEACHERS:
            raise ValueError(f"{prefix}teacher must be one of {', '.join(TEACHERS)}, got {self.teacher!r}")


def fit_mean(net: nn.Module, obs: torch.Tensor, labels: torch.Tensor, epochs: int, lr: float,
             minibatch: int, generator: torch.Generator | None = None) -> float:
    """Fit ``net(obs) ~ labels`` by Adam on the mean `bc_error`; returns the last epoch's mean loss.

    Args:
        net: ``[M, D] -> [M, 2]`` (the actor's `PolicyNet`), trained in place.
        obs: ``[M, D]`` robot observations.
        labels: ``[M, 2]`` expert actions.
        epochs: passes over the data, each in a fresh random order.
        lr: Adam's learning rate.
        minibatch: samples per step.
        generator: the shuffles' random source (torch's global one if None).
    """
    optim = torch.optim.Adam(net.parameters(), lr=lr)
    last = float("nan")
    for _ in range(epochs):
        order = torch.randperm(obs.shape[0], generator=generator)
        total = 0.0
        for start in range(0, obs.shape[0], minibatch):
            rows = order[start:start + minibatch]
            loss = bc_error(labels[rows], net(obs[rows])).mean()
            optim.zero_grad()
            loss.backward()
            optim.step()
            total += float(loss.detach()) * rows.numel()
        last = total / obs.shape[0]
    return last


def _rollout(env, policy, frames: int) -> torch.Tensor:
    """``[frames * N, D]`` robot observations visited by `policy` over `frames` team timesteps."""
    from torchrl.collectors import Collector

    collector = Collector(env, policy, frames_per_batch=frames, total_frames=frames,
                          auto_register_policy_transforms=False)
    try:
        batch = next(iter(collector))
    finally:
        collector.shutdown()
    obs = batch.get(OBS_KEY)
    return obs.reshape(-1, obs.shape[-1])


def pretrain(actor, expert: nn.Module, env, config: BCPretrainConfig, say=None) -> list[dict]:
    """DAgger warm start of `actor`'s mean towards `expert` (see the module docstring).

    Args:
        actor: the training actor (`connav_rl.models.make_actor`), changed in place.
        expert: the teacher, ``[*, N, D]`` team observations -> ``[*, N, 2]`` actions (pi_E
            or a `connav_rl.expert.ControllerTeacher`; ``config.teacher`` is not read here).
        env: the training env (a `connav_rl.envs.ConnavEnv`).
        config: the rounds, frames per round and the fit.
        say: called with one line per round (e.g. the run's log), if given.

    Returns:
        One record per round: ``round``, ``samples`` (robot observations in the data set),
        ``onpolicy_bc_mse`` (mean `bc_error` of the student on the round's new observations,
        before fitting on them), ``fit_bc_mse`` (the last epoch's loss), the mean
        deterministic ``student_speed`` and ``expert_speed`` (the teacher's) on the new observations,
        and ``seconds``.
    """
    from connav_rl.models import policy_net

    net = policy_net(actor)
    driver = TensorDictModule(expert, in_keys=[OBS_KEY], out_keys=[ACTION_KEY])
    n_robots = env.n_robots
    data_obs, data_labels, records = [], [], []
    for k in range(config.rounds):
        t0 = time.perf_counter()
        obs = _rollout(env, driver if k == 0 else actor, config.frames)
        with torch.no_grad():
            labels = expert(obs.reshape(-1, n_robots, obs.shape[-1])).reshape(-1, 2)
            mean = net(obs)
        data_obs.append(obs)
        data_labels.append(labels)
        all_obs, all_labels = torch.cat(data_obs), torch.cat(data_labels)
        fit = fit_mean(net, all_obs, all_labels, config.epochs, config.lr, config.minibatch)
        record = {"round": k, "samples": all_obs.shape[0],
                  "onpolicy_bc_mse": float(bc_error(labels, mean).mean()), "fit_bc_mse": fit,
                  "student_speed": float(mean.norm(dim=-1).mean()),
                  "expert_speed": float(labels.norm(dim=-1).mean()),
                  "seconds": time.perf_counter() - t0}
        records.append(record)
        if say is not None:
            say("bc_pretrain " + " ".join(f"{key}={value:.4g}" if isinstance(value, float) else f"{key}={value}"
                                          for key, value in record.items()))
    return records
