"""Ship the policies of finished runs as package data: ``connav_rl/data/policy_<algo>_n{N}.pt``.

Usage (from the repository root, after ``make results`` evaluated the runs)::

    python experiments/ship_policies.py [--algo cpo trpo_bc cpo_bc] [--seed 0] [--n-robots 3 4 5] \
        [--policy best|final]

For each approach and team size N it reads the run's ``policy_best.pt`` (``--policy best``,
the default: the actor of its best validation, see `connav_rl.train`) or its last actor
``policy.pt`` (``--policy final``) from ``results/runs/<algo>_n{N}_s{seed}/`` (a policy
file, or a bare state dict with the run's ``config.yaml`` and ``env_config.json``) and
writes it as one policy file (`connav_rl.policy_file`): the weights, the env constants and
model sizes it was trained with, ``run`` (approach, seed, the frames and updates of the
weights, the run's resolved config) and ``provenance``: the command that trained it, the
file it came from (``policy``), the run's whole length (``run_frames``, ``run_updates``,
``wall_time_s``), the validation row it was selected by (``selected_by``, ``best`` only) and
its evaluation on the test maps (``test_evaluation``, from
``results/eval/best/<algo>_n{N}_s{seed}.json`` or ``results/eval/<algo>_n{N}_s{seed}.json``).
Paths in it are relative to the repository (`connav_rl.provenance`).
``python -m connav_rl.evaluate checkpoint=shipped:<algo> n_robots=N`` then plays it.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import yaml

from connav_rl.policies import load_actor
from connav_rl.policy_file import save_policy_file
from connav_rl.provenance import portable_tree

ROOT = Path(__file__).resolve().parent.parent
DATA = ROOT / "connav_rl" / "data"
SUMMARY = ("success_rate", "connectivity_rate", "connected_success_rate", "travel_time", "collision_rate",
           "timeout_rate")


def ship(algo: str, n: int, seed: int, policy: str = "best", data_dir: Path = DATA) -> Path:
    """Write one run's policy with its provenance as ``<data_dir>/policy_<algo>_n{N}.pt``; returns the path."""
    run = ROOT / "results" / "runs" / f"{algo}_n{n}_s{seed}"
    weights = run / ("policy_best.pt" if policy == "best" else "policy.pt")
    evaluation = ROOT / "results" / "eval" / ("best" if policy == "best" else "") / f"{algo}_n{n}_s{seed}.json"
    files = [weights, run / "policy.pt", run / "config.yaml", run / "env_config.json", evaluation]
    if policy == "best":
        files.append(run / "validation.jsonl")
    for needed in files:
        if not needed.is_file():
            raise SystemExit(f"error: {needed} is missing (train the run, then make results)")
    config = yaml.safe_load((run / "config.yaml").read_text())
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines() if line]
    report = json.loads(evaluation.read_text())
    if config["algo"]["name"] != algo:
        raise SystemExit(f"error: {run} was trained with algo={config['algo']['name']}, not {algo}")
    trained = load_actor(str(weights), n)  # the env constants the run recorded
    provenance = {
        "command": (f"python -m connav_rl.train algo={algo} n_robots={n} seed={seed} "
                    f"total_frames={config['total_frames']} logger=csv threads=1 progress=false "
                    f"checkpoint_every=10 hydra.run.dir=results/runs/{algo}_n{n}_s{seed}"),
        "policy": weights.name, "run_frames": rows[-1]["frames"], "run_updates": rows[-1]["update"],
        "wall_time_s": rows[-1]["wall_time"],
        "test_evaluation": {k: report[k] for k in SUMMARY}
        | {"split": report.get("split"), "map_seed": report.get("map_seed"), "n_maps": report.get("n_maps")},
    }
    at = rows[-1]
    if policy == "best":
        validation = [json.loads(line) for line in (run / "validation.jsonl").read_text().splitlines() if line]
        at = provenance["selected_by"] = next(r for r in reversed(validation) if r["best"])  # the validation it won
    target = Path(data_dir) / f"policy_{algo}_n{n}.pt"
    save_policy_file(target, trained.actor, trained.env_cfg, trained.model_cfg, provenance=provenance,
                     run={"algo": config["algo"]["name"], "seed": config["seed"], "frames": at["frames"],
                          "updates": at["update"], "config": portable_tree(config, base=ROOT)})
    return target


def main() -> None:
    """Command line: ship the policies of the given team sizes."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--algo", nargs="+", default=["cpo", "trpo_bc", "cpo_bc"],
                        choices=["cpo", "trpo_bc", "cpo_bc"])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--n-robots", type=int, nargs="+", default=[3, 4, 5])
    parser.add_argument("--policy", choices=("best", "final"), default="best",
                        help="policy_best.pt (validation-selected, default) or policy.pt (last actor)")
    args = parser.parse_args()
    for algo in args.algo:
        for n in args.n_robots:
            print(f"shipped {ship(algo, n, args.seed, args.policy).relative_to(ROOT)}")


if __name__ == "__main__":
    main()
