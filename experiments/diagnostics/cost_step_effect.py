"""Does a CPO cost step lower the cost it predicts? Predicted against measured J_c of one step.

Usage (repository root): ``python experiments/diagnostics/cost_step_effect.py results/runs/cpo_bc_n3_s0
[--batches 6] [--pool K] [--subspace all|trunk|head] [--cost-gae-lambda L] [--tag T]`` writes
``results/diagnostics/effect_[<T>_]<run name>[_pool<K>][_<subspace>][_clam<L>].json`` and prints a
summary. ``--cost-gae-lambda`` computes the cost advantages with GAE(L) instead of the run's
estimator (the run's critics either way).

From one fresh 2048-step batch of the run's final policy (training maps, the run's config,
its critics and advantage estimator) it builds g, b and the Fisher exactly as an update does
(``--pool K``: g and b are the means over K batches, the Fisher and c from the first), then
two candidate steps:

* ``recovery``: CPO's infeasible-recovery step ``-sqrt(2 delta / s) H^-1 b``, the largest cut
  of the linearised cost inside the trust region; predicted change of J_c: ``b.x``;
* ``ascent``: the control, the same step with the opposite sign (predicted: ``-b.x``);
* ``cpo``: the step `CPOUpdate.step` would take (`cpo_step` with the batch's ``c``).

``--subspace``: g, b and the Fisher restricted to a block of layers (`cost_step_snr.subspace_masks`).

For the old policy and each stepped policy it then collects ``--batches`` fresh batches with
the same env seed and reports the measured J_c (discounted cost per episode over all of them)
with its standard error over batches (``sem``; ``change_sem`` for the difference from the old
policy), beside the prediction. The mean KL of each step on the
first batch is also reported (the trust region is ``delta = max_kl``).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

OUT_DIR = Path(__file__).resolve().parents[2] / "results" / "diagnostics"
"""Where the JSON goes: the data stay under ``results/``, the scripts are under ``experiments/``."""


def main() -> None:
    """Command line (see the module docstring)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run")
    parser.add_argument("--batches", type=int, default=6)
    parser.add_argument("--pool", type=int, default=1, help="batches whose g and b are averaged")
    parser.add_argument("--subspace", choices=("all", "trunk", "head"), default="all")
    parser.add_argument("--cost-gae-lambda", type=float, default=None)
    parser.add_argument("--tag", default="", help="prefix of the run name in the output file")
    args = parser.parse_args()
    from trained_run import load_run  # this directory is on sys.path

    run = Path(args.run)
    cfg, env, loss, update, expert = load_run(run, 777)
    if args.cost_gae_lambda is not None:
        loss.cost_gae_lambda = args.cost_gae_lambda  # validated, like any CPOLoss setting
    import torch
    from torchrl.collectors import Collector

    from connav_rl.objectives.cpo import sum_kl
    from connav_rl.objectives.cpo_update import flat_params, set_flat_params
    from connav_rl.objectives.trust_region import cpo_step, flat_grad
    params = loss.actor_params
    old = flat_params(params).clone()
    fpb = cfg.algo.frames_per_batch

    def collect(n: int, seed: int) -> list:
        env.set_seed(seed)
        collector = Collector(env, loss.actor_network, frames_per_batch=fpb, total_frames=fpb * n,
                              auto_register_policy_transforms=False)
        out = [batch.clone() for batch in collector]
        collector.shutdown()
        return out

    def measured_cost(batches: list) -> dict[str, float]:
        per_batch = [loss.cost_stats(b) for b in batches]
        total = sum(s.episode_cost * s.normaliser for s in per_batch)
        episodes = sum(s.normaliser for s in per_batch)
        costs = np.array([s.episode_cost for s in per_batch])
        return {"J_c": total / episodes, "sem": float(costs.std(ddof=1) / np.sqrt(len(costs))),
                "episodes": episodes}

    g = torch.zeros_like(old)
    b = torch.zeros_like(old)
    pooled = collect(args.pool, cfg.seed + 1000)
    for batch in pooled:
        if expert is not None:
            batch.set(("agents", "expert_action"), expert(batch.get(("agents", "observation"))))
        loss.compute_advantages(batch)
        prepared = loss.prepare(batch)
        for rows in update.row_chunks(prepared):
            dist, _ = loss.dist_pair(prepared.td[rows])
            surr = loss.surrogates(dist, prepared, rows)
            g += flat_grad(surr["objective"], params, retain_graph=True) / len(pooled)
            b += flat_grad(surr["cost_surrogate"], params) / len(pooled)
    prepared = loss.prepare(pooled[0])  # the Fisher, c and the KL check use the first batch
    fvp = update.fisher_product(update.fisher_kind(prepared), prepared, update.row_chunks(prepared), None)
    c = prepared.stats.episode_cost - loss.cost_limit
    if args.subspace != "all":
        from cost_step_snr import subspace_masks  # this directory is on sys.path

        m = subspace_masks(loss)[args.subspace]
        g, b, fvp = m * g, m * b, (lambda v, full=fvp: m * full(m * v))
    steps = {}
    for name, c_used in (("recovery", 1e9), ("cpo", c)):  # c = 1e9 forces the recovery case
        x, case, info = cpo_step(g, b, c_used, fvp, update.max_kl, cg_iters=update.cg_iters,
                                 damping=update.damping)
        steps[name] = (x, {"case": int(case), "predicted_cost_change": info["predicted_cost_change"],
                           "predicted_kl": info["predicted_kl"], "s": info["s"], "r": info["r"]})
        if name == "recovery":
            steps["ascent"] = (-x, {"case": int(case), "predicted_cost_change": -info["predicted_cost_change"],
                                    "predicted_kl": info["predicted_kl"], "s": info["s"], "r": info["r"]})

    def kl_of(x: torch.Tensor) -> float:
        with torch.no_grad():
            olds = [loss.dist_pair(prepared.td[rows], grad=False)[1] for rows in update.row_chunks(prepared)]
            set_flat_params(params, old + x)
            kl = sum(float(sum_kl(o, loss.actor_network.get_dist(prepared.td[rows]),
                                   prepared.adv[rows].shape, prepared.action[rows]))
                     for o, rows in zip(olds, update.row_chunks(prepared), strict=True))
            set_flat_params(params, old)
        return kl / prepared.n_samples

    seed = cfg.seed + 2000
    result = {"run": str(run), "batches": args.batches, "pool": args.pool, "subspace": args.subspace,
              "cost_gae_lambda": loss.config.cost_gae_lambda,
              "c": c, "max_kl": update.max_kl,
              "old": measured_cost(collect(args.batches, seed))}
    print(f"old policy: J_c = {result['old']['J_c']:.2f} +- {result['old']['sem']:.2f}", flush=True)
    for name, (x, info) in steps.items():
        info["kl"] = kl_of(x)
        set_flat_params(params, old + x)
        info.update(measured_cost(collect(args.batches, seed)))
        set_flat_params(params, old)
        info["measured_cost_change"] = info["J_c"] - result["old"]["J_c"]
        info["change_sem"] = float(np.hypot(info["sem"], result["old"]["sem"]))
        result[name] = info
        print(f"{name}: predicted change {info['predicted_cost_change']:+.2f}, measured "
              f"{info['measured_cost_change']:+.2f} +- {info['change_sem']:.2f} (J_c {info['J_c']:.2f}), "
              f"KL {info['kl']:.4f}", flush=True)
    suffix = (f"_pool{args.pool}" if args.pool > 1 else "") + \
        (f"_{args.subspace}" if args.subspace != "all" else "") + \
        (f"_clam{args.cost_gae_lambda:g}" if args.cost_gae_lambda is not None else "")
    tag = f"{args.tag}_" if args.tag else ""
    target = OUT_DIR / f"effect_{tag}{run.name}{suffix}.json"
    target.write_text(json.dumps(result, indent=1) + "\n")
    print(f"wrote {target}")


if __name__ == "__main__":
    main()
