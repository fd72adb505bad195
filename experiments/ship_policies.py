"""Ship the policies of finished runs as package data: ``connav_rl/data/policy_<algo>_n{N}.pt``.

Usage (from the repository root, after ``make results`` evaluated the runs)::

    python experiments/ship_policies.py [--algo cpo trpo_bc cpo_bc] [--seed 0] [--n-robots 3 4 5] \
        [--policy final|best] [--runs-dir RUNS] [--eval-dir EVALS]

For each approach and team size N it reads the run's last actor ``policy.pt`` (``--policy
final``, the default: the policy that Table III evaluates) or its ``policy_best.pt``
(``--policy best``: the actor of its best validation, see `connav_rl.train`; from the
connected warm start that is often an early actor, close to the warm start) from
``<runs-dir>/<algo>_n{N}_s{seed}/`` (default: Table III's sweep,
``results/runs_lambda2_warm_d002_le01_2m/``; a policy file, or a bare state dict with the
run's ``config.yaml`` and ``env_config.json``) and
writes it as one policy file (`connav_rl.policy_file`): the weights, the env constants and
model sizes it was trained with, ``run`` (approach, seed, the frames and updates of the
weights, the run's resolved config) and ``provenance``: the command that trained it, the
file it came from (``policy``), the run's whole length (``run_frames``, ``run_updates``,
``wall_time_s``), the validation row it was selected by (``selected_by``, ``best`` only) and
its evaluation on the test maps (``test_evaluation``, from
``<eval-dir>/best/<algo>_n{N}_s{seed}.json`` or ``<eval-dir>/<algo>_n{N}_s{seed}.json``, default
``results/eval/lambda2_warm_d002_le01_2m/``).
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
RUNS_DIR = "results/runs_lambda2_warm_d002_le01_2m"
"""Table III's runs (the Makefile's ``RUNS_DIR``), relative to the repository."""
EVAL_DIR = "results/eval/lambda2_warm_d002_le01_2m"
"""Their evaluations (the Makefile's ``EVAL_DIR``)."""
SUMMARY = ("success_rate", "connectivity_rate", "connected_success_rate", "travel_time", "collision_rate",
           "timeout_rate")


RUN_ONLY = {"resume", "progress", "threads", "logger", "checkpoint_every", "collect_ahead", "algo.name",
            "n_robots", "seed", "total_frames"}
"""Options that do not change what a run learns, or that the command names anyway."""


def _flat(tree: dict, prefix: str = "") -> dict:
    """A nested config as ``{"algo.bc_pretrain.rounds": 4, ...}``."""
    out = {}
    for key, value in tree.items():
        if isinstance(value, dict):
            out.update(_flat(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


def _override(value) -> str:
    """A config value in Hydra's command-line syntax."""
    if isinstance(value, bool):
        return str(value).lower()
    if value is None:
        return "null"
    if isinstance(value, (list, tuple)):
        return "[" + ",".join(_override(v) for v in value) + "]"
    return str(value)


def train_command(config: dict, runs_dir: str) -> str:
    """The command that trains the run of ``config`` (its resolved config) under today's defaults.

    Every option whose recorded value (`connav_rl.resume.recorded_config`: an option added
    after the run at the value the run had) differs from today's default for the run's
    ``algo`` is given on the command line, so a run trained under older defaults keeps them.
    """
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    from connav_rl import schema
    from connav_rl.resume import recorded_config

    algo, n, seed = config["algo"]["name"], config["n_robots"], config["seed"]
    schema.register()
    with initialize_config_dir(config_dir=schema.CONF_DIR, version_base="1.3"):
        today = _flat(OmegaConf.to_container(compose("config", overrides=[f"algo={algo}"]), resolve=True))
    ran = _flat(recorded_config(config))  # an option added since: the value the run had
    learned = {k: v for k, v in ran.items() if not any(k == r or k.startswith(r + ".") for r in RUN_ONLY)}
    differ = [f"{'' if k in today else '+'}{k}={_override(v)}"  # + adds an option today's config lacks
              for k, v in learned.items() if k not in today or today[k] != v]
    return " ".join([f"python -m connav_rl.train algo={algo} n_robots={n} seed={seed} "
                     f"total_frames={config['total_frames']}", *differ,
                     f"logger=csv threads=1 progress=false checkpoint_every=10 "
                     f"hydra.run.dir={runs_dir}/{algo}_n{n}_s{seed}"])


def ship(algo: str, n: int, seed: int, policy: str = "final", data_dir: Path = DATA,
         runs_dir: str = RUNS_DIR, eval_dir: str = EVAL_DIR) -> Path:
    """Write one run's policy with its provenance as ``<data_dir>/policy_<algo>_n{N}.pt``; returns the path.

    ``runs_dir`` and ``eval_dir`` are relative to the repository root.
    """
    run = ROOT / runs_dir / f"{algo}_n{n}_s{seed}"
    weights = run / ("policy_best.pt" if policy == "best" else "policy.pt")
    evaluation = ROOT / eval_dir / ("best" if policy == "best" else "") / f"{algo}_n{n}_s{seed}.json"
    files = [weights, run / "policy.pt", run / "config.yaml", run / "env_config.json", evaluation]
    if policy == "best":
        files.append(run / "validation.jsonl")
    for needed in files:
        if not needed.is_file():
            raise SystemExit(f"error: {needed} is missing (train the run, then make results)")
    config = yaml.safe_load((run / "config.yaml").read_text())
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines() if line]
    report = json.loads(evaluation.read_text())
    evaluated = {str(weights.relative_to(ROOT))} | ({str(run.relative_to(ROOT))} if policy == "final" else set())
    if report.get("checkpoint") not in evaluated:  # the run's own evaluation, not a namesake's
        raise SystemExit(f"error: {evaluation} evaluated {report.get('checkpoint')}, not {weights.relative_to(ROOT)} "
                         f"(give the evaluations of these runs with --eval-dir)")
    if config["algo"]["name"] != algo:
        raise SystemExit(f"error: {run} was trained with algo={config['algo']['name']}, not {algo}")
    trained = load_actor(str(weights), n)  # the env constants the run recorded
    provenance = {
        "command": train_command(config, runs_dir),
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
    parser.add_argument("--policy", choices=("final", "best"), default="final",
                        help="policy.pt (the last actor, default) or policy_best.pt (validation-selected)")
    parser.add_argument("--runs-dir", default=RUNS_DIR, help="the runs' folder, relative to the repository")
    parser.add_argument("--eval-dir", default=EVAL_DIR, help="their evaluations' folder, likewise")
    args = parser.parse_args()
    for algo in args.algo:
        for n in args.n_robots:
            path = ship(algo, n, args.seed, args.policy, runs_dir=args.runs_dir, eval_dir=args.eval_dir)
            print(f"shipped {path.relative_to(ROOT)}")


if __name__ == "__main__":
    main()
