"""How the CPO step's CG iteration count shapes H^-1 g and H^-1 b on a trained run's batches.

Usage (repository root): ``python experiments/diagnostics/cg_iterations.py <run> [--batches 3]
[--iters 5 10 20 40 200]`` writes ``results/diagnostics/cg_iterations_<run name>.json``.

The run's final policy and critics collect ``--batches`` fresh batches on the training maps
(the policy is not updated in between, so they are independent draws). For each batch
``k``: the reward-objective and cost-surrogate gradients ``g_k``, ``b_k`` (whole batch) and the
damped Fisher on every ``fvp_subsample``-th timestep, as in training (the sample-space solve
of `connav_rl.objectives.fisher.LayerwiseGaussianFisher`). Per CG iteration count:

* ``rounding``: relative change of ``x = H^-1 b_k`` when ``b_k`` is multiplied entrywise by
  ``1 + 1e-7 e`` (``e`` standard normal: float32 rounding of the input);
* ``to_converged``: relative distance of ``x`` from the last (largest) count's solution;
* ``s_self = b_k.H_k^-1.b_k`` and ``q_self``, and the cross-batch ``s_cross = b_j.H_k^-1.b_k``
  (j != k, each with batch k's H) and its share ``s_cross / s_self``: what the dual sees
  against what two independent batches share (`cost_step_snr.py`'s definitions);
* ``efficiency = s_cross / sqrt(s_self)``: the cost decrease that the recovery step
  ``-sqrt(2 delta / s_self) H^-1 b_k`` buys on an independent batch, per ``sqrt(2 delta)``
  (the share of the trust region that goes into lowering the true cost).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

OUT_DIR = Path(__file__).resolve().parents[2] / "results" / "diagnostics"


def main() -> None:
    """Command line (see the module docstring)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run")
    parser.add_argument("--batches", type=int, default=3)
    parser.add_argument("--iters", type=int, nargs="+", default=[5, 10, 20, 40, 200])
    args = parser.parse_args()
    from trained_run import batch_gradients, fresh_batches, load_run  # this directory is on sys.path

    run = Path(args.run)
    cfg, env, loss, update, expert = load_run(run, 65432)
    import torch


    gen = torch.Generator().manual_seed(0)
    per_batch = []
    for batch in fresh_batches(cfg, env, loss, args.batches):
        if expert is not None:
            batch.set(("agents", "expert_action"), expert(batch.get(("agents", "observation"))))
        prepared = loss.prepare(batch)
        g, b = batch_gradients(loss, update, prepared)
        chunks = update.row_chunks(prepared, stride=update.config.fvp_subsample)
        fvp = update.fisher_product(update.fisher_kind(prepared), prepared, chunks, None)
        noisy = b * (1 + 1e-7 * torch.randn(b.shape, generator=gen))
        sols = {}
        for iters in args.iters:
            x = fvp.solve(torch.stack([g, b, noisy]), iters, damping=update.config.damping)
            sols[iters] = x
        per_batch.append((g, b, sols))
        print(f"batch {len(per_batch)}: J_c {prepared.stats.episode_cost:.4f}", flush=True)
    env.close()
    last = args.iters[-1]
    rows = []
    for iters in args.iters:
        row = {"iters": iters, "rounding": [], "to_converged": [], "s_self": [], "q_self": [], "s_cross": []}
        for k, (g, b, sols) in enumerate(per_batch):
            xg, xb, xn = sols[iters]
            row["rounding"].append(float((xn - xb).norm() / xb.norm()))
            row["to_converged"].append(float((xb - sols[last][1]).norm() / sols[last][1].norm()))
            row["s_self"].append(float(b @ xb))
            row["q_self"].append(float(g @ xg))
            row["s_cross"] += [float(per_batch[j][1] @ xb) for j in range(len(per_batch)) if j != k]
        summary = {key: float(np.median(v)) for key, v in row.items() if key != "iters"}
        summary["s_share"] = summary["s_cross"] / summary["s_self"]
        summary["efficiency"] = summary["s_cross"] / summary["s_self"] ** 0.5
        rows.append({"iters": iters, "median": summary, **{k: v for k, v in row.items() if k != "iters"}})
        print(json.dumps({"iters": iters, **{k: round(v, 6) for k, v in summary.items()}}), flush=True)
    OUT_DIR.mkdir(parents=True, exist_ok=True)
    out = OUT_DIR / f"cg_iterations_{run.name}.json"
    out.write_text(json.dumps({"run": str(run), "batches": args.batches, "rows": rows,
                               "command": "python experiments/diagnostics/cg_iterations.py "
                               f"{args.run} --batches {args.batches} --iters "
                               + " ".join(map(str, args.iters))}, indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
