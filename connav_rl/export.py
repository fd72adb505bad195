"""Export a trained policy for a robot: ``python -m connav_rl.export <checkpoint> [--n-robots N] [--out FILE]``.

The exported file is ONNX: the deterministic policy ``a = shrink(a_mean(o), v_max)`` (the
mean of the Gaussian, rescaled to norm <= v_max as the environment does, paper III-A),
input ``observation`` ``float32[batch, D]`` (raw, as the simulator builds it), output
``action`` ``float32[batch, 2]`` (world-frame ``[vx, vy]`` in m/s). Its ``metadata_props``
carry the observation layout, team size, beams, lidar range, v_max, R_r, R_c, dt and a
format version (`connav_env.deploy.PolicySpec.to_metadata`), which the robot runtime
`connav_env.deploy.PolicyRuntime` checks against what the robot sends.

``checkpoint`` is what ``python -m connav_rl.evaluate checkpoint=`` takes for a trained
policy, loaded by the same loader (`connav_rl.policies.load_actor`): a training run
directory, a ``checkpoint.pt`` or a policy file (``policy.pt``, ``policy_best.pt``), or
``shipped[:<algo>]`` (the packaged team policy ``connav_rl/data/policy_<algo>_n{N}.pt`` for
``--n-robots N``, default 4). The team size and the env constants are the run's (those a
policy file records; else ``env_config.json``, ``config.yaml`` or the checkpoint's
config; for a bare state dict, the width of its input); ``--n-robots`` is checked
against them.

The export is checked before it is written: onnxruntime runs it on random observations
(many beyond v_max) and must agree with the torch policy to 1e-5 (`verify_export`).

Examples::

    python -m connav_rl.export results/runs/cpo_bc_n3_s0              # -> .../policy.onnx
    python -m connav_rl.export shipped --n-robots 3 --out policy_n3.onnx

Needs the ``rl`` and ``export`` extras (torch; onnx and onnxscript for torch's
``torch.export``-based ONNX exporter; onnxruntime for the check). The file is opset 18
(onnxruntime >= 1.14). Prints one JSON line: the output path, team size, observation size,
the largest onnxruntime-torch difference and the source.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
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


def _require_exporter() -> None:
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
    _require_exporter()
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


def main(argv: list[str] | None = None) -> dict:
    """Command line: export ``source`` and print one JSON line."""
    parser = argparse.ArgumentParser(prog="python -m connav_rl.export",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint", help="run directory, policy.pt, checkpoint.pt, 'shipped' or 'shipped:<algo>'")
    parser.add_argument("--n-robots", type=int, default=None,
                        help="team size (shipped: which policy, default 4; else checked)")
    parser.add_argument("--out", default=None, help="the .onnx file (default: beside the checkpoint)")
    args = parser.parse_args(argv)
    try:
        _require_exporter()  # before torch reads the weights
        net, cfg, label = load_net(args.checkpoint, args.n_robots)
        res = export_onnx(net, cfg, args.out or default_out(args.checkpoint, cfg.n_robots), source=label)
    except (ValueError, ImportError) as err:  # ConfigError is a ValueError
        raise SystemExit(f"connav_rl.export: {err}") from None
    print(json.dumps({"out": res["out"], "n_robots": cfg.n_robots, "obs_dim": cfg.obs_dim,
                      "max_abs_diff": res["max_abs_diff"], "source": label}))
    return res


if __name__ == "__main__":
    main()
