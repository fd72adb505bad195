"""End-to-end training speed of ``python -m connav_rl.train`` at its default configuration; not a test.

Runs `connav_rl.training.run` for a few batches (validation, logging and the warm start off,
nothing else changed) for each team size and reads the per-batch phase times the trainer writes to
``metrics.jsonl``: ``time_collect`` (the TorchRL collector's rollout), ``time_expert``
(the BC labels), and `CPOUpdate.step`'s ``time_advantages``, ``time_gradients`` (g, b and
the Fisher product's factors), ``time_cpo_step`` (the CG solves and the dual),
``time_line_search`` and ``time_critics`` (both L-BFGS fits). The first batch is a warm-up
(numba and allocator) and is left out. Timesteps are team timesteps, the paper's unit.

Usage::

    python -m bench.bench_train                        # algo=cpo_bc, 3/4/5 robots, 6 batches
    python -m bench.bench_train --robots 4 --batches 4 --override algo.frames_per_batch=8192

Prints a table and writes JSON (default ``bench/results_train.json``): per team size the
median seconds of each phase per batch, timesteps per second (one batch over the median
wall time between consecutive updates; with ``collect_ahead`` the collection runs during
the critic fits, so the phases add up to more than that) and the projected wall time of a
2M-timestep run (validations not included; their cost: docs/DECISIONS.md, "Notes moved
from the code"). The default warm start (``algo.bc_pretrain``) is left out: it is a fixed
cost per run, whatever its budget, not a per-timestep one (its seconds are in each run's
``bc_pretrain.json``: 2.4-8 min for 3-5 robots beside another run).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import tempfile
import time

from bench import write_result

DEFAULT_JSON = os.path.join(os.path.dirname(__file__), "results_train.json")
PHASES = ("time_collect", "time_expert", "time_advantages", "time_gradients", "time_cpo_step",
          "time_line_search", "time_critics")
PAPER_BUDGET = 2_000_000
"""Timesteps of one paper-budget run (section IV-A)."""


def bench_train(n_robots: int, batches: int = 6, algo: str = "cpo_bc",
                overrides: tuple[str, ...] = ()) -> dict:
    """Median per-batch phase times of a short training run.

    Args:
        n_robots: team size N.
        batches: batches to train (at least 3; the first is a warm-up and is not counted).
        algo: ``cpo``, ``trpo_bc`` or ``cpo_bc``.
        overrides: extra Hydra overrides (e.g. ``algo.frames_per_batch=8192``).

    Returns:
        ``phases_s`` (medians), ``batch_s`` (median of the summed phases),
        ``timesteps_per_s``, ``projected_2M_min``, the settings and the load average.
    """
    from hydra import compose, initialize_config_dir

    from connav_rl import schema, training

    schema.register()
    with initialize_config_dir(config_dir=schema.CONF_DIR, version_base="1.3"):
        base = compose("config", overrides=[f"algo={algo}"])
        fpb = base.algo.frames_per_batch
        cfg = compose("config", overrides=[f"algo={algo}", f"n_robots={n_robots}", "logger=none",
                                           "validation.every=0", "progress=false", "algo.bc_pretrain.rounds=0",
                                           f"total_frames={batches * fpb}", *overrides])
    load_before = os.getloadavg()
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        training.run(cfg, tmp)
        wall = time.perf_counter() - t0
        with open(os.path.join(tmp, "metrics.jsonl")) as f:
            rows = [json.loads(line) for line in f if line.strip()]
    # a batch's wall time: the step between consecutive rows (collection overlaps the critic
    # fits with collect_ahead, so the phases do not add up to it)
    per_batch = statistics.median(b["wall_time"] - a["wall_time"] for a, b in zip(rows[1:], rows[2:]))
    rows = rows[1:]
    phases = {k: statistics.median(r[k] for r in rows) for k in PHASES}
    steps = cfg.algo.frames_per_batch
    return {
        "n_robots": n_robots, "algo": algo, "frames_per_batch": steps, "num_envs": cfg.num_envs,
        "threads": cfg.threads, "overrides": list(overrides), "batches_timed": len(rows),
        "phases_s": phases, "batch_s": per_batch, "timesteps_per_s": steps / per_batch,
        "collect_ahead": bool(cfg.collect_ahead),
        "projected_2M_min": PAPER_BUDGET / (steps / per_batch) / 60.0,
        "wall_s": wall, "loadavg_before": load_before, "loadavg_after": os.getloadavg(),
    }


def main(argv: list[str] | None = None) -> dict:
    """Command line: print the table and write the JSON."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--robots", type=int, nargs="+", default=[3, 4, 5])
    parser.add_argument("--batches", type=int, default=6)
    parser.add_argument("--algo", default="cpo_bc", choices=["cpo", "trpo_bc", "cpo_bc"])
    parser.add_argument("--override", action="append", default=[], help="a Hydra override")
    parser.add_argument("--json", default=DEFAULT_JSON)
    args = parser.parse_args(argv)
    runs = [bench_train(n, args.batches, args.algo, tuple(args.override)) for n in args.robots]
    print(f"python -m connav_rl.train algo={args.algo} {' '.join(args.override)}: median seconds per batch")
    head = ["N", "batch", *(p[5:] for p in PHASES), "total", "timesteps/s", "2M run (min)"]
    print(" | ".join(head))
    for r in runs:
        cells = [str(r["n_robots"]), str(r["frames_per_batch"]),
                 *(f"{r['phases_s'][p]:.3f}" for p in PHASES), f"{r['batch_s']:.3f}",
                 f"{r['timesteps_per_s']:.0f}", f"{r['projected_2M_min']:.1f}"]
        print(" | ".join(cells))
    res = {"runs": runs, "machine": {"cpus": os.cpu_count(), "platform": platform.platform()}}
    if args.json:
        write_result(res, args.json, "bench.bench_train", argv)
    return res


if __name__ == "__main__":
    main()
