"""Do two groups of training runs (same algo, team size and seeds) learn the same?

Usage (repository root): ``python experiments/compare_runs.py --a results/runs/cpo_bc_n3_s{0,1,2}
--b results/runs_fast_update/cpo_bc_n3_s{0,1,2} [--window 300000 400000] [--bins 100000]
[--evals results/eval results/eval/fast_update] [--out results/diagnostics/<name>.json]``

Per run, the mean of each training-batch metric (``train/*`` of `metrics.jsonl`, the
stochastic policy) over the updates with ``frames`` in the window, the share of all of a run's
updates whose trust region held no feasible point (``infeasible_share``: `CPOCase` 0, the
recovery step, 5, the partial recovery step, or 6, the held policy), the share of them whose
cross-fitted ``s~`` was not positive (``undetected_cost_share``: the two halves of the batch disagreed on
the cost direction), the share whose step saw the constraint violated (``violated_share``:
``train/constraint_violation`` > 0, the c of the step, pooled under ``algo.cost_window``), under
``algo.cost_window`` the share where the pooled c and the batch's own c differ in sign
(``window_flip_share``), and the per-batch phase
seconds (``time_*``, the update's arithmetic on a machine shared with other jobs: compare
the groups only when they ran side by side). Per group, the mean and standard deviation
over runs; per metric, Welch's t statistic of the difference of the group means (|t| well
under 2 with 3 runs a group: no difference the seeds can show). ``--evals`` names, per
group, a folder of `connav_rl.evaluate` JSONs named ``<run name>.json`` (the 100 test
maps), whose success and connectivity rates are compared the same way. ``--bins`` adds the
group means of the training success and J_c per bin of timesteps (the learning curves).
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
from pathlib import Path

TRAIN_KEYS = ("success_rate", "connectivity_rate", "collision_rate", "J_c", "action_speed", "bc_mse",
              "bc_share", "episode_reward")
PHASE_KEYS = ("time_collect", "time_gradients", "time_cpo_step", "time_line_search", "time_critics")
EVAL_KEYS = ("success_rate", "connectivity_rate", "connected_success_rate")


def read_rows(run: Path) -> list[dict]:
    """The rows of ``<run>/metrics.jsonl``."""
    return [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines() if line.strip()]


def window_mean(rows: list[dict], key: str, lo: int, hi: int) -> float:
    """Mean of ``key`` over the rows with ``lo <= frames <= hi`` (NaN when none has it)."""
    values = [r[key] for r in rows if lo <= r["frames"] <= hi and r.get(key) is not None]
    return statistics.fmean(values) if values else math.nan


INFEASIBLE_CASES = (0, 5, 6)
"""`connav_rl.objectives.CPOCase` values of a step taken where no point of the trust region is feasible."""


def infeasible_share(rows: list[dict]) -> float:
    """Share of a run's updates (rows with ``train/cpo_case``) in `INFEASIBLE_CASES` (NaN when none)."""
    cases = [r["train/cpo_case"] for r in rows if r.get("train/cpo_case") is not None]
    return sum(c in INFEASIBLE_CASES for c in cases) / len(cases) if cases else math.nan


def undetected_cost_share(rows: list[dict]) -> float:
    """Share of a run's updates (rows with ``train/s_dual``) whose cross-fitted ``s~ <= 0`` (NaN when none)."""
    values = [r["train/s_dual"] for r in rows if r.get("train/s_dual") is not None]
    return sum(v <= 0 for v in values) / len(values) if values else math.nan


def violated_share(rows: list[dict]) -> float:
    """Share of a run's updates (rows with ``train/constraint_violation``) whose step saw ``c > 0`` (NaN when none)."""
    values = [r["train/constraint_violation"] for r in rows if r.get("train/constraint_violation") is not None]
    return sum(v > 0 for v in values) / len(values) if values else math.nan


def window_flip_share(rows: list[dict]) -> float:
    """Share of a run's updates (rows with ``train/J_c_window``) whose pooled c and own c differ in sign.

    The pooled c is ``train/constraint_violation`` = J_c_window - d, the batch's own
    ``train/J_c - d``; NaN when no row has a pooled J_c.
    """
    flips = [(r["train/constraint_violation"] > 0)
             != (r["train/J_c"] - r["train/J_c_window"] + r["train/constraint_violation"] > 0)
             for r in rows if r.get("train/J_c_window") is not None]
    return sum(flips) / len(flips) if flips else math.nan


def welch_t(a: list[float], b: list[float]) -> float:
    """Welch's t statistic of ``mean(b) - mean(a)`` (NaN with fewer than 2 values a group)."""
    if len(a) < 2 or len(b) < 2:
        return math.nan
    se = math.sqrt(statistics.variance(a) / len(a) + statistics.variance(b) / len(b))
    diff = statistics.fmean(b) - statistics.fmean(a)
    return diff / se if se > 0 else (0.0 if diff == 0 else math.copysign(math.inf, diff))


def group_stats(values: list[float]) -> dict[str, float]:
    """Mean and standard deviation (0 for one value) of a group's per-run values."""
    return {"mean": statistics.fmean(values), "std": statistics.stdev(values) if len(values) > 1 else 0.0}


def compare(values_a: dict[str, list[float]], values_b: dict[str, list[float]]) -> dict[str, dict]:
    """Per metric: each group's per-run values, mean and std, and Welch's t of B - A."""
    out = {}
    for key in values_a:
        a = [v for v in values_a[key] if not math.isnan(v)]
        b = [v for v in values_b[key] if not math.isnan(v)]
        if a and b:
            out[key] = {"a": a, "b": b, "a_stats": group_stats(a), "b_stats": group_stats(b),
                        "welch_t": welch_t(a, b)}
    return out


def main() -> None:
    """Command line (see the module docstring)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--a", nargs="+", required=True, type=Path, help="run directories of group A")
    parser.add_argument("--b", nargs="+", required=True, type=Path, help="run directories of group B")
    parser.add_argument("--window", nargs=2, type=int, default=(300_000, 400_000), metavar=("LO", "HI"))
    parser.add_argument("--bins", type=int, default=100_000)
    parser.add_argument("--evals", nargs=2, type=Path, metavar=("DIR_A", "DIR_B"))
    parser.add_argument("--out", type=Path)
    args = parser.parse_args()
    lo, hi = args.window
    groups = {"a": args.a, "b": args.b}
    rows = {g: [read_rows(run) for run in runs] for g, runs in groups.items()}
    keys = [f"train/{k}" for k in TRAIN_KEYS] + list(PHASE_KEYS)
    per_run = {g: {k: [window_mean(r, k, lo, hi) for r in rows[g]] for k in keys} for g in groups}
    for g in groups:
        per_run[g]["infeasible_share"] = [infeasible_share(r) for r in rows[g]]
        per_run[g]["undetected_cost_share"] = [undetected_cost_share(r) for r in rows[g]]
        per_run[g]["violated_share"] = [violated_share(r) for r in rows[g]]
        per_run[g]["window_flip_share"] = [window_flip_share(r) for r in rows[g]]
    result = {"a": [str(p) for p in args.a], "b": [str(p) for p in args.b], "window": [lo, hi],
              "training": compare(per_run["a"], per_run["b"])}
    if args.evals:
        evals = {}
        for (g, runs), folder in zip(groups.items(), args.evals, strict=True):
            reports = [json.loads((folder / f"{run.name}.json").read_text()) for run in runs]
            evals[g] = {k: [float(rep[k]) for rep in reports] for k in EVAL_KEYS}
        result["test_maps"] = compare(evals["a"], evals["b"])
    top = min(max(r["frames"] for r in run_rows) for g in groups for run_rows in rows[g])
    edges = list(range(0, top + 1, args.bins))
    result["curves"] = {
        g: {k: [statistics.fmean(window_mean(r, k, e + 1, e + args.bins) for r in rows[g])
                for e in edges[:-1]] for k in ("train/success_rate", "train/J_c")}
        for g in groups}
    result["curve_bins"] = [[e + 1, e + args.bins] for e in edges[:-1]]
    for section in ("training", "test_maps"):
        for key, row in result.get(section, {}).items():
            a, b = row["a_stats"], row["b_stats"]
            print(f"{section:9s} {key:28s} A {a['mean']:9.4f} +- {a['std']:7.4f}   "
                  f"B {b['mean']:9.4f} +- {b['std']:7.4f}   t {row['welch_t']:6.2f}")
    if args.out:
        args.out.write_text(json.dumps(result, indent=1) + "\n")
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
