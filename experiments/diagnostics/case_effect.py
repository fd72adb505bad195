"""Does a CPO update of each case change the next batch's J_c? Read from the training logs alone.

Usage (repository root): ``python experiments/diagnostics/case_effect.py
results/runs_lambda2_warm_d002_le01_2m/cpo_bc_n5_s1 [more runs] [--burn-in 0.2] [--tag T]``
writes ``results/diagnostics/case_effect[_<T>].json`` and prints one row per run and the
effects pooled over the runs (inverse-variance weighted). No
checkpoint is needed: it reads each run's ``metrics.jsonl``.

Update ``k`` is taken on batch ``k``, whose ``train/J_c`` also decides its case (``c = J_c -
d``); batch ``k + 1`` is the first one collected with the new policy. The plain mean of
``J_c[k + 1] - J_c[k]`` per case is no measure of the step: a batch that reads high is
mostly high by chance (a batch holds a few dozen episodes), so it is both sent to a recovery
case and followed by a lower batch (regression to the mean). The effect is therefore the
least-squares fit

    J_c[k + 1] - J_c[k] = a + slope * J_c[k] + sum_case effect[case] * [case_k == case]

with the pure reward step (case 3, ``ENTIRE_TRUST_REGION_FEASIBLE``) as the baseline, over
the updates after the first ``--burn-in`` share of the run. ``effect[0]`` is then what an
infeasible-recovery step (the whole trust region spent on ``-H^-1 b``) changes in the next
J_c against a TRPO step taken at the same J_c. ``-slope`` is the share of a batch's
deviation from the run's level that is gone by the next batch: the share of one batch's J_c
that is noise, if the level moves slowly. The fit is exact when the level and the noise are
jointly Gaussian (the conditional mean of the next J_c is then linear in this one).

Beside the fit, per case: the updates' share and the mean of the step's predicted J_c change
from the batch's own b (``train/predicted_cost_change``) and cross-fitted between the two
halves of the batch (``train/predicted_cost_change_dual``).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
OUT_DIR = ROOT / "results" / "diagnostics"
BASELINE = 3
"""``CPOCase.ENTIRE_TRUST_REGION_FEASIBLE``: the TRPO step on the reward alone."""


def case_effects(j_c: np.ndarray, cases: np.ndarray, baseline: int = BASELINE) -> dict:
    """Least-squares fit of the next batch's J_c change on this batch's J_c and case.

    Args:
        j_c: ``[U]`` the batches' J_c, in update order.
        cases: ``[U]`` the case each update took (integers).
        baseline: the case the effects are measured against.

    Returns:
        ``{"slope", "slope_se", "intercept", "effects": {case: {"effect", "se", "n"}}, "n"}``
        over the ``U - 1`` pairs ``(k, k + 1)``; the baseline's effect is 0 by definition.
    """
    j_c, cases = np.asarray(j_c, dtype=np.float64), np.asarray(cases).astype(int)
    if j_c.shape != cases.shape or j_c.ndim != 1:
        raise ValueError(f"j_c and cases must be 1-d of one length, got {j_c.shape} and {cases.shape}")
    y, x, c = j_c[1:] - j_c[:-1], j_c[:-1], cases[:-1]
    others = [k for k in sorted(set(c.tolist())) if k != baseline]
    if baseline not in set(c.tolist()):
        raise ValueError(f"no update took the baseline case {baseline}")
    design = np.column_stack([np.ones_like(x), x] + [(c == k).astype(np.float64) for k in others])
    if len(y) <= design.shape[1]:
        raise ValueError(f"{len(y)} pairs are too few for {design.shape[1]} coefficients")
    beta, *_ = np.linalg.lstsq(design, y, rcond=None)
    resid = y - design @ beta
    sigma2 = resid @ resid / (len(y) - design.shape[1])
    se = np.sqrt(np.diag(np.linalg.pinv(design.T @ design)) * sigma2)
    effects = {baseline: {"effect": 0.0, "se": 0.0, "n": int((c == baseline).sum())}}
    for i, k in enumerate(others):
        effects[k] = {"effect": float(beta[2 + i]), "se": float(se[2 + i]), "n": int((c == k).sum())}
    return {"intercept": float(beta[0]), "slope": float(beta[1]), "slope_se": float(se[1]),
            "effects": dict(sorted(effects.items())), "n": len(y)}


def pooled_effects(fits: list[dict]) -> dict:
    """Inverse-variance weighted mean of each case's effect over several runs' fits.

    Args:
        fits: `case_effects` results (their ``effects``; the baseline, with se 0, is skipped).

    Returns:
        ``{case: {"effect", "se", "runs"}}`` for each non-baseline case of any fit.
    """
    cells: dict[int, list[tuple[float, float]]] = {}
    for fit in fits:
        for k, e in fit["effects"].items():
            if e["se"] > 0.0:
                cells.setdefault(int(k), []).append((e["effect"], e["se"]))
    out = {}
    for k, pairs in sorted(cells.items()):
        w = np.array([1.0 / se**2 for _, se in pairs])
        x = np.array([eff for eff, _ in pairs])
        out[k] = {"effect": float((w * x).sum() / w.sum()), "se": float(1.0 / np.sqrt(w.sum())), "runs": len(pairs)}
    return out


def run_summary(run: Path, burn_in: float) -> dict:
    """The fit and the per-case predictions of one run's ``metrics.jsonl`` (see the module docstring)."""
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines() if line.strip()]
    rows = [r for r in rows if r.get("train/cpo_case") is not None and r.get("train/J_c") is not None]
    rows = rows[int(len(rows) * burn_in):]
    if not rows:
        raise SystemExit(f"error: {run}/metrics.jsonl has no updates with train/cpo_case and train/J_c")
    cases = np.array([int(r["train/cpo_case"]) for r in rows])
    fit = case_effects(np.array([r["train/J_c"] for r in rows]), cases)
    for k, entry in fit["effects"].items():
        picked = [r for r, ck in zip(rows[:-1], cases[:-1], strict=True) if ck == k]
        entry["share"] = len(picked) / (len(rows) - 1)
        for key in ("predicted_cost_change", "predicted_cost_change_dual"):
            values = [r[f"train/{key}"] for r in picked if r.get(f"train/{key}") is not None]
            entry[key] = float(np.mean(values)) if values else None
    try:
        run_name = str(run.resolve().relative_to(ROOT))
    except ValueError:
        run_name = str(run)
    return {"run": run_name, "updates": len(rows), "burn_in": burn_in,
            "mean_J_c": float(np.mean([r["train/J_c"] for r in rows])), **fit}


def main() -> None:
    """Command line (see the module docstring)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+")
    parser.add_argument("--burn-in", type=float, default=0.2, help="share of the first updates left out")
    parser.add_argument("--tag", default="", help="suffix of the output file's name")
    args = parser.parse_args()
    if not 0.0 <= args.burn_in < 1.0:
        parser.error(f"--burn-in must be in [0, 1), got {args.burn_in}")
    out = [run_summary(Path(r), args.burn_in) for r in args.runs]
    for s in out:
        cells = " ".join(f"case{k}: {e['share']:.0%} {e['effect']:+.4f}+-{e['se']:.4f}"
                         for k, e in s["effects"].items())
        print(f"{Path(s['run']).name}: J_c {s['mean_J_c']:.4f}, slope {s['slope']:+.2f}+-{s['slope_se']:.2f}, {cells}")
    pooled = pooled_effects(out)
    print("pooled over the runs: " + " ".join(f"case{k}: {e['effect']:+.4f}+-{e['se']:.4f}" for k, e in pooled.items()))
    target = OUT_DIR / f"case_effect{'_' + args.tag if args.tag else ''}.json"
    target.write_text(json.dumps({"runs": out, "pooled": pooled}, indent=1) + "\n")
    print(f"wrote {target}")


if __name__ == "__main__":
    main()
