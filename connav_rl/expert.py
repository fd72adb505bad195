"""The single-robot navigation expert pi_E of the paper (section III-C), trained with SAC.

pi_E maps the single-robot observation ``o~ = [o_l, o_v, o_g]`` (lidar, own velocity,
relative goal; no teammates) to a velocity. Because `connav_env.obs_layout` puts these
three parts first for every team size, `expert_view` reads o~ out of the observation of
any team: the BC term of Eq. (9) works for 3, 4 and 5 robots alike.

Networks (the paper does not give the expert's architecture): an MLP on the
scaled o~ (`connav_rl.models.ObservationScaler` with N = 1), ReLU, hidden (256, 256), a
TanhNormal policy head bounded to ``[-v_max, v_max]`` per component with a state-dependent
scale (TorchRL's `NormalParamExtractor`), and twin Q nets on ``[o~, a]`` for TorchRL's
`SACLoss`. The expert's deterministic action is ``v_max * tanh(loc)``, shrunk to the v_max
disc as the environment would.

`load_expert()` returns the shipped weights (``connav_rl/data/expert.pt``, produced by
the command recorded in ``connav_rl/data/expert.json``).
"""

from __future__ import annotations

import json
from importlib import resources
from pathlib import Path

import torch
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import nn
from torchrl.modules import ProbabilisticActor, TanhNormal, ValueOperator

from connav_env.config import EnvConfig
from connav_rl.models import ObservationScaler, shrink_to_norm

OBS_KEY = ("agents", "observation")
ACTION_KEY = ("agents", "action")
HIDDEN = (256, 256)


def expert_obs_dim(n_beams: int = 90) -> int:
    """Length of o~ = [o_l (n_beams), o_v (2), o_g (2)]."""
    return n_beams + 4


def expert_view(obs: torch.Tensor, n_beams: int = 90) -> torch.Tensor:
    """o~ out of the observation of a robot of any team size.

    Args:
        obs: ``[*, D]`` observations ``[o_l, o_v, o_g, o_p]`` (D = n_beams + 2 + 2 + 2(N-1)).
        n_beams: lidar beams.

    Returns:
        ``[*, n_beams + 4]`` the first three parts.
    """
    return obs[..., : expert_obs_dim(n_beams)]


def _mlp(in_dim: int, out_dim: int) -> nn.Sequential:
    layers, width = [], in_dim
    for hidden in HIDDEN:
        layers += [nn.Linear(width, hidden), nn.ReLU()]
        width = hidden
    layers.append(nn.Linear(width, out_dim))
    return nn.Sequential(*layers)


def _single_robot(cfg: EnvConfig) -> EnvConfig:
    return EnvConfig(n_robots=1, n_beams=cfg.n_beams, max_speed=cfg.max_speed,
                     lidar_range=cfg.lidar_range)


class ExpertNet(nn.Module):
    """pi_E's parameter net: o~ (or any team observation) -> ``(loc, scale)`` of a TanhNormal.

    Args:
        cfg: the environment's constants (beams, v_max, lidar range; N is ignored).
    """

    def __init__(self, cfg: EnvConfig) -> None:
        super().__init__()
        self.n_beams = cfg.n_beams
        self.max_speed = cfg.max_speed
        self.scaler = ObservationScaler(_single_robot(cfg))
        self.mlp = _mlp(expert_obs_dim(cfg.n_beams), 4)
        self.head = NormalParamExtractor()

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Distribution parameters.

        Args:
            obs: ``[*, D]`` observations of any team size (only o~ is read).

        Returns:
            ``loc [*, 2]`` and ``scale [*, 2]`` (pre-tanh).
        """
        return self.head(self.mlp(self.scaler(expert_view(obs, self.n_beams))))

    def act(self, obs: torch.Tensor) -> torch.Tensor:
        """Deterministic expert action ``[*, 2]`` in m/s, on or inside the v_max disc."""
        loc, _ = self(obs)
        return shrink_to_norm(self.max_speed * torch.tanh(loc), self.max_speed)


class Expert(nn.Module):
    """The deterministic expert pi_E: observations of any team size -> velocities.

    Args:
        net: a trained `ExpertNet`.
    """

    def __init__(self, net: ExpertNet) -> None:
        super().__init__()
        self.net = net

    @torch.no_grad()
    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """``[*, D]`` observations -> ``[*, 2]`` actions (norm <= v_max)."""
        return self.net.act(obs)


class ControllerTeacher(nn.Module):
    """Experimental teacher (not the paper's): a scripted controller of `connav_env.controllers`.

    The controllers see each robot's whole observation, teammates included, unlike pi_E,
    which is blind to them: `connav_env.controllers.go_to_goal` keeps the team together by
    a weak cohesion term (``python -m connav_rl.train expert=scripted`` clones it instead of
    pi_E), `connav_env.controllers.lambda2_controller` by the lambda2 gradient (the warm
    start's ``algo.bc_pretrain.teacher=lambda2``).

    Args:
        cfg: the environment's constants (team size N, beams, radii, v_max).
        controller: the function's name in `connav_env.controllers`, one of the values of
            `connav_rl.policies.CONTROLLERS` (``go_to_goal``, ``lambda2_controller``), called
            with its defaults.

    Raises:
        ValueError: ``controller`` names no such controller.
    """

    def __init__(self, cfg: EnvConfig, controller: str = "go_to_goal") -> None:
        super().__init__()
        from connav_env import controllers
        from connav_rl.policies import CONTROLLERS

        if controller not in CONTROLLERS.values():
            raise ValueError(f"controller must be one of {', '.join(CONTROLLERS.values())}, got {controller!r}")
        self.cfg = cfg
        self.controller = controller
        self.act = getattr(controllers, controller)
        """``(obs [..., D], cfg) -> actions [..., 2]``: the controller function itself."""

    @torch.no_grad()
    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """``[*, N, D]`` raw team observations -> ``[*, N, 2]`` velocities (norm <= v_max)."""
        action = self.act(obs.detach().cpu().numpy(), self.cfg)
        return torch.as_tensor(action, dtype=obs.dtype)


def make_expert_actor(cfg: EnvConfig, net: ExpertNet | None = None) -> ProbabilisticActor:
    """pi_E as a TorchRL actor for SAC: reads `OBS_KEY`, writes `ACTION_KEY` ``[*, N, 2]``."""
    net = net or ExpertNet(cfg)
    module = TensorDictModule(net, in_keys=[OBS_KEY],
                              out_keys=[("agents", "loc"), ("agents", "scale")])
    vmax = cfg.max_speed
    return ProbabilisticActor(
        module,
        in_keys={"loc": ("agents", "loc"), "scale": ("agents", "scale")},
        out_keys=[ACTION_KEY],
        distribution_class=TanhNormal,
        distribution_kwargs={"low": -vmax, "high": vmax},
        return_log_prob=False,
    )


class QNet(nn.Module):
    """Q(o~, a) for SAC.

    Args:
        cfg: the environment's constants.
    """

    def __init__(self, cfg: EnvConfig) -> None:
        super().__init__()
        self.n_beams = cfg.n_beams
        self.max_speed = cfg.max_speed
        self.scaler = ObservationScaler(_single_robot(cfg))
        self.mlp = _mlp(expert_obs_dim(cfg.n_beams) + 2, 1)

    def forward(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """``[*, D]`` observations and ``[*, 2]`` actions -> ``[*, 1]`` Q values."""
        x = self.scaler(expert_view(obs, self.n_beams))
        return self.mlp(torch.cat([x, action / self.max_speed], dim=-1))


def make_qvalue(cfg: EnvConfig) -> ValueOperator:
    """A Q net as a TorchRL module writing ``"state_action_value"``."""
    return ValueOperator(QNet(cfg), in_keys=[OBS_KEY, ACTION_KEY],
                         out_keys=["state_action_value"])


def shipped_path(name: str = "expert.pt") -> Path:
    """Path of a file shipped in ``connav_rl/data``."""
    return Path(str(resources.files("connav_rl") / "data" / name))


def save_expert(net: ExpertNet, path: str | Path, meta: dict | None = None) -> None:
    """Write the expert's weights (``.pt``, a plain state dict) and its metadata (``.json``), each atomically."""
    from connav_rl import runlog

    path = Path(path)
    runlog.save_checkpoint(path, net.state_dict())
    if meta is not None:
        runlog.write_atomic(path.with_suffix(".json"), json.dumps(meta, indent=2) + "\n")


def load_expert(path: str | Path | None = None, cfg: EnvConfig | None = None) -> Expert:
    """Load pi_E (default: the shipped weights) as a deterministic, frozen module.

    Args:
        path: a ``.pt`` state dict written by `save_expert`; None for the shipped one.
        cfg: the environment's constants (beams, v_max, lidar range); default `EnvConfig()`.

    Returns:
        An `Expert` in eval mode with ``requires_grad=False`` parameters, mapping
        observations ``[*, D]`` of any team size to actions ``[*, 2]``.

    Raises:
        FileNotFoundError: no file at `path` (or no shipped expert).
    """
    path = Path(path) if path is not None else shipped_path()
    if not path.is_file():
        raise FileNotFoundError(f"no expert weights at {path}")
    net = ExpertNet(cfg or EnvConfig())
    net.load_state_dict(torch.load(path, map_location="cpu", weights_only=True))
    expert = Expert(net).eval()
    for p in expert.parameters():
        p.requires_grad_(False)
    return expert
