"""Which test-map connectivity does a training J_c per step give? One point per run.

Usage (repository root): ``python experiments/diagnostics/connectivity_vs_cost.py
[--runs results/runs ...] [--window 300000 400000]`` writes
``results/diagnostics/connectivity_vs_cost.json`` and ``docs/results/connectivity_vs_cost.png``.

For every run directory under ``--runs`` trained with ``algo.cost_units=step`` and with an
evaluation JSON (``results/eval/<runs folder suffix>/<run name>.json``, as `make results`
names them), the mean of ``train/J_c`` (per team step, the stochastic policy) and of the
training connectivity rate over the updates with ``frames`` in the window, against the test
maps' connectivity rate of the run's last policy (deterministic). The threshold ``d`` of
each run is kept, so the figure shows where J_c ~ d puts the test connectivity. Runs with
``algo.cost_terminal=absorbing`` are left out: their J_c holds the collision charges too.
"""

from __future__ import annotations

import argparse
import json
import statistics
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
OUT = ROOT / "results" / "diagnostics" / "connectivity_vs_cost.json"
FIGURE = ROOT / "docs" / "results" / "connectivity_vs_cost.png"
DEFAULT_RUNS = ("results/runs", "results/runs_bc_pretrain", "results/runs_gamma_c099",
                "results/runs_gamma_c095", "results/runs_d001", "results/runs_bc_pretrain_le01")


def eval_path(run: Path) -> Path:
    """``results/runs_<x>/<name>`` -> ``results/eval/<x>/<name>.json`` (``results/runs`` -> ``results/eval``)."""
    suffix = run.parent.name.removeprefix("runs").removeprefix("_")
    return ROOT / "results" / "eval" / suffix / f"{run.name}.json"


def run_point(run: Path, lo: int, hi: int) -> dict | None:
    """The run's window means and test rates, or None (see the module docstring for the skips)."""
    from omegaconf import OmegaConf

    cfg = OmegaConf.to_container(OmegaConf.load(run / "config.yaml"))
    algo = cfg.get("algo") or {}
    ev = eval_path(run)
    if algo.get("cost_units", "episode") != "step" or algo.get("cost_terminal") == "absorbing" \
            or not ev.exists():
        return None
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines() if line.strip()]
    rows = [r for r in rows if lo <= r["frames"] <= hi and "train/J_c" in r]
    if not rows:
        return None
    test = json.loads(ev.read_text())
    return {"run": str(run.relative_to(ROOT)), "algo": algo["name"], "n_robots": cfg["n_robots"],
            "cost_limit": algo.get("cost_limit"), "constrained": algo.get("constrained"),
            "train_J_c": statistics.fmean(r["train/J_c"] for r in rows),
            "train_connectivity": statistics.fmean(r["train/connectivity_rate"] for r in rows),
            "test_connectivity": test["connectivity_rate"], "test_success": test["success_rate"]}


def plot(points: list[dict], path: Path) -> None:
    """Test connectivity against training J_c, one marker per algorithm, d as vertical lines."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 4))
    for algo, marker in (("cpo", "s"), ("cpo_bc", "o"), ("trpo_bc", "^"), ("trpo_lag_bc", "D")):
        mine = [p for p in points if p["algo"] == algo]
        if mine:
            ax.scatter([p["train_J_c"] for p in mine], [p["test_connectivity"] for p in mine],
                       marker=marker, label=algo, alpha=0.8)
    for d in sorted({p["cost_limit"] for p in points if p["constrained"]}):
        ax.axvline(d, color="grey", ls="--", lw=0.8)
    ax.set_xlabel("training J_c per team step (last window)")
    ax.set_ylabel("test connectivity rate (100 maps)")
    ax.set_xlim(left=0)
    ax.set_ylim(0, 1)
    ax.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)


def main() -> None:
    """Command line (see the module docstring)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", nargs="+", default=list(DEFAULT_RUNS))
    parser.add_argument("--window", nargs=2, type=int, default=(300000, 400000))
    args = parser.parse_args()
    points = []
    for folder in args.runs:
        for run in sorted((ROOT / folder).glob("*_n*_s*")):
            point = run_point(run, *args.window)
            if point is not None:
                points.append(point)
                print(json.dumps(point))
    OUT.write_text(json.dumps({"window": list(args.window), "points": points}, indent=1) + "\n")
    plot(points, FIGURE)
    print(f"wrote {OUT.relative_to(ROOT)} and {FIGURE.relative_to(ROOT)}")


if __name__ == "__main__":
    main()
