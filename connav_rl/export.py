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
(many beyond v_max) and must agree with the torch policy to 1e-5 (`connav_rl.onnx_export`).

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
import json

from connav_rl import onnx_export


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
        onnx_export.require_exporter()  # before torch reads the weights
        net, cfg, label = onnx_export.load_net(args.checkpoint, args.n_robots)
        out = args.out or onnx_export.default_out(args.checkpoint, cfg.n_robots)
        res = onnx_export.export_onnx(net, cfg, out, source=label)
    except (ValueError, ImportError) as err:  # ConfigError is a ValueError
        raise SystemExit(f"connav_rl.export: {err}") from None
    print(json.dumps({"out": res["out"], "n_robots": cfg.n_robots, "obs_dim": cfg.obs_dim,
                      "max_abs_diff": res["max_abs_diff"], "source": label}))
    return res


if __name__ == "__main__":
    main()
