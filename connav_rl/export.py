"""Export a trained policy for a robot: ``python -m connav_rl.export <source> [--out FILE]``.

The exported file is ONNX: the deterministic policy ``a = shrink(a_mean(o), v_max)`` (the
mean of the Gaussian, rescaled to norm <= v_max as the environment does, paper III-A),
input ``observation`` ``float32[batch, D]`` (raw, as the simulator builds it), output
``action`` ``float32[batch, 2]`` (world-frame ``[vx, vy]`` in m/s). Its ``metadata_props``
carry the observation layout, team size, beams, lidar range, v_max, R_r, R_c, dt and a
format version (`connav_env.deploy.PolicySpec.to_metadata`), which the robot runtime
`connav_env.deploy.PolicyRuntime` checks against what the robot sends.

``source`` is one of

* a training run directory (``checkpoint.pt``, else ``policy.pt``, and ``config.yaml``;
  see `connav_rl.train`);
* a ``policy.pt`` (the actor's ``state_dict``; the team size and units are read from a
  ``config.yaml`` beside it, else from ``--n-robots`` or the policy's input width);
* a ``checkpoint.pt`` (``{"loss": CPOLoss state_dict, "config": ...}``);
* ``shipped``: the shipped team policy ``connav_rl/data/policy_n{N}.pt`` for
  ``--n-robots N`` (default 4), its run config read from ``policy_n{N}.json`` beside it.

The export is checked before it is written: onnxruntime runs it on random observations
(many beyond v_max) and must agree with the torch policy to 1e-5 (`verify_export`).

Examples::

    python -m connav_rl.export results/runs/cpo_bc_n3_s0              # -> .../policy.onnx
    python -m connav_rl.export shipped --n-robots 3 --out policy_n3.onnx

Needs the ``rl`` and ``export`` extras (torch; onnx and onnxscript for torch's
``torch.export``-based ONNX exporter; onnxruntime for the check). The file is opset 18
(onnxruntime >= 1.14). Prints one JSON line: the output path, the spec and the check.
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
from connav_rl.models import ModelConfig, PolicyNet, make_actor, policy_net, shrink_to_norm

OPSET = 18
"""ONNX opset of the exported graph (onnxruntime >= 1.14 runs it)."""

TOLERANCE = 1e-5
"""Largest accepted difference (m/s) between the onnxruntime and torch actions."""

SCALE_KEY = "module.0.module.0.scaler.scale"
"""Key of the `ObservationScaler` buffer in an actor's ``state_dict`` (its length is D)."""

def shipped_policy_path(n_robots: int, data_dir: str | Path | None = None) -> Path:
    """The shipped team policy for N robots: ``connav_rl/data/policy_n{N}.pt``.

    Args:
        n_robots: team size N.
        data_dir: where to look instead of the package's ``data`` folder.

    Returns:
        The path of an existing file.

    Raises:
        FileNotFoundError: no shipped policy for this team size.
    """
    path = policies.shipped_policy_path(n_robots)
    if data_dir is not None:
        path = Path(data_dir) / path.name
    if not path.is_file():
        have = sorted(p.name for p in path.parent.glob("policy_n*.pt"))
        raise FileNotFoundError(
            f"source shipped: no shipped policy for n_robots={n_robots} ({path} is absent; shipped: "
            f"{', '.join(have) or 'none'}); train one with python -m connav_rl.train "
            f"n_robots={n_robots} and export its run directory")
    return path


def _load(path: Path) -> object:
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # unpickling raises many types
        raise ValueError(f"source: cannot read {path} as a torch file ({err})") from None


def actor_state(obj: object, where: str = "source") -> dict[str, torch.Tensor]:
    """The actor ``state_dict`` inside a ``policy.pt`` or a training ``checkpoint.pt``.

    Args:
        obj: what `torch.load` returned.
        where: the argument named in the errors.

    Returns:
        The state dict of a `connav_rl.models.make_actor` actor.

    Raises:
        ValueError: neither an actor state dict nor a checkpoint holding one.
    """
    if isinstance(obj, dict) and isinstance(obj.get("loss"), dict):
        prefix = "actor_network."
        obj = {k[len(prefix):]: v for k, v in obj["loss"].items() if k.startswith(prefix)}
    if not isinstance(obj, dict) or SCALE_KEY not in obj:
        raise ValueError(f"{where}: not an actor state_dict (policy.pt) nor a training checkpoint "
                         "(checkpoint.pt with a 'loss' entry)")
    return obj


def _run_config(path: Path, state: object) -> dict | None:
    """The run's training config (a checkpoint's, a ``config.yaml`` beside, a shipped JSON's), or None.

    A checkpoint's ``config`` entry first, then a ``config.yaml`` beside the file, then a
    shipped policy's provenance JSON (``policy_n{N}.json``, its ``config``).
    """
    if isinstance(state, dict) and isinstance(state.get("config"), dict):
        return state["config"]
    yaml = path.parent / "config.yaml"
    if yaml.is_file():
        from omegaconf import OmegaConf

        return OmegaConf.to_container(OmegaConf.load(yaml), resolve=True)
    meta = path.with_suffix(".json")
    if meta.is_file():
        config = json.loads(meta.read_text()).get("config")
        return config if isinstance(config, dict) else None
    return None


def env_config(run_cfg: dict | None, n_robots: int | None, scale: torch.Tensor) -> EnvConfig:
    """The environment constants a policy was trained with, checked against its input scaler.

    Args:
        run_cfg: the run's resolved training config (``n_robots``, ``env``), or None.
        n_robots: the team size asked for on the command line, or None.
        scale: the policy's `ObservationScaler` buffer ``[D]`` (1, 1 / v_max, 1 / lidar range).

    Returns:
        The `EnvConfig`.

    Raises:
        ValueError: the team size asked for, the run's config and the policy disagree.
    """
    kwargs: dict = {}
    if run_cfg is not None:
        kwargs = policies.env_options(run_cfg)
        run_n = run_cfg.get("n_robots")
        if n_robots is not None and run_n is not None and n_robots != run_n:
            raise ValueError(f"--n-robots {n_robots}: the run was trained with n_robots={run_n}")
        n_robots = run_n if n_robots is None else n_robots
    dim = int(scale.shape[0])
    if n_robots is None:  # D = n_beams + 4 + 2 (N - 1)
        n_robots = (dim - EnvConfig(**kwargs).n_beams - 4) // 2 + 1
    cfg = EnvConfig(n_robots=int(n_robots), **kwargs)
    if cfg.obs_dim != dim:
        raise ValueError(f"--n-robots {cfg.n_robots}: the policy takes observations of D = {dim}, a team "
                         f"of {cfg.n_robots} robots with {cfg.n_beams} beams gives D = {cfg.obs_dim}")
    from connav_rl.models import ObservationScaler

    if not torch.allclose(ObservationScaler(cfg).scale, scale.float(), rtol=1e-6, atol=0.0):
        raise ValueError("source: the policy's input scaling (v_max, lidar range) differs from the "
                         f"config's max_speed={cfg.max_speed}, lidar_range={cfg.lidar_range}")
    return cfg


def load_policy(source: str | Path, n_robots: int | None = None,
                data_dir: str | Path | None = None) -> tuple[PolicyNet, EnvConfig, str]:
    """The deterministic mean net of a trained policy and the constants it was trained with.

    Args:
        source: a run directory, a ``policy.pt``, a ``checkpoint.pt`` or ``"shipped"``.
        n_robots: team size (needed for ``shipped``, default 4; else checked).
        data_dir: where ``shipped`` looks (default: the package's data folder).

    Returns:
        ``(net, cfg, description of the source)``; the net is in eval mode.

    Raises:
        FileNotFoundError: nothing at ``source``.
        ValueError: an unreadable file, or a team size / config that does not fit.
    """
    if str(source) == "shipped":
        n_robots = 4 if n_robots is None else n_robots
        path = shipped_policy_path(n_robots, data_dir)
        label = f"shipped:{path.name}"
    else:
        path = Path(source)
        if path.is_dir():  # checkpoint.pt always holds the newest weights
            path = next((path / f for f in ("checkpoint.pt", "policy.pt") if (path / f).is_file()),
                        path / "policy.pt")
        if not path.is_file():
            raise FileNotFoundError(f"source: no policy at {path} (a run directory, policy.pt, "
                                    "checkpoint.pt or 'shipped')")
        label = str(path)
    state = _load(path)
    weights = actor_state(state)
    run_cfg = _run_config(path, state)
    cfg = env_config(run_cfg, n_robots, weights[SCALE_KEY])
    try:
        model_cfg = ModelConfig(**run_cfg["model"]) if run_cfg and run_cfg.get("model") else None
    except (TypeError, ValueError) as err:
        raise ValueError(f"source: the run's model config is not usable ({err})") from None
    actor = make_actor(cfg, model_cfg)
    try:
        actor.load_state_dict(weights)
    except RuntimeError as err:
        raise ValueError(f"source: {path} does not fit the connav policy network ({err})") from None
    return policy_net(actor).eval(), cfg, label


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


def default_out(source: str, n_robots: int | None) -> Path:
    """``<run dir>/policy.onnx``, ``<file>.onnx`` beside a file, ``policy_n{N}.onnx`` for shipped."""
    if source == "shipped":
        return Path(f"policy_n{4 if n_robots is None else n_robots}.onnx")
    path = Path(source)
    return path / "policy.onnx" if path.is_dir() else path.with_suffix(".onnx")


def main(argv: list[str] | None = None) -> dict:
    """Command line: export ``source`` and print one JSON line."""
    parser = argparse.ArgumentParser(prog="python -m connav_rl.export",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("source", help="run directory, policy.pt, checkpoint.pt or 'shipped'")
    parser.add_argument("--n-robots", type=int, default=None,
                        help="team size (shipped: which policy, default 4; else checked)")
    parser.add_argument("--out", default=None, help="the .onnx file (default: beside the source)")
    args = parser.parse_args(argv)
    try:
        net, cfg, label = load_policy(args.source, args.n_robots)
        res = export_onnx(net, cfg, args.out or default_out(args.source, args.n_robots), source=label)
    except (FileNotFoundError, ValueError, ImportError) as err:
        raise SystemExit(f"connav_rl.export: {err}") from None
    print(json.dumps({"out": res["out"], "n_robots": cfg.n_robots, "obs_dim": cfg.obs_dim,
                      "max_abs_diff": res["max_abs_diff"], "source": label}))
    return res


if __name__ == "__main__":
    main()
