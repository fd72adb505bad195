"""The goal-radius check behind R_g = 1.0 m: reference policies on the *training* maps at R_g 0.8 and 1.0.

Usage (repository root): ``python experiments/diagnostics/goal_radius.py`` writes
``results/diagnostics/goal_radius.json`` and prints one line per (policy, N, R_g): the
shipped expert on every robot and the scripted go-to-goal controller, 3 to 5 robots, one
deterministic episode on each of the 100 training maps (the test maps are not used).
"""

from __future__ import annotations

import json
from pathlib import Path

OUT_DIR = Path(__file__).resolve().parents[2] / "results" / "diagnostics"
"""Where the JSON goes: the data stay under ``results/``, the scripts are under ``experiments/``."""

KEYS = ("success_rate", "connectivity_rate", "collision_rate", "timeout_rate", "travel_time")


def main() -> None:
    """Command line (see the module docstring)."""
    from connav_rl import runlog

    runlog.set_threads(1)
    import torch

    from connav_env.config import EnvConfig
    from connav_env.controllers import go_to_goal
    from connav_env.evaluation import evaluate
    from connav_rl.expert import load_expert

    rows = []
    for n in (3, 4, 5):
        expert = load_expert(None, EnvConfig(n_robots=n))
        for radius in (0.8, 1.0):
            cfg = EnvConfig(n_robots=n, goal_radius=radius)
            policies = {"expert": lambda o, net=expert: net(torch.from_numpy(o)).numpy(),
                        "scripted": lambda o, cfg=cfg: go_to_goal(o, cfg)}
            for name, policy in policies.items():
                with torch.no_grad():
                    res = evaluate(policy, n_robots=n, split="train", goal_radius=radius)
                row = {"policy": name, "n_robots": n, "goal_radius": radius, **{k: res[k] for k in KEYS}}
                rows.append(row)
                print(json.dumps(row))
    target = OUT_DIR / "goal_radius.json"
    target.write_text(json.dumps(rows, indent=1) + "\n")
    print(f"wrote {target}")


if __name__ == "__main__":
    main()
