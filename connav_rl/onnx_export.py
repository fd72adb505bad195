"""Export of a trained policy as a deployable ONNX file: the library of ``python -m connav_rl.export``.

`load_net` reads a trained policy's deterministic mean net and the env constants it was
trained with (`connav_rl.policies.load_actor`); `DeployablePolicy` is what the robot runs,
``shrink_to_norm(a_mean(o), v_max)``; `export_onnx` writes it with torch's
``torch.export``-based ONNX exporter (opset `OPSET`, dynamic batch) and the
`connav_env.deploy.PolicySpec` metadata, and replaces the output file only after
`verify_export` found onnxruntime to agree with torch to `TOLERANCE` on
`random_observations`. The file's format is described with the command,
`connav_rl.export`, and in `connav_env.deploy`.
"""

from __future__ import annotations

import contextlib
import io
import logging
import os
import warnings
from importlib.util import find_spec
from pathlib import Path

import numpy as np
import torch
from torch import nn

from connav_env.config import EnvConfig
from connav_env.deploy import INPUT_NAME, OUTPUT_NAME, PolicySpec
from connav_rl import policies
from connav_rl.models import PolicyNet, policy_net, shrink_to_norm

OPSET = 18
"""ONNX opset of the exported graph (onnxruntime >= 1.14 runs it)."""

TOLERANCE = 1e-5
"""Largest accepted difference (m/s) between the onnxruntime and torch actions."""


def load_net(checkpoint: str | Path, n_robots: int | None = None) -> tuple[PolicyNet, EnvConfig, str]:
    """The deterministic mean net of a trained policy and the constants it was trained with.

    Args:
        checkpoint: a run directory, a ``policy.pt``, a ``checkpoint.pt``, ``"shipped"`` or
            ``"shipped:<algo>"`` (see `connav_rl.policies.load_actor`).
        n_robots: team size (which shipped policy, default 4; else checked against the run).

    Returns:
        ``(net, cfg, description of the source)``; the net is in eval mode.

    Raises:
        ConfigError: as `connav_rl.policies.load_actor` (nothing there, an unreadable
            file, a team size or constants that do not fit the weights).
    """
    trained = policies.load_actor(str(checkpoint), n_robots)
    file = Path(trained.info["file"])
    label = f"shipped:{file.name}" if trained.info["kind"] == "shipped" else str(file)
    return policy_net(trained.actor), trained.env_cfg, label


class DeployablePolicy(nn.Module):
    """``observation [B, D] -> shrink(a_mean(o), v_max) [B, 2]``: what the robot executes.

    Args:
        net: the policy's mean net.
        max_speed: v_max.
    """

    def __init__(self, net: PolicyNet, max_speed: float) -> None:
        super().__init__()
        self.net = net
        self.max_speed = float(max_speed)

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        """World-frame velocity commands ``[B, 2]``, norm <= v_max, of raw observations ``[B, D]``."""
        return shrink_to_norm(self.net(observation), self.max_speed)


def require_exporter() -> None:
    """Check that onnx, onnxscript and onnxruntime are installed (before any work is done).

    Raises:
        ImportError: naming the missing packages and the ``export`` extra.
    """
    missing = [name for name in ("onnx", "onnxscript", "onnxruntime") if find_spec(name) is None]
    if missing:
        raise ImportError(f"exporting needs {', '.join(missing)}; install them with: "
                          'pip install "connav_env[rl,export]"')


def random_observations(cfg: EnvConfig, n: int, seed: int = 0) -> np.ndarray:
    """Plausible raw observations ``[n, D]`` float32: lidar in [0, 1], speeds, metres.

    Goals and teammates up to 3 lidar ranges away, so that the mean often exceeds v_max.
    """
    rng = np.random.default_rng(seed)
    obs = rng.normal(0.0, 3.0 * cfg.lidar_range, size=(n, cfg.obs_dim))
    obs[:, : cfg.n_beams] = rng.uniform(0.0, 1.0, size=(n, cfg.n_beams))
    obs[:, cfg.n_beams : cfg.n_beams + 2] = rng.uniform(-cfg.max_speed, cfg.max_speed, size=(n, 2))
    return obs.astype(np.float32)


def verify_export(path: str | Path, net: PolicyNet, cfg: EnvConfig, n: int = 256, seed: int = 0) -> float:
    """Largest difference between onnxruntime on the file and the torch policy.

    Args:
        path: the exported file.
        net: the policy's mean net.
        cfg: its constants.
        n: random observations to compare on.
        seed: their seed.

    Returns:
        ``max |a_onnx - shrink(a_mean, v_max)|`` in m/s.
    """
    import onnxruntime

    obs = random_observations(cfg, n, seed)
    session = onnxruntime.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    (got,) = session.run([OUTPUT_NAME], {INPUT_NAME: obs})
    with torch.no_grad():
        want = DeployablePolicy(net, cfg.max_speed)(torch.from_numpy(obs)).numpy()
    return float(np.abs(got - want).max())


def export_onnx(net: PolicyNet, cfg: EnvConfig, out: str | Path, source: str = "") -> dict:
    """Write the deployable ONNX file of a policy, checked against torch.

    Args:
        net: the policy's mean net (`connav_rl.models.policy_net`).
        cfg: the constants it was trained with.
        out: the ``.onnx`` path to write (atomically).
        source: where the policy came from, kept in the metadata.

    Returns:
        ``{"out", "spec", "max_abs_diff"}``.

    Raises:
        ImportError: onnx, onnxscript or onnxruntime is missing.
        RuntimeError: onnxruntime disagrees with torch by more than `TOLERANCE`.
    """
    require_exporter()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    spec = PolicySpec.from_config(cfg)
    model = DeployablePolicy(net, cfg.max_speed).eval()
    example = torch.zeros(2, cfg.obs_dim)  # batch 2: a batch of 1 would be specialised
    onnx_logger = logging.getLogger("torch.onnx")
    level = onnx_logger.level
    onnx_logger.setLevel(logging.ERROR)  # "torchvision is not installed" notes
    try:
        with warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()):
            warnings.simplefilter("ignore")
            program = torch.onnx.export(
                model, (example,), dynamo=True, input_names=[INPUT_NAME], output_names=[OUTPUT_NAME],
                dynamic_shapes=({0: torch.export.Dim("batch")},), opset_version=OPSET, verbose=False,
            )
    finally:
        onnx_logger.setLevel(level)
    program.model.metadata_props.update(spec.to_metadata())
    program.model.metadata_props["source"] = source
    program.model.metadata_props["exported_with"] = f"torch {torch.__version__}"
    program.model.doc_string = "connav policy: shrink(a_mean(observation), max_speed), world frame"
    tmp = out.with_name(out.name + ".tmp")
    program.save(str(tmp))
    try:
        diff = verify_export(tmp, net, cfg)
        if not diff <= TOLERANCE:
            raise RuntimeError(f"the exported policy differs from torch by {diff:.2e} m/s (> {TOLERANCE})")
        os.replace(tmp, out)
    finally:
        tmp.unlink(missing_ok=True)
    return {"out": str(out), "spec": spec.to_metadata(), "max_abs_diff": diff}


def default_out(source: str, n_robots: int) -> Path:
    """``<run dir>/policy.onnx``, ``<file>.onnx`` beside a file, ``policy_<algo>_n{N}.onnx`` for shipped."""
    from connav_rl.policies import shipped_algo

    algo = shipped_algo(source)
    if algo is not None:
        return Path(f"policy_{algo}_n{n_robots}.onnx")
    path = Path(source)
    return path / "policy.onnx" if path.is_dir() else path.with_suffix(".onnx")
