"""How well do the critics predict returns of fresh batches, and what fit recipe does better?

Usage (repository root): ``python experiments/diagnostics/critic_fit.py results/runs/cpo_bc_n3_s0
[--batches 8] [--held-out 2] [--as-trained] [--tag T]`` writes
``results/diagnostics/critics_[<T>_]<run name>.json``.

The run's final policy collects ``--batches`` batches (training maps, the run's config); the
Eq. (11) targets come from `CPOLoss.compute_advantages` with the run's critics. The last
``--held-out`` batches are never fitted on. Rows:

* ``as trained``: the run's critics, explained variance ``1 - Var(target - V) / Var(target)``
  on the held-out batches;
* one row per recipe ``(L-BFGS iterations, batches fitted on)``: a copy of the run's critic
  (a warm start, as in training) fitted by `CPOUpdate.fit_critic` on the first ``k`` batches
  pooled, with its EV on those batches (``ev_fit``) and on the held-out ones (``ev_held_out``).
  ``(20, 1)`` is what one training update does. Each recipe row also holds ``forwards``
  (critic forward passes of the fit, one per L-BFGS closure evaluation plus the final loss)
  and ``fit_s`` (its seconds). ``--as-trained`` keeps only the first rows.
"""

from __future__ import annotations

import argparse
import copy
import json
import time
from pathlib import Path

OUT_DIR = Path(__file__).resolve().parents[2] / "results" / "diagnostics"
"""Where the JSON goes: the data stay under ``results/``, the scripts are under ``experiments/``."""

RECIPES = ((3, 1), (5, 1), (10, 1), (20, 1), (20, 4), (100, 1), (100, 4), (100, 6))


def main() -> None:
    """Command line (see the module docstring)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run")
    parser.add_argument("--batches", type=int, default=8)
    parser.add_argument("--held-out", type=int, default=2)
    parser.add_argument("--as-trained", action="store_true", help="only the run's critics, no refits")
    parser.add_argument("--tag", default="", help="prefix of the run name in the output file")
    args = parser.parse_args()
    from trained_run import centred_explained_variance, fresh_batches, load_run  # this directory is on sys.path

    run = Path(args.run)
    cfg, env, loss, update, _ = load_run(run, 4242)
    import torch

    from connav_rl.objectives.cpo import CONNAV_KEYS

    batches = fresh_batches(cfg, env, loss, args.batches)
    fit_pool, held = batches[:-args.held_out], torch.cat(batches[-args.held_out:], 0)
    critics = {"value": (loss.critic_network, CONNAV_KEYS["value"], CONNAV_KEYS["value_target"]),
               "cost_value": (loss.cost_critic_network, CONNAV_KEYS["cost_value"],
                              CONNAV_KEYS["cost_value_target"])}
    rows = []
    for name, (critic, vkey, tkey) in critics.items():
        with torch.no_grad():
            ev = centred_explained_variance(loss._values(critic, vkey, held), held.get(tkey))
        rows.append({"critic": name, "recipe": "as trained", "ev_held_out": ev})
        print(json.dumps(rows[-1]), flush=True)
        for iters, k in () if args.as_trained else RECIPES:
            if k > len(fit_pool):
                continue
            fitted = copy.deepcopy(critic)
            data = torch.cat(fit_pool[:k], 0)
            update.critic_iters = iters
            forwards = []
            hook = fitted.register_forward_hook(lambda *_, calls=forwards: calls.append(1))
            start = time.perf_counter()
            update.fit_critic(fitted, vkey, data.get(tkey), data)
            fit_s = time.perf_counter() - start
            hook.remove()
            with torch.no_grad():
                rows.append({
                    "critic": name, "recipe": f"({iters}, {k})", "iters": iters, "batches": k,
                    "forwards": len(forwards), "fit_s": fit_s,
                    "ev_fit": centred_explained_variance(loss._values(fitted, vkey, data), data.get(tkey)),
                    "ev_held_out": centred_explained_variance(loss._values(fitted, vkey, held), held.get(tkey))})
            print(json.dumps(rows[-1]), flush=True)
    target = OUT_DIR / f"critics_{args.tag + '_' if args.tag else ''}{run.name}.json"
    target.write_text(json.dumps({"run": str(run), "batches": args.batches, "held_out": args.held_out,
                                  "rows": rows}, indent=1) + "\n")
    print(f"wrote {target}")


if __name__ == "__main__":
    main()
