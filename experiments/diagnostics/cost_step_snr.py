"""How much of the CPO step's inputs is signal: g and b of independent batches of one fixed policy.

Usage (repository root): ``python experiments/diagnostics/cost_step_snr.py results/runs/cpo_bc_n3_s0
[--batches 4] [--advantage td0] [--num-envs 64]`` writes
``results/diagnostics/snr_[<tag>_]<run name>[_envs<K>].json`` (``--tag``) and prints one row per advantage
estimator, Fisher damping and parameter subspace.

The run's final policy and critics collect ``--batches`` fresh 2048-step batches on the
training maps; the policy is *not* updated in between, so the batches are independent draws
of the same estimators. Each batch gets its advantages from several estimators (GAE 0.95, GAE
0.5, one-step TD, GAE 1.0; or only ``--advantage``), all with the run's critics. With ``H`` the
Fisher of the first batch plus a damping (the run's 0.1, then 1 and 10) and ``g_k``, ``b_k``
the reward-objective and cost-surrogate gradients of batch ``k``:

* ``s_self = mean_k b_k.H^-1.b_k`` is what CPO sees (signal plus the noise of one batch);
  ``s_cross = mean_{j != k} b_j.H^-1.b_k`` estimates the signal alone (the noise of two
  independent batches is uncorrelated). ``s_signal_share = s_cross / s_self`` is about the
  H-metric cosine of two batches' cost steps ``H^-1 b`` (exactly so when the batches' s are
  equal). The same for ``q`` (from g) and ``r = g.H^-1.b`` (``r_self`` pairs g and b of one batch).
* ``recovery_threshold = c^2 / (2 delta)``: CPO takes its infeasible-recovery step when
  ``s`` is below it; ``c = J_c - d``, the mean over the batches.
* ``subspace``: ``all`` parameters, or g, b and H restricted to the ``trunk`` (the FC layers
  after the lidar encoder, about 42k parameters) or the ``head`` (the last FC layer and the
  log-std, 132), each with the run's damping.

"Signal" here means what the batches share: the bias of the critics is in it.
"""

from __future__ import annotations

import argparse
import itertools
import json
from pathlib import Path

import numpy as np

OUT_DIR = Path(__file__).resolve().parents[2] / "results" / "diagnostics"
"""Where the JSON goes: the data stay under ``results/``, the scripts are under ``experiments/``."""


def main() -> None:
    """Command line (see the module docstring)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run")
    parser.add_argument("--batches", type=int, default=4)
    parser.add_argument("--advantage", choices=("gae", "td0"), default=None,
                        help="only this estimator (default: the four of the docstring)")
    parser.add_argument("--gae-lambda", type=float, default=None, help="with --advantage gae")
    parser.add_argument("--num-envs", type=int, default=None,
                        help="parallel maps per batch (default: the run's); the batch keeps its size")
    parser.add_argument("--stride", type=int, default=1,
                        help="use every k-th batch only (the k-th, 2k-th, ...), so that they share no episode")
    parser.add_argument("--tag", default="", help="prefix of the run name in the output file")
    args = parser.parse_args()
    from trained_run import batch_gradients, load_run  # this directory is on sys.path

    run = Path(args.run)
    cfg, env, loss, update, expert = load_run(run, 54321, num_envs=args.num_envs)
    from torchrl.collectors import Collector

    collector = Collector(env, loss.actor_network, frames_per_batch=cfg.algo.frames_per_batch,
                          total_frames=cfg.algo.frames_per_batch * args.batches * args.stride,
                          auto_register_policy_transforms=False)
    variants = [("gae", 0.95), ("gae", 0.5), ("td0", 0.0), ("gae", 1.0)]
    if args.advantage is not None:
        variants = [(args.advantage, args.gae_lambda if args.gae_lambda is not None else loss.gae_lambda)]
    grads = {v: ([], []) for v in variants}  # variant -> (g_k list, b_k list)
    cs, fvp0 = [], None
    for index, batch in enumerate(collector):
        if index % args.stride != args.stride - 1:  # with a stride, the fresh-reset batch is skipped too
            continue
        if expert is not None:
            batch.set(("agents", "expert_action"), expert(batch.get(("agents", "observation"))))
        for mode, lam in variants:
            loss.advantage, loss.gae_lambda = mode, lam
            loss.compute_advantages(batch)
            prepared = loss.prepare(batch)
            g, b = batch_gradients(loss, update, prepared)
            grads[(mode, lam)][0].append(g)
            grads[(mode, lam)][1].append(b)
        cs.append(prepared.stats.episode_cost - loss.cost_limit)
        if fvp0 is None:
            kind = update.fisher_kind(prepared)
            fvp0 = update.fisher_product(kind, prepared, update.row_chunks(prepared), None)
        print(f"batch {len(cs)}: J_c - d = {cs[-1]:.2f}", flush=True)
    collector.shutdown()
    c = float(np.mean(cs))
    masks = subspace_masks(loss)
    rows = []
    for (mode, lam), (gs, bs) in grads.items():
        for damping in (update.damping, 1.0, 10.0):
            rows.append({"advantage": mode, "gae_lambda": lam, "damping": damping, "subspace": "all",
                         **_snr(gs, bs, lambda v, d=damping: fvp0(v) + d * v, update.cg_iters)})
            print(json.dumps(rows[-1]), flush=True)
        for name, m in masks.items():  # g, b and H restricted to a block of layers
            rows.append({"advantage": mode, "gae_lambda": lam, "damping": update.damping, "subspace": name,
                         "parameters": int(m.sum()),
                         **_snr([m * g for g in gs], [m * b for b in bs],
                                lambda v, m=m: m * fvp0(m * v) + update.damping * v, update.cg_iters)})
            print(json.dumps(rows[-1]), flush=True)
    summary = {"run": str(run), "batches": len(cs), "stride": args.stride, "num_envs": cfg.num_envs,
               "c": c, "c_per_batch": cs,
               "recovery_threshold": c * c / (2 * update.max_kl), "rows": rows}
    suffix = f"_envs{args.num_envs}" if args.num_envs is not None else ""
    tag = f"{args.tag}_" if args.tag else ""
    target = OUT_DIR / f"snr_{tag}{run.name}{suffix}.json"
    target.write_text(json.dumps(summary, indent=1) + "\n")
    print(f"recovery threshold c^2 / (2 delta) = {summary['recovery_threshold']:.0f}; wrote {target}")


def subspace_masks(loss) -> dict:
    """``{name: [P] 0/1 mask}`` of blocks of the actor's flat parameters.

    The order is that of ``loss.actor_params``. ``trunk``: the three FC layers after the lidar
    encoder, and the log-std; ``head``: the last FC layer and the log-std.
    """
    import torch

    names = {id(p): n for n, p in loss.actor_network.named_parameters()}
    blocks = {"trunk": (".trunk.", "state_independent_scale"), "head": (".trunk.4.", "state_independent_scale")}
    out = {}
    for block, keys in blocks.items():
        parts = [torch.full((p.numel(),), float(any(k in names[id(p)] for k in keys)))
                 for p in loss.actor_params]
        out[block] = torch.cat(parts)
    return out


def _snr(gs, bs, fvp, cg_iters: int) -> dict[str, float]:
    """Self and cross quadratic forms of the K batches' g and b under ``H^-1`` (see module docstring)."""
    from connav_rl.objectives.trust_region import conjugate_gradient

    hinv_b = [conjugate_gradient(fvp, b, iters=cg_iters) for b in bs]
    hinv_g = [conjugate_gradient(fvp, g, iters=cg_iters) for g in gs]
    k = len(bs)
    pairs = [(i, j) for i, j in itertools.product(range(k), repeat=2) if i != j]
    s_self = [float(bs[i] @ hinv_b[i]) for i in range(k)]
    q_self = [float(gs[i] @ hinv_g[i]) for i in range(k)]
    s_cross = [float(bs[i] @ hinv_b[j]) for i, j in pairs]
    q_cross = [float(gs[i] @ hinv_g[j]) for i, j in pairs]
    return {
        "s_self": float(np.mean(s_self)), "s_cross": float(np.mean(s_cross)),
        "s_signal_share": float(np.mean(s_cross) / np.mean(s_self)),
        "q_self": float(np.mean(q_self)), "q_cross": float(np.mean(q_cross)),
        "q_signal_share": float(np.mean(q_cross) / np.mean(q_self)),
        "r_self": float(np.mean([float(gs[i] @ hinv_b[i]) for i in range(k)])),
        "r_cross": float(np.mean([float(gs[i] @ hinv_b[j]) for i, j in pairs])),
    }


if __name__ == "__main__":
    main()
