"""How much of the step does the Fisher sub-sample change? CG directions for ``fvp_subsample`` k.

Usage (repository root): ``python experiments/diagnostics/fvp_subsample.py results/runs/cpo_bc_n3_s0
[--batches 3] [--ks 1 5 10 20]`` writes ``results/diagnostics/fvp_subsample_<run name>.json`` and
prints one line per batch and k.

For fresh 2048-step batches of the run's final policy (training maps, the run's config,
critics and advantages) it builds g and b exactly as an update does, then, for each k, the
Fisher-vector product on every k-th team timestep (`CPOUpdate.fisher_product`) and the two
damped CG solutions ``H_k^-1 g`` and ``H_k^-1 b`` (the run's ``cg_iters`` and ``damping``).
Reported per k: the cosine of each solution with the full-batch one (k = 1), the ratio of
their norms, and the FLOPs of building and applying the product (one CG solve of the two
right-hand sides), counted by torch's FLOP counter.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

OUT_DIR = Path(__file__).resolve().parents[2] / "results" / "diagnostics"
"""Where the JSON goes: the data stay under ``results/``, the scripts are under ``experiments/``."""


def main() -> None:
    """Command line (see the module docstring)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run")
    parser.add_argument("--batches", type=int, default=3)
    parser.add_argument("--ks", type=int, nargs="+", default=[1, 5, 10, 20])
    args = parser.parse_args()
    if args.ks[0] != 1:
        parser.error("--ks must start with 1 (the full-batch reference)")
    from trained_run import load_run  # this directory is on sys.path

    run = Path(args.run)
    cfg, env, loss, update, expert = load_run(run, 31337)
    import torch
    from torch.utils.flop_counter import FlopCounterMode
    from torchrl.collectors import Collector

    from connav_rl.objectives.trust_region import conjugate_gradient, flat_grad

    fpb = cfg.algo.frames_per_batch
    collector = Collector(env, loss.actor_network, frames_per_batch=fpb, total_frames=fpb * args.batches,
                          auto_register_policy_transforms=False)
    params = loss.actor_params
    rows = []
    for i, batch in enumerate(collector):
        if expert is not None:
            batch.set(("agents", "expert_action"), expert(batch.get(("agents", "observation"))))
        loss.compute_advantages(batch)
        prepared = loss.prepare(batch)
        g = b = 0.0
        for chunk in update.row_chunks(prepared):
            dist, _ = loss.dist_pair(prepared.td[chunk])
            surr = loss.surrogates(dist, prepared, chunk)
            g = g + flat_grad(surr["objective"], params, retain_graph=True)
            b = b + flat_grad(surr["cost_surrogate"], params)
        rhs = torch.stack([g, b])
        kind = update.fisher_kind(prepared)
        solutions = {}
        for k in args.ks:
            with FlopCounterMode(display=False) as counter:
                fvp = update.fisher_product(kind, prepared, update.row_chunks(prepared, stride=k), None)
                x = conjugate_gradient(lambda v, f=fvp: f(v) + update.damping * v, rhs, iters=update.cg_iters)
            solutions[k] = x
            ref = solutions[1]
            row = {"batch": i, "k": k, "fisher": update.last_fisher, "gflop": counter.get_total_flops() / 1e9}
            for j, name in enumerate(("g", "b")):
                row[f"cos_{name}"] = float(torch.nn.functional.cosine_similarity(x[j], ref[j], dim=0))
                row[f"norm_ratio_{name}"] = float(x[j].norm() / ref[j].norm())
            rows.append(row)
            print(json.dumps(row), flush=True)
    collector.shutdown()
    target = OUT_DIR / f"fvp_subsample_{run.name}.json"
    target.write_text(json.dumps({"run": str(run), "batches": args.batches, "cg_iters": update.cg_iters,
                                  "damping": update.damping, "rows": rows}, indent=1) + "\n")
    print(f"wrote {target}")


if __name__ == "__main__":
    main()
