"""The training columns of the tables in results/tuning/README.md: run metrics at given timesteps.

Usage (repository root): ``python experiments/summarize_tuning.py <run dir or metrics.jsonl> ...
[--at 100000,200000,400000]`` prints, per run and per timestep T, the mean over the last
10 updates at or before T of the training-batch metrics (``train/*`` of `metrics.jsonl`,
stochastic policy): success, connectivity and collision rates, episode cost, and the
Lagrange multiplier when the run has one.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

KEYS = ("success_rate", "connectivity_rate", "collision_rate", "episode_cost", "lagrange_multiplier")


def window_means(rows: list[dict], at: int, window: int = 10) -> dict[str, float] | None:
    """Mean of each ``train/<key>`` over the last ``window`` rows with ``frames <= at``.

    Returns None when the run stopped more than one batch before ``at``.
    """
    sel = [r for r in rows if r["frames"] <= at][-window:]
    if not sel or at - sel[-1]["frames"] > 2 * (rows[0]["frames"] or 1):
        return None
    out = {}
    for key in KEYS:
        values = [r[f"train/{key}"] for r in sel if f"train/{key}" in r]
        if values:
            out[key] = sum(values) / len(values)
    return out


def main() -> None:
    """Command line (see the module docstring)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+")
    parser.add_argument("--at", default="100000,200000,400000")
    args = parser.parse_args()
    for run in args.runs:
        path = Path(run) / "metrics.jsonl" if Path(run).is_dir() else Path(run)
        rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
        print(path.parent)
        for at in (int(a) for a in args.at.split(",")):
            means = window_means(rows, at)
            if means is None:
                continue
            text = "  ".join(f"{k} {v:.2f}" for k, v in means.items() if not math.isnan(v))
            print(f"  {at // 1000}k  {text}")


if __name__ == "__main__":
    main()
