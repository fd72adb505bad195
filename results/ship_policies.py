"""Ship the CPO+BC policies of finished runs as package data: ``connav_rl/data/policy_n{N}.pt``.

Usage (from the repository root, after ``make results`` evaluated the runs)::

    python results/ship_policies.py [--seed 0] [--n-robots 3 4 5]

For each team size N it copies ``results/runs/cpo_bc_n{N}_s{seed}/policy.pt`` and writes
``policy_n{N}.json`` beside it: the run's resolved config and env constants (what
`connav_rl.policies` loads it with), the command that trained it, its training length and
its evaluation on the test maps (``results/eval/cpo_bc_n{N}_s{seed}.json``).
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parent.parent
SUMMARY = ("success_rate", "connectivity_rate", "travel_time", "collision_rate", "timeout_rate")


def ship(n: int, seed: int) -> Path:
    """Copy one run's policy into ``connav_rl/data`` with its provenance; returns the .pt path."""
    run = ROOT / "results" / "runs" / f"cpo_bc_n{n}_s{seed}"
    evaluation = ROOT / "results" / "eval" / f"cpo_bc_n{n}_s{seed}.json"
    for needed in (run / "policy.pt", run / "config.yaml", run / "env_config.json", evaluation):
        if not needed.is_file():
            raise SystemExit(f"error: {needed} is missing (train the run, then make results)")
    config = yaml.safe_load((run / "config.yaml").read_text())
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines() if line]
    report = json.loads(evaluation.read_text())
    meta = {
        "algo": config["algo"]["name"], "seed": config["seed"], "n_robots": n,
        "command": (f"python -m connav_rl.train algo=cpo_bc n_robots={n} seed={seed} "
                    f"total_frames={config['total_frames']} logger=csv threads=1 progress=false "
                    f"checkpoint_every=10 hydra.run.dir=results/runs/cpo_bc_n{n}_s{seed}"),
        "frames": rows[-1]["frames"], "updates": rows[-1]["update"],
        "wall_time_s": rows[-1]["wall_time"],
        "test_evaluation": {k: report[k] for k in SUMMARY}
        | {"split": report.get("split"), "map_seed": report.get("map_seed"), "n_maps": report.get("n_maps")},
        "config": config,
        "env_config": json.loads((run / "env_config.json").read_text()),
    }
    target = ROOT / "connav_rl" / "data" / f"policy_n{n}.pt"
    shutil.copyfile(run / "policy.pt", target)
    target.with_suffix(".json").write_text(json.dumps(meta, indent=1) + "\n")
    return target


def main() -> None:
    """Command line: ship the policies of the given team sizes."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--n-robots", type=int, nargs="+", default=[3, 4, 5])
    args = parser.parse_args()
    for n in args.n_robots:
        print(f"shipped {ship(n, args.seed).relative_to(ROOT)}")


if __name__ == "__main__":
    main()
