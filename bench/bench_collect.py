"""Where the TorchRL collector's time goes in one training batch; not a test.

Builds the env and actor of ``python -m connav_rl.train`` at its defaults
(`connav_rl.training.build`) and times, per batch of ``algo.frames_per_batch`` team
timesteps, with one torch thread:

- ``collector_s``: the batch from `torchrl.collectors.Collector`, as training gathers it;
- ``sim_s``: the same number of `connav_env.VectorEnv` steps (numpy actions, auto-reset);
- ``env_s``: the same steps through the TorchRL wrapper `connav_rl.envs.ConnavEnv`
  (``step_and_maybe_reset`` with a fixed action; the simulator included);
- ``policy_s``: the same number of calls of the stochastic actor on a batch of
  observations (no gradient), ``policy_call_ms`` one of them;
- ``wrapper_s`` = ``env_s - sim_s`` and ``collector_rest_s`` = ``collector_s - env_s -
  policy_s``: what the TorchRL layers around the simulator and the policy cost.

Each figure is the median over ``--repeats`` batches after a warm-up one.

Usage::

    python -m bench.bench_collect                 # 4 robots, 5 repeats
    python -m bench.bench_collect --robots 3 4 5 --repeats 3

Prints a table and writes JSON (default ``bench/results_collect.json``).
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time

from bench import write_result

DEFAULT_JSON = os.path.join(os.path.dirname(__file__), "results_collect.json")


def _median_time(fn, repeats: int) -> float:
    """Median wall seconds of ``fn()`` over `repeats` calls after one warm-up call."""
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def bench_collect(n_robots: int, repeats: int = 5) -> dict:
    """Median seconds per training batch of the collector and of its parts.

    Args:
        n_robots: team size N.
        repeats: batches timed per part (after one warm-up).

    Returns:
        The settings, ``collector_s``, ``sim_s``, ``env_s``, ``policy_s``,
        ``policy_call_ms``, ``wrapper_s``, ``collector_rest_s`` and the load average.
    """
    import numpy as np
    import torch
    from hydra import compose, initialize_config_dir
    from tensordict.nn import InteractionType, set_interaction_type
    from torchrl.collectors import Collector

    from connav_rl import runlog, schema, training

    runlog.set_threads(1)
    schema.register()
    with initialize_config_dir(config_dir=schema.CONF_DIR, version_base="1.3"):
        cfg = compose("config", overrides=["algo=cpo_bc", f"n_robots={n_robots}"])
    env, loss, _, _ = training.build(cfg)
    actor = loss.actor_network
    n_batch, b = cfg.algo.frames_per_batch, cfg.num_envs
    steps = n_batch // b  # vectorised steps per batch
    load_before = os.getloadavg()

    collector = Collector(env, actor, frames_per_batch=n_batch, total_frames=-1,
                          auto_register_policy_transforms=False)
    batches = iter(collector)
    collector_s = _median_time(lambda: next(batches), repeats)
    collector.shutdown()

    venv = env.venv
    rng = np.random.default_rng(0)
    actions = rng.uniform(-0.5, 0.5, size=(steps, b, n_robots, 2)).astype(np.float32)
    venv.reset(seed=0)

    def sim_batch() -> None:
        for a in actions:
            venv.step(a)

    sim_s = _median_time(sim_batch, repeats)

    td = env.reset()
    td.set(("agents", "action"), torch.from_numpy(actions[0]))

    def env_batch() -> None:
        nonlocal td
        for _ in range(steps):
            _, td = env.step_and_maybe_reset(td)
            td.set(("agents", "action"), torch.from_numpy(actions[0]))

    env_s = _median_time(env_batch, repeats)

    obs_td = env.reset().select(("agents", "observation"))

    def policy_batch() -> None:
        with torch.no_grad(), set_interaction_type(InteractionType.RANDOM):
            for _ in range(steps):
                actor(obs_td.clone(False))

    policy_s = _median_time(policy_batch, repeats)
    return {
        "n_robots": n_robots, "frames_per_batch": n_batch, "num_envs": b, "threads": 1,
        "repeats": repeats, "collector_s": collector_s, "sim_s": sim_s, "env_s": env_s,
        "policy_s": policy_s, "policy_call_ms": 1e3 * policy_s / steps,
        "wrapper_s": env_s - sim_s, "collector_rest_s": collector_s - env_s - policy_s,
        "loadavg_before": load_before, "loadavg_after": os.getloadavg(),
    }


def main(argv: list[str] | None = None) -> dict:
    """Run the benchmark for each team size, print the table and write the JSON."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--robots", type=int, nargs="+", default=[4])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--json", default=DEFAULT_JSON)
    args = parser.parse_args(argv)
    if args.repeats < 1:
        parser.error(f"--repeats must be >= 1, got {args.repeats}")
    rows = [bench_collect(n, args.repeats) for n in args.robots]
    print(f"{'N':>2} {'collector':>9} {'sim':>6} {'wrapper':>7} {'policy':>6} {'rest':>6}"
          f" {'ms/call':>7}   (s per batch, median of {args.repeats})")
    for r in rows:
        print(f"{r['n_robots']:>2} {r['collector_s']:9.3f} {r['sim_s']:6.3f} {r['wrapper_s']:7.3f}"
              f" {r['policy_s']:6.3f} {r['collector_rest_s']:6.3f} {r['policy_call_ms']:7.2f}")
    res = {"machine": platform.machine(), "processor": platform.processor(),
           "cpu_count": os.cpu_count(), "date": time.strftime("%Y-%m-%d"), "rows": rows}
    write_result(res, args.json, "bench.bench_collect", argv)
    return res


if __name__ == "__main__":
    main()
