"""Latency of one robot-side control step (`connav_env.deploy.PolicyRuntime.act`); not a test.

One call = resample a raw 360-degree ``LaserScan`` onto the simulator's 90 beams, build the
observation (pose, velocity, goal, 3 teammates: N = 4), run the exported ONNX policy with
onnxruntime on one thread, shrink to v_max and rotate into the robot's frame. The target is
at most 1 ms a call on this machine; the real robot's budget is 100 ms (10 Hz) on a much
slower board. The policy is the paper's network (`connav_rl.models`) exported by
`connav_rl.onnx_export` from an untrained actor (the weights do not change the time), or the
file given with ``--policy``. Scans: 400 readings (an RPLIDAR A2 at 10 Hz) and 1600 (A3),
with some ``inf`` and ``NaN`` readings. Other processes share a small machine: the JSON
keeps the load average.

Usage::

    python -m bench.bench_deploy                     # median of 5000 calls per row
    python -m bench.bench_deploy --calls 500 --json out.json --policy policy.onnx

Prints a table (median, 90th and 99th percentile, microseconds) and writes JSON (default
``bench/results_deploy.json``).
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import statistics
import tempfile
import time
from collections.abc import Callable
from importlib.util import find_spec
from pathlib import Path

import numpy as np

from bench import write_result

DEFAULT_JSON = os.path.join(os.path.dirname(__file__), "results_deploy.json")
N_ROBOTS = 4
ACT_ROW = "deploy: PolicyRuntime.act, 400-reading scan, N=4, us"


def make_policy(folder: str | Path, n_robots: int = N_ROBOTS) -> Path:
    """Export an untrained actor of the paper's network to ``folder/policy.onnx`` (needs torch)."""
    import torch

    from connav_env.config import EnvConfig
    from connav_rl.models import make_actor, policy_net
    from connav_rl.onnx_export import export_onnx

    torch.manual_seed(0)
    cfg = EnvConfig(n_robots=n_robots)
    return Path(export_onnx(policy_net(make_actor(cfg)).eval(), cfg, Path(folder) / "policy.onnx",
                            source="bench: untrained")["out"])


def make_inputs(n_readings: int, seed: int = 0) -> dict:
    """One robot's sensors: a ROS-style scan (``rplidar_ros`` spacing) and its world state."""
    from connav_env.deploy import Scan

    rng = np.random.default_rng(seed)
    ranges = rng.uniform(0.2, 10.0, n_readings)
    ranges[rng.random(n_readings) < 0.05] = np.inf
    ranges[rng.random(n_readings) < 0.02] = np.nan
    scan = Scan(ranges, -math.pi, 2 * math.pi / (n_readings - 1), 0.15, 12.0)
    return {"scan": scan, "pose": (2.0, 3.0, 0.4), "velocity": (0.2, -0.1), "goal": (6.0, 6.0),
            "teammates": [(2.5, 3.0), (2.0, 3.7), (1.4, 2.9)]}


def time_calls(fn: Callable[[], object], calls: int, warmup: int = 200) -> dict:
    """Median, 90th and 99th percentile of ``fn()`` in microseconds over ``calls`` calls."""
    for _ in range(warmup):
        fn()
    times = np.empty(calls)
    for k in range(calls):
        t0 = time.perf_counter()
        fn()
        times[k] = time.perf_counter() - t0
    times *= 1e6
    return {"median_us": float(statistics.median(times)), "p90_us": float(np.percentile(times, 90)),
            "p99_us": float(np.percentile(times, 99)), "calls": calls}


def bench_deploy(policy: str | Path | None = None, calls: int = 5000) -> dict:
    """Time the runtime's steps on scans of 400 and 1600 readings.

    Args:
        policy: an exported ``.onnx`` for a team of `N_ROBOTS` (None: export an untrained
            actor first).
        calls: timed calls per row (after 200 warm-up calls).

    Returns:
        ``{"rows": {name: timing}, "policy": path, "loadavg_before", "loadavg_after", "machine"}``.
    """
    from connav_env.deploy import PolicyRuntime

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(policy) if policy is not None else make_policy(tmp)
        runtimes = {m: PolicyRuntime(path, n_robots=N_ROBOTS, resample=m) for m in ("nearest", "min")}
        load_before = os.getloadavg()
        rows = {}
        for readings in (400, 1600):
            inputs = make_inputs(readings)
            for method, rt in runtimes.items():
                rows[f"act, {readings} readings, {method}"] = time_calls(lambda rt=rt, i=inputs: rt.act(**i), calls)
            near = runtimes["nearest"]
            rows[f"observation only, {readings} readings"] = time_calls(
                lambda rt=near, i=inputs: rt.observation(**i), calls)
        obs = runtimes["nearest"].observation(**make_inputs(400))
        rows["policy only (onnxruntime, 1 thread)"] = time_calls(lambda: runtimes["nearest"].policy(obs), calls)
    import onnxruntime

    return {"rows": rows, "policy": str(policy) if policy is not None else "untrained export",
            "n_robots": N_ROBOTS, "onnxruntime": onnxruntime.__version__,
            "loadavg_before": load_before, "loadavg_after": os.getloadavg(),
            "machine": {"python": platform.python_version(), "cpus": os.cpu_count(),
                        "platform": platform.platform()}}


def deploy_rows(quick: bool = False) -> dict:
    """`bench.run`'s part: the median ``act`` latency, or {} without onnxruntime / the export side."""
    if any(find_spec(m) is None for m in ("onnxruntime", "torch", "onnxscript")):
        return {}
    res = bench_deploy(calls=300 if quick else 5000)
    median = res["rows"]["act, 400 readings, nearest"]["median_us"]
    return {"deploy": res, "deploy_rows": [(ACT_ROW, median)]}


def main(argv: list[str] | None = None) -> dict:
    """Command line: print the table and write the JSON."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--policy", default=None, help="an exported .onnx (default: an untrained export)")
    parser.add_argument("--calls", type=int, default=5000)
    parser.add_argument("--json", default=DEFAULT_JSON, help="write the result to this file")
    args = parser.parse_args(argv)
    if args.calls < 1:
        parser.error(f"--calls must be >= 1, got {args.calls}")
    res = bench_deploy(args.policy, args.calls)
    width = max(len(name) for name in res["rows"])
    print(f"{'connav_env.deploy, N = 4 (' + str(args.calls) + ' calls)':<{width}}  median us     p90     p99")
    for name, t in res["rows"].items():
        print(f"{name:<{width}}  {t['median_us']:9.1f} {t['p90_us']:7.1f} {t['p99_us']:7.1f}")
    print(f"load average before/after: {res['loadavg_before'][0]:.2f} / {res['loadavg_after'][0]:.2f}")
    if args.json:
        write_result(res, args.json, "bench.bench_deploy", argv)
    return res


if __name__ == "__main__":
    main()
