"""TorchRL environment over `connav_env.VectorEnv`: batch ``[B]``, group ``agents`` ``[B, N]``.

Keys (all on CPU):

| key                                   | shape       | meaning |
|---------------------------------------|-------------|---------|
| ``("agents", "observation")``         | [B, N, D]   | per-robot observation (layout: `connav_env.obs_layout`) |
| ``("agents", "action")``              | [B, N, 2]   | velocity command in m/s (rescaled by the env to norm <= v_max) |
| ``("agents", "reward")``              | [B, N, 1]   | per-robot reward (paper Eqs. 2-4) |
| ``"cost"``                            | [B, 1]      | shared connectivity cost (Eq. 5), 1.0 when disconnected |
| ``"lambda2"``                         | [B, 1]      | algebraic connectivity (reporting only) |
| ``"success"``                         | [B, 1]      | every robot is in the target zone |
| ``"collision"``                       | [B, 1]      | some robot collided |
| ``"episode_reward"``                  | [B, 1]      | team-mean reward summed over the episode so far |
| ``"episode_cost"``                    | [B, 1]      | cost summed over the episode so far |
| ``"episode_length"``                  | [B, 1]      | steps taken in the episode so far |
| ``done``/``terminated``/``truncated`` | [B, 1]      | team flags, also under ``"agents"`` as [B, N, 1] |

`VectorEnv` resets finished envs inside its own step (Gymnasium's same-step auto-reset);
this wrapper returns the *final* observation of a finished episode (``infos["final_obs"]``)
from `_step` (so bootstrapping at truncation sees the
true last state) and hands the already-reset first observation back from `_reset`,
which TorchRL calls for exactly the finished envs. No simulation work is done twice.
"""

from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

import connav_env

_STATS = ("lambda2", "success", "collision", "episode_reward", "episode_cost", "episode_length")


class ConnavEnv(EnvBase):
    """The connav task for TorchRL, batched over B envs.

    Args:
        num_envs: B.
        seed: seed of the first reset (env b draws its maps from ``seed + b``).
        **kwargs: as for `connav_env.VectorEnv` (``n_robots``, ``split``, ``max_cycles``, ...).
    """

    def __init__(self, num_envs: int = 16, seed: int | None = None, **kwargs):
        self.venv = connav_env.VectorEnv(num_envs, **kwargs)
        super().__init__(batch_size=torch.Size([num_envs]), device="cpu")
        self.cfg = self.venv.cfg
        self.n_robots = self.venv.n_robots
        self._seed = seed
        self._pending: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        self._pending_rows = np.zeros(num_envs, dtype=bool)
        self._ep_reward = np.zeros(num_envs)
        self._ep_cost = np.zeros(num_envs)
        self._ep_len = np.zeros(num_envs)
        self._make_specs()

    def _make_specs(self) -> None:
        b, n = self.batch_size[0], self.n_robots
        obs_box = self.venv.single_observation_space
        obs = Bounded(
            low=torch.as_tensor(obs_box.low).expand(b, n, -1),
            high=torch.as_tensor(obs_box.high).expand(b, n, -1),
            shape=(b, n, obs_box.shape[0]), dtype=torch.float32,
        )
        scalar = Unbounded(shape=(b, 1), dtype=torch.float32)
        flag = Categorical(n=2, shape=(b, 1), dtype=torch.bool)
        self.observation_spec = Composite(
            agents=Composite(observation=obs, shape=(b, n)),
            cost=scalar.clone(), lambda2=scalar.clone(), success=flag.clone(),
            collision=flag.clone(), episode_reward=scalar.clone(), episode_cost=scalar.clone(),
            episode_length=scalar.clone(), shape=(b,),
        )
        vmax = self.cfg.max_speed
        self.action_spec = Composite(
            agents=Composite(action=Bounded(-vmax, vmax, shape=(b, n, 2), dtype=torch.float32),
                             shape=(b, n)),
            shape=(b,),
        )
        self.reward_spec = Composite(
            agents=Composite(reward=Unbounded(shape=(b, n, 1), dtype=torch.float32), shape=(b, n)),
            shape=(b,),
        )
        agent_flag = Categorical(n=2, shape=(b, n, 1), dtype=torch.bool)
        self.done_spec = Composite(
            done=flag.clone(), terminated=flag.clone(), truncated=flag.clone(),
            agents=Composite(done=agent_flag.clone(), terminated=agent_flag.clone(),
                             truncated=agent_flag.clone(), shape=(b, n)),
            shape=(b,),
        )

    def _set_seed(self, seed: int | None) -> None:
        self._seed = seed

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        mask = None if tensordict is None else tensordict.get("_reset", None)
        b = self.batch_size[0]
        if mask is not None and self._pending is not None:
            rows = mask.reshape(b).numpy()
            if (rows <= self._pending_rows).all():  # exactly envs VectorEnv has reset already
                obs, cost, lam2 = self._pending
                self._pending = None
                for acc in (self._ep_reward, self._ep_cost, self._ep_len):
                    acc[rows] = 0.0
                return self._pack(obs, cost, lam2, None, None, None)
        if mask is not None and not mask.all():
            raise ValueError("_reset may only name finished envs or all envs (VectorEnv resets "
                             "finished envs itself)")
        seed, self._seed = kwargs.get("seed", self._seed), None
        obs, infos = self.venv.reset(seed=seed)
        for acc in (self._ep_reward, self._ep_cost, self._ep_len):
            acc[:] = 0.0
        self._pending = None
        return self._pack(obs, infos["cost"], infos["lambda2"], None, None, None)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get(("agents", "action")).detach().cpu().numpy()
        obs, reward, cost, terminated, truncated, infos = self.venv.step(action)
        done = terminated | truncated
        self._ep_reward += reward.mean(axis=1)
        self._ep_cost += cost
        self._ep_len += 1
        if done.any():
            self._pending = (obs, *self.venv.connectivity())
            self._pending_rows = done
            obs = infos["final_obs"]
        rows = self._pack(obs, cost, infos["lambda2"], infos, terminated, truncated)
        rows.set(("agents", "reward"),
                 torch.from_numpy(reward.astype(np.float32)).unsqueeze(-1))
        return rows

    def _pack(self, obs, cost, lam2, infos, terminated, truncated) -> TensorDict:
        b, n = self.batch_size[0], self.n_robots
        zeros = np.zeros(b, dtype=bool)
        terminated = zeros if terminated is None else terminated
        truncated = zeros if truncated is None else truncated
        success = zeros if infos is None else infos["in_goal"].all(axis=1)
        collision = zeros if infos is None else infos["collided"].any(axis=1)

        def col(x, dtype=torch.float32):
            return torch.as_tensor(np.asarray(x)).to(dtype).reshape(b, 1)

        done = terminated | truncated
        flags = {"done": col(done, torch.bool), "terminated": col(terminated, torch.bool),
                 "truncated": col(truncated, torch.bool)}
        agents = TensorDict(
            {"observation": torch.from_numpy(np.ascontiguousarray(obs, dtype=np.float32)),
             **{k: v.unsqueeze(1).expand(b, n, 1).clone() for k, v in flags.items()}},
            batch_size=(b, n), device=self.device,
        )
        return TensorDict(
            {"agents": agents, **flags, "cost": col(cost), "lambda2": col(lam2),
             "success": col(success, torch.bool), "collision": col(collision, torch.bool),
             "episode_reward": col(self._ep_reward), "episode_cost": col(self._ep_cost),
             "episode_length": col(self._ep_len)},
            batch_size=(b,), device=self.device,
        )
