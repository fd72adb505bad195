"""The policy, value and cost-value networks of the paper (section III-D) as TorchRL modules.

The policy pi_theta maps one robot's observation ``o = [o_l, o_v, o_g, o_p]`` (section
III-A, laid out by `connav_env.config.obs_layout`) to the mean of a Gaussian over its
velocity command ``a = [vx, vy]``:

* ``o_l`` (the lidar, already in [0, 1]) goes through `LidarEncoder`: Conv1D(32, 5, 2) ->
  Conv1D(32, 3, 2) -> FC 256, the filters / kernel / stride of the works the paper follows
  (Long et al. 2018, Lin et al. 2019). With 90 beams the two convolutions give 43 and 21
  positions, so the FC maps 32 * 21 = 672 features to 256. No padding, as there.
* The lidar feature is concatenated with ``[o_v, o_g, o_p]`` and fed to two hidden FC layers
  (128, 64) and a last FC layer giving ``a_mean`` (2 numbers).
* ``a_logstd`` is a separate, state-independent parameter vector (2 numbers, TorchRL's
  `AddStateIndependentNormalScale` with the ``exp`` mapping), initialised to
  ``log(0.3 * v_max)`` so that the first policies explore at about a third of full speed.
  pi_theta = N(a_mean, exp(a_logstd)), independent over vx and vy.
* The value nets V and V_c are plain MLPs on the whole observation: two hidden FC layers
  (128, 64) and a scalar output, as the paper describes them ("two hidden and one output FC
  layers to map the observation o to value estimates"); they have no convolution.

Every activation is tanh (`connav_rl.fast_tanh`: the same function, vectorised on CPU),
every layer is orthogonally initialised with zero bias: gain
sqrt(2) for the hidden layers (convolutions included), 0.01 for the policy's last layer
(a near-zero, input-independent mean at the start), 1.0 for the value outputs (Engstrom
et al. 2019, "Implementation Matters"; OpenAI baselines; CleanRL).

Input scaling. The environment speaks physical units; each net rescales its input by fixed
constants kept in a buffer (`ObservationScaler`), so that a policy exported with its
``state_dict`` takes raw sensor values: lidar x 1 (already ``hit / lidar_range``), velocity
/ v_max (so in [-1, 1]), goal and teammate positions / lidar_range (so a teammate at the
edge of the communication range is 0.3 and a goal at the lidar's reach is 1, in the same
unit as the lidar reading).

Actions and the norm limit ||a|| <= v_max (paper III-A, "we shrink the output of the
policy"). The policy is a plain Gaussian on the *unconstrained* action and the actor writes
that raw sample; the shrink ``a * min(1, v_max / ||a||)`` is part of the environment's
dynamics (connav_env applies it to any finite action, see docs/ARCHITECTURE.md). The
log-probability stored at collection time and the one the loss recomputes are therefore
both the exact density of the same stored sample under N(loc, scale): no change of
variables, no clipping correction, no bias. A squashing distribution (TanhNormal) would
need its Jacobian and would not even map the box onto the disc. The mean is left linear by
default (``ModelConfig.tanh_mean=False``): the paper shrinks the policy output rather than
bounding it, the behaviour-cloning targets of the expert lie on the disc's edge (often on
an axis, where a per-component ``v_max * tanh`` would have to saturate to reach them), and
the small output gain keeps the initial mean near zero anyway. ``tanh_mean=True`` gives
``v_max * tanh(.)`` per component for those who want the mean inside the action box.
Evaluation and export use the deterministic action, i.e. the mean (``loc``), which the
environment (or the robot, via `shrink_to_norm`) shrinks the same way.

Robots share one set of parameters: every net acts on the last dimension only, so any
leading dims (``[B, N]`` for B envs of N robots) pass through, and robot i's action depends
on robot i's observation alone.

Tensordict keys: `make_actor` reads ``("agents", "observation")`` ``[*, N, D]`` and writes
``("agents", "loc")``, ``("agents", "scale")``, ``("agents", "action")`` (all ``[*, N, 2]``)
and ``("agents", "action_log_prob")`` ``[*, N]`` (the sum over vx, vy). `make_critic` writes
``("agents", "state_value")`` or ``("agents", "cost_value")`` ``[*, N, 1]``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from tensordict.nn import AddStateIndependentNormalScale, TensorDictModule
from torch import nn
from torchrl.envs.utils import ExplorationType
from torchrl.modules import IndependentNormal, ProbabilisticActor, ValueOperator

from connav_env.config import EnvConfig, obs_layout
from connav_rl.fast_tanh import Tanh, tanh

OBS_KEY = ("agents", "observation")
LOC_KEY = ("agents", "loc")
SCALE_KEY = ("agents", "scale")
ACTION_KEY = ("agents", "action")
LOG_PROB_KEY = ("agents", "action_log_prob")
STATE_VALUE_KEY = ("agents", "state_value")
COST_VALUE_KEY = ("agents", "cost_value")
VALUE_KEYS: dict[str, tuple[str, str]] = {
    "state_value": STATE_VALUE_KEY,
    "cost_value": COST_VALUE_KEY,
}
"""Output key of `make_critic` for each accepted ``name``."""

ACTION_DIM = 2
HIDDEN_GAIN = math.sqrt(2.0)
"""Orthogonal-init gain of every hidden layer (baselines / CleanRL / Engstrom et al. 2019)."""
POLICY_OUT_GAIN = 0.01
"""Gain of the policy's last layer: the initial mean is near zero whatever the input."""
VALUE_OUT_GAIN = 1.0
"""Gain of the value nets' last layer."""


def _int_tuple(name: str, value: Sequence[int]) -> tuple[int, ...]:
    """``value`` as a non-empty tuple of positive ints (Hydra hands lists over)."""
    try:
        out = tuple(value)
    except TypeError:
        raise ValueError(f"{name} must be a sequence of positive ints, got {value!r}") from None
    if not out or any(isinstance(v, bool) or not isinstance(v, int) or v < 1 for v in out):
        raise ValueError(f"{name} must be a non-empty sequence of positive ints, got {value!r}")
    return out


@dataclass(frozen=True)
class ModelConfig:
    """Sizes and initial values of the networks (defaults: paper III-D and the works it cites).

    Attributes:
        conv_channels: filters of each Conv1D layer of the lidar encoder.
        conv_kernels: kernel size of each Conv1D layer.
        conv_strides: stride of each Conv1D layer.
        lidar_features: width of the FC layer after the convolutions.
        policy_hidden: widths of the policy's hidden FC layers after the concatenation.
        value_hidden: widths of the hidden FC layers of V and V_c.
        init_std_ratio: initial standard deviation of each action component, as a
            fraction of v_max (the log std starts at ``log(init_std_ratio * v_max)``).
        tanh_mean: bound the mean per component by ``v_max * tanh(.)``; off by default
            (the environment shrinks any action to the v_max disc).
    """

    conv_channels: tuple[int, ...] = (32, 32)
    conv_kernels: tuple[int, ...] = (5, 3)
    conv_strides: tuple[int, ...] = (2, 2)
    lidar_features: int = 256
    policy_hidden: tuple[int, ...] = (128, 64)
    value_hidden: tuple[int, ...] = (128, 64)
    init_std_ratio: float = 0.3
    tanh_mean: bool = False

    def __post_init__(self) -> None:
        for name in ("conv_channels", "conv_kernels", "conv_strides", "policy_hidden",
                     "value_hidden"):
            object.__setattr__(self, name, _int_tuple(name, getattr(self, name)))
        n_conv = len(self.conv_channels)
        if len(self.conv_kernels) != n_conv or len(self.conv_strides) != n_conv:
            raise ValueError(
                "conv_channels, conv_kernels and conv_strides must have the same length, got "
                f"{self.conv_channels}, {self.conv_kernels}, {self.conv_strides}"
            )
        _int_tuple("lidar_features", (self.lidar_features,))
        ratio = self.init_std_ratio
        if isinstance(ratio, bool) or not isinstance(ratio, (int, float)) or not (
            math.isfinite(ratio) and ratio > 0
        ):
            raise ValueError(f"init_std_ratio must be a finite number > 0, got {ratio!r}")
        if not isinstance(self.tanh_mean, bool):
            raise ValueError(f"tanh_mean must be a bool, got {self.tanh_mean!r}")


def orthogonal_init(layer: nn.Linear | nn.Conv1d, gain: float) -> None:
    """Orthogonal weights scaled by ``gain`` and zero bias, in place.

    A convolution's weight ``[out, in, kernel]`` is treated as the matrix
    ``[out, in * kernel]`` (what `torch.nn.init.orthogonal_` does).
    """
    nn.init.orthogonal_(layer.weight, gain=gain)
    nn.init.zeros_(layer.bias)


def tanh_mlp(in_dim: int, hidden: Sequence[int], out_dim: int, out_gain: float) -> nn.Sequential:
    """``Linear -> tanh`` for each hidden width, then a linear output layer.

    Args:
        in_dim: input width.
        hidden: hidden widths; each layer is initialised with `HIDDEN_GAIN`.
        out_dim: output width.
        out_gain: orthogonal-init gain of the output layer.

    Returns:
        A module mapping ``[*, in_dim]`` to ``[*, out_dim]``.
    """
    layers: list[nn.Module] = []
    width = in_dim
    for h in hidden:
        linear = nn.Linear(width, h)
        orthogonal_init(linear, HIDDEN_GAIN)
        layers += [linear, Tanh()]
        width = h
    out = nn.Linear(width, out_dim)
    orthogonal_init(out, out_gain)
    layers.append(out)
    return nn.Sequential(*layers)


class ObservationScaler(nn.Module):
    """Divides a raw observation by fixed physical constants (see the module docstring).

    The constants live in the buffer ``scale`` ``[D]`` (saved with the ``state_dict``):
    1 for the lidar, 1 / v_max for the velocity, 1 / lidar_range for the goal and
    teammate positions.

    Args:
        cfg: the environment's constants; fixes N, the beam count and the units.
    """

    def __init__(self, cfg: EnvConfig) -> None:
        super().__init__()
        layout = obs_layout(cfg.n_robots, cfg.n_beams)
        scale = torch.ones(cfg.obs_dim)
        scale[layout["velocity"]] = 1.0 / cfg.max_speed
        scale[layout["goal"]] = 1.0 / cfg.lidar_range
        scale[layout["teammates"]] = 1.0 / cfg.lidar_range
        self.register_buffer("scale", scale)
        self.obs_dim = cfg.obs_dim
        self.n_robots = cfg.n_robots

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """Scale an observation.

        Args:
            obs: ``[*, D]`` raw observations (m, m/s, lidar in [0, 1]).

        Returns:
            ``[*, D]`` scaled observations.

        Raises:
            ValueError: the last dimension is not D.
        """
        if obs.shape[-1:] != (self.obs_dim,):
            raise ValueError(
                f"expected observations [..., {self.obs_dim}] (N = {self.n_robots} robots), "
                f"got shape {tuple(obs.shape)}"
            )
        return obs * self.scale


class LidarEncoder(nn.Module):
    """Lidar feature extractor: Conv1D layers then one FC layer, tanh after each.

    Args:
        n_beams: length L of the scan.
        channels: filters of each Conv1D layer.
        kernels: kernel size of each Conv1D layer.
        strides: stride of each Conv1D layer.
        features: output width F.

    Raises:
        ValueError: the scan is too short for the convolutions.
    """

    def __init__(
        self,
        n_beams: int,
        channels: Sequence[int] = (32, 32),
        kernels: Sequence[int] = (5, 3),
        strides: Sequence[int] = (2, 2),
        features: int = 256,
    ) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        in_channels, length = 1, n_beams
        for c, k, s in zip(channels, kernels, strides, strict=True):
            if length < k:
                raise ValueError(
                    f"a scan of {n_beams} beams is too short for the kernels {tuple(kernels)}"
                )
            conv = nn.Conv1d(in_channels, c, kernel_size=k, stride=s)
            orthogonal_init(conv, HIDDEN_GAIN)
            layers += [conv, Tanh()]
            in_channels, length = c, (length - k) // s + 1
        self.conv = nn.Sequential(*layers)
        self.fc = nn.Linear(in_channels * length, features)
        orthogonal_init(self.fc, HIDDEN_GAIN)
        self.n_beams = n_beams
        self.out_features = features

    def forward(self, lidar: torch.Tensor) -> torch.Tensor:
        """Encode scans.

        Args:
            lidar: ``[*, L]`` normalised ranges.

        Returns:
            ``[*, F]`` features in (-1, 1).
        """
        lead = lidar.shape[:-1]
        x = self.conv(lidar.reshape(-1, 1, self.n_beams))
        x = tanh(self.fc(x.flatten(1)))
        return x.reshape(*lead, self.out_features)


class PolicyNet(nn.Module):
    """The policy mean ``a_mean(o)`` (paper III-D, policy network); a plain module for export.

    Args:
        cfg: the environment's constants (N, beams, v_max, lidar range).
        model_cfg: layer sizes; defaults to `ModelConfig()`.
    """

    def __init__(self, cfg: EnvConfig, model_cfg: ModelConfig | None = None) -> None:
        super().__init__()
        model_cfg = model_cfg or ModelConfig()
        self.scaler = ObservationScaler(cfg)
        self.encoder = LidarEncoder(
            cfg.n_beams,
            model_cfg.conv_channels,
            model_cfg.conv_kernels,
            model_cfg.conv_strides,
            model_cfg.lidar_features,
        )
        rest = cfg.obs_dim - cfg.n_beams  # o_v, o_g, o_p
        self.trunk = tanh_mlp(
            model_cfg.lidar_features + rest, model_cfg.policy_hidden, ACTION_DIM, POLICY_OUT_GAIN
        )
        self.n_beams = cfg.n_beams
        self.max_speed = cfg.max_speed
        self.tanh_mean = model_cfg.tanh_mean

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """Mean velocity command of each robot.

        Args:
            obs: ``[*, D]`` raw observations, ``[o_l, o_v, o_g, o_p]``.

        Returns:
            ``[*, 2]`` mean ``[vx, vy]`` in m/s (not shrunk to the v_max disc).
        """
        x = self.scaler(obs)
        feature = self.encoder(x[..., : self.n_beams])
        loc = self.trunk(torch.cat([feature, x[..., self.n_beams :]], dim=-1))
        if self.tanh_mean:
            loc = self.max_speed * torch.tanh(loc)
        return loc


MIN_TARGET_SCALE = 1.0
"""Floor of the value nets' output scale (in reward or cost units), so that a batch of
equal targets (e.g. all-zero costs) does not blow the last layer up."""


class ValueNet(nn.Module):
    """A value estimate from one robot's observation: V or V_c (paper III-D, value network).

    ``V(o) = out_loc + out_scale * mlp(scaled o)``: the tanh MLP works on standardised
    targets and the two buffers carry the return's scale, so that the output weights alone
    need not reach returns of tens to hundreds (why: docs/DECISIONS.md, "Notes moved from
    the code"). `renormalize` moves the buffers to a batch's target statistics while
    keeping every output unchanged (the "preserving outputs" step of Pop-Art, van Hasselt
    et al. 2016), the way rllab's L-BFGS baselines normalise their outputs.

    Each linear layer k of the MLP reads its input minus the buffer ``centre<k>`` (``[D]``
    for the first, the width below for the others): zeros, the paper's plain MLP, unless
    `centre_inputs` moves them to a batch's means (output-preserving too; experimental,
    ``docs/DECISIONS.md`` section 27).

    Args:
        cfg: the environment's constants (N, beams, units).
        model_cfg: layer sizes; defaults to `ModelConfig()`.
    """

    def __init__(self, cfg: EnvConfig, model_cfg: ModelConfig | None = None) -> None:
        super().__init__()
        model_cfg = model_cfg or ModelConfig()
        self.scaler = ObservationScaler(cfg)
        self.mlp = tanh_mlp(cfg.obs_dim, model_cfg.value_hidden, 1, VALUE_OUT_GAIN)
        self.register_buffer("out_loc", torch.zeros(()))
        self.register_buffer("out_scale", torch.ones(()))
        self.linear_layers = [m for m in self.mlp if isinstance(m, nn.Linear)]
        for k, layer in enumerate(self.linear_layers):
            self.register_buffer(f"centre{k}", torch.zeros(layer.in_features))

    def centres(self) -> list[torch.Tensor]:
        """The buffers ``centre<k>``, one per linear layer of ``mlp``, in order."""
        return [getattr(self, f"centre{k}") for k in range(len(self.linear_layers))]

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs) -> None:
        # a state dict saved before the centres existed is one of the plain, uncentred MLP
        for k, centre in enumerate(self.centres()):
            state_dict.setdefault(f"{prefix}centre{k}", torch.zeros_like(centre))
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """Value of each robot's observation.

        Args:
            obs: ``[*, D]`` raw observations.

        Returns:
            ``[*, 1]`` values.
        """
        return self.out_loc + self.out_scale * self._mlp(self.scaler(obs))

    def _mlp(self, x: torch.Tensor, inputs: list[torch.Tensor] | None = None) -> torch.Tensor:
        """``mlp`` with each linear layer's input centred; appends those inputs to ``inputs``."""
        centres = iter(self.centres())
        for layer in self.mlp:
            if isinstance(layer, nn.Linear):
                if inputs is not None:
                    inputs.append(x)
                x = layer(x - next(centres))
            else:
                x = layer(x)
        return x

    @torch.no_grad()
    def renormalize(self, targets: torch.Tensor) -> float:
        """Move the output buffers to the mean and std of ``targets``, keeping V unchanged.

        With old ``(mu0, s0)`` and new ``(mu1, s1)`` the last layer becomes
        ``W' = W s0 / s1`` and ``b' = (s0 b + mu0 - mu1) / s1``, so
        ``mu1 + s1 (W' h + b') = mu0 + s0 (W h + b)`` for every hidden ``h``.

        Args:
            targets: ``[*]`` value targets of a batch.

        Returns:
            The new scale ``s1`` (>= `MIN_TARGET_SCALE`).
        """
        mu1 = targets.mean()
        s1 = targets.std().clamp_min(MIN_TARGET_SCALE) if targets.numel() > 1 else \
            torch.tensor(MIN_TARGET_SCALE)
        last = self.mlp[-1]
        mu0, s0 = self.out_loc.clone(), self.out_scale.clone()
        last.weight.mul_(s0 / s1)
        last.bias.mul_(s0).add_(mu0 - mu1).div_(s1)
        self.out_loc.copy_(mu1)
        self.out_scale.copy_(s1)
        return float(s1)

    @torch.no_grad()
    def centre_inputs(self, obs: torch.Tensor) -> None:
        """Move every ``centre<k>`` to the mean input of layer k over ``obs``, keeping V unchanged.

        Layer by layer from the first: with old centre ``m0`` and new ``m1`` the layer's bias
        becomes ``b' = b + W (m1 - m0)``, so ``W (x - m1) + b' = W (x - m0) + b`` for every
        input ``x``; the layers above then see the same inputs as before, so their means are
        those of the unchanged net. A fit on centred inputs has no gradient term along the
        inputs' common mean, the term ``(sum of the errors) * mean`` that moves every row of
        a layer the same way on uncentred ones (docs/DECISIONS.md, section 27).

        Args:
            obs: ``[*, D]`` raw observations of a batch.
        """
        inputs: list[torch.Tensor] = []
        self._mlp(self.scaler(obs).reshape(-1, self.centre0.shape[0]), inputs)
        for layer, centre, x in zip(self.linear_layers, self.centres(), inputs):
            m1 = x.mean(0)
            layer.bias.add_(layer.weight @ (m1 - centre))
            centre.copy_(m1)


def make_actor(cfg: EnvConfig, model_cfg: ModelConfig | None = None) -> ProbabilisticActor:
    """The shared stochastic policy pi_theta = N(a_mean(o), exp(a_logstd)) as a TorchRL actor.

    Reads `OBS_KEY` ``[*, N, D]``; writes `LOC_KEY`, `SCALE_KEY`, `ACTION_KEY` ``[*, N, 2]``
    and `LOG_PROB_KEY` ``[*, N]`` (log-density of the raw, unshrunk action, summed over
    vx and vy). It samples by default; under
    ``set_exploration_type(ExplorationType.DETERMINISTIC)`` the action is ``loc``.

    Args:
        cfg: the environment's constants (N, beams, v_max, lidar range).
        model_cfg: layer sizes and initial std; defaults to `ModelConfig()`.

    Returns:
        The actor; its ``loc`` net is `policy_net(actor)`, its log std `log_std(actor)`.
    """
    model_cfg = model_cfg or ModelConfig()
    head = AddStateIndependentNormalScale(
        ACTION_DIM,
        scale_mapping="exp",
        init_value=math.log(model_cfg.init_std_ratio * cfg.max_speed),
    )
    module = TensorDictModule(
        nn.Sequential(PolicyNet(cfg, model_cfg), head),
        in_keys=[OBS_KEY],
        out_keys=[LOC_KEY, SCALE_KEY],
    )
    return ProbabilisticActor(
        module,
        in_keys={"loc": LOC_KEY, "scale": SCALE_KEY},
        out_keys=[ACTION_KEY],
        distribution_class=IndependentNormal,
        distribution_kwargs={"tanh_loc": False},
        return_log_prob=True,
        log_prob_key=LOG_PROB_KEY,
        default_interaction_type=ExplorationType.RANDOM,
    )


def make_critic(
    cfg: EnvConfig, name: str = "state_value", model_cfg: ModelConfig | None = None
) -> ValueOperator:
    """A value net V (``name="state_value"``) or cost-value net V_c (``"cost_value"``).

    Reads `OBS_KEY` ``[*, N, D]`` and writes ``("agents", name)`` ``[*, N, 1]``. Each call
    builds fresh parameters, so V and V_c never share weights.

    Args:
        cfg: the environment's constants.
        name: ``"state_value"`` or ``"cost_value"``.
        model_cfg: layer sizes; defaults to `ModelConfig()`.

    Raises:
        ValueError: an unknown ``name``.
    """
    if name not in VALUE_KEYS:
        raise ValueError(f"name must be one of {sorted(VALUE_KEYS)}, got {name!r}")
    return ValueOperator(ValueNet(cfg, model_cfg), in_keys=[OBS_KEY], out_keys=[VALUE_KEYS[name]])


def policy_net(actor: ProbabilisticActor) -> PolicyNet:
    """The deterministic mean net inside an actor built by `make_actor` (for export)."""
    for module in actor.modules():
        if isinstance(module, PolicyNet):
            return module
    raise ValueError("the actor holds no PolicyNet; build it with make_actor")


def log_std(actor: ProbabilisticActor) -> nn.Parameter:
    """The state-independent log std ``a_logstd`` ``[2]`` of an actor built by `make_actor`."""
    for module in actor.modules():
        if isinstance(module, AddStateIndependentNormalScale):
            return module.state_independent_scale
    raise ValueError("the actor holds no state-independent scale; build it with make_actor")


def shrink_to_norm(action: torch.Tensor, max_norm: float) -> torch.Tensor:
    """Rescale each action to norm <= ``max_norm``, keeping its direction (paper III-A).

    The torch twin of the environment's shrink, for running an exported policy on a robot.

    Args:
        action: ``[*, 2]`` velocity commands.
        max_norm: v_max.

    Returns:
        ``[*, 2]`` ``action * min(1, max_norm / ||action||)``.
    """
    norm = torch.linalg.vector_norm(action, dim=-1, keepdim=True)
    return action * torch.clamp(max_norm / norm.clamp_min(1e-12), max=1.0)
