"""Benchmarks of connav: print a table and write JSON (`make bench`).

Each figure is the median over `--repeats` runs on this machine. Not a test: nothing
here asserts a speed; the README's "Benchmarks" section quotes these numbers.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time

import numpy as np


def bench_vector(num_envs: int, n_robots: int, split: str, steps: int, repeats: int) -> dict:
    """Robot-steps per second of `VectorEnv.step` with random actions (auto-reset included)."""
    import connav_env

    venv = connav_env.VectorEnv(num_envs, n_robots=n_robots, split=split)
    venv.reset(seed=0)
    rng = np.random.default_rng(0)
    acts = rng.uniform(-0.7, 0.7, size=(16, num_envs, n_robots, 2))
    for k in range(20):
        venv.step(acts[k % 16])
    rates, resets = [], []
    for _ in range(repeats):
        done = 0
        t0 = time.perf_counter()
        for k in range(steps):
            _, _, _, term, trunc, _ = venv.step(acts[k % 16])
            done += int((term | trunc).sum())
        dt = time.perf_counter() - t0
        rates.append(steps * num_envs * n_robots / dt)
        resets.append(done / dt)
    return {"robot_steps_per_s": statistics.median(rates), "resets_per_s": statistics.median(resets),
            "runs": rates}


def bench_parallel(n_robots: int, steps: int, repeats: int) -> dict:
    """Microseconds per `ParallelEnv.step` (PettingZoo dicts included, resets excluded)."""
    import connav_env

    env = connav_env.parallel_env(n_robots=n_robots)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    acts = [{a: rng.uniform(-0.2, 0.2, 2) for a in env.possible_agents} for _ in range(64)]
    times = []
    for _ in range(repeats):
        total, count = 0.0, 0
        while count < steps:
            if not env.agents:
                env.reset()
            t0 = time.perf_counter()
            env.step(acts[count % 64])
            total += time.perf_counter() - t0
            count += 1
        times.append(1e6 * total / count)
    return {"us_per_step": statistics.median(times), "runs": times}


def bench_maps(n: int, n_robots: int) -> dict:
    """Milliseconds per generated map (obstacles, formation, solvability check)."""
    from connav_env.config import EnvConfig
    from connav_env.maps import generate_map

    cfg = EnvConfig(n_robots=n_robots)
    times = []
    for seed in range(5_000_000, 5_000_000 + n):
        t0 = time.perf_counter()
        generate_map(seed, cfg)
        times.append(1e3 * (time.perf_counter() - t0))
    return {"ms_per_map": statistics.median(times)}


def bench_lambda2_controller(n_robots: int, calls: int, repeats: int) -> dict:
    """Microseconds of `connav_env.controllers.lambda2_controller` per robot-step decision.

    On observations of a test-map episode after 20 steps (64 maps): one robot's observation
    ``[D]`` per call (what a robot computes each control period), and all 64 x N robots in
    one call (evaluation, training), per robot.
    """
    import connav_env
    from connav_env.controllers import lambda2_controller

    venv = connav_env.VectorEnv(64, n_robots=n_robots, split="test")
    obs, _ = venv.reset(seed=0)
    cfg = venv.cfg
    for _ in range(20):
        obs, *_ = venv.step(lambda2_controller(obs, cfg))
    rows = obs.reshape(-1, cfg.obs_dim).astype(np.float64)
    one, batched = [], []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for k in range(calls):
            lambda2_controller(rows[k % len(rows)], cfg)
        one.append(1e6 * (time.perf_counter() - t0) / calls)
        t0 = time.perf_counter()
        for _ in range(max(calls // 50, 1)):
            lambda2_controller(obs, cfg)
        batched.append(1e6 * (time.perf_counter() - t0) / (max(calls // 50, 1) * len(rows)))
    return {"one_robot_us": statistics.median(one), "batched_us_per_robot": statistics.median(batched),
            "runs_one_robot_us": one, "runs_batched_us_per_robot": batched}


def bench_import(repeats: int) -> dict:
    """Seconds of `import connav_env` plus a first step: cold (empty numba cache) and cached."""
    code = "import connav_env; e = connav_env.parallel_env(); e.reset(seed=0); " \
           "e.step({a: [0.1, 0.0] for a in e.agents}); v = connav_env.VectorEnv(32); " \
           "v.reset(seed=0); v.step(v.action_space.sample())"
    out = {}
    with tempfile.TemporaryDirectory() as cache:
        env = dict(os.environ, NUMBA_CACHE_DIR=cache)
        for label in ("cold", "cached"):
            runs = []
            for _ in range(1 if label == "cold" else repeats):
                t0 = time.perf_counter()
                subprocess.run([sys.executable, "-c", code], env=env, check=True)
                runs.append(time.perf_counter() - t0)
            out[f"{label}_s"] = statistics.median(runs)
    return out


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--out", default="bench/results.json")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--quick", action="store_true", help="fewer steps (smoke run)")
    args = parser.parse_args(argv)
    steps = 50 if args.quick else 400
    results = {
        "machine": {"python": platform.python_version(), "cpus": os.cpu_count(),
                    "platform": platform.platform()},
        "vector_B256_N4_random": bench_vector(256, 4, "random", steps, args.repeats),
        "vector_B16_N4_train": bench_vector(16, 4, "train", steps, args.repeats),
        "parallel_B1_N4": bench_parallel(4, 4 * steps, args.repeats),
        "map_generation_N4": bench_maps(20 if args.quick else 200, 4),
        "lambda2_controller_N4": bench_lambda2_controller(4, 100 if args.quick else 1000, args.repeats),
        "import": bench_import(args.repeats),
    }
    try:
        from bench.rl import bench_rl  # the torch side, when installed
    except ImportError:
        pass
    else:
        results.update(bench_rl(args.repeats, quick=args.quick))
    from bench.bench_deploy import deploy_rows  # the robot runtime, when onnxruntime is installed

    results.update(deploy_rows(quick=args.quick))
    rows = [
        ("VectorEnv B=256 N=4 random, robot-steps/s", results["vector_B256_N4_random"]["robot_steps_per_s"]),
        ("VectorEnv B=16 N=4 train, robot-steps/s", results["vector_B16_N4_train"]["robot_steps_per_s"]),
        ("ParallelEnv N=4, us/step", results["parallel_B1_N4"]["us_per_step"]),
        ("map generation N=4, ms/map", results["map_generation_N4"]["ms_per_map"]),
        ("lambda2 controller N=4, one robot's decision, us", results["lambda2_controller_N4"]["one_robot_us"]),
        ("lambda2 controller N=4, 64x4 robots a call, us/robot-step",
         results["lambda2_controller_N4"]["batched_us_per_robot"]),
        ("first import + compile, s", results["import"]["cold_s"]),
        ("import (cached), s", results["import"]["cached_s"]),
    ]
    rows += [(k, v) for k, v in results.get("rl_rows", [])]
    rows += [(k, v) for k, v in results.get("deploy_rows", [])]
    width = max(len(r[0]) for r in rows)
    print(f"{f'benchmark (median of {args.repeats})':<{width}}  value")
    for name, value in rows:
        print(f"{name:<{width}}  {value:,.2f}")
    os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
    with open(args.out, "w") as f:
        json.dump(results, f, indent=2)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
