"""Do the critics' tanh units saturate over many fits, and does centring their inputs stop it?

Usage (repository root): ``python experiments/diagnostics/critic_drift.py
results/runs_lambda2_warm_d002_le01_2m/cpo_bc_n3_s0 [--batches 16] [--held-out 4] [--passes 6]
[--tag T]`` writes ``results/diagnostics/critic_drift_[<T>_]<run name>.json``; ``--trained-only
<run> [<run> ...]`` measures the first part alone for each run (on ``--held-out`` batches) and
writes ``results/diagnostics/critic_saturation[_<T>].json``.

Two parts, both on batches of the run's final policy (training maps, the run's config):

* ``trained``: the run's own V and V_c on the ``--held-out`` fresh batches: the share of each hidden layer's
  units with ``|tanh| > 0.99`` (``saturated``), the mean over units of each pre-activation's
  offset ``|mean over samples|`` and spread (std over samples), and the std of the output
  against that of the Eq. (11) targets. A layer whose units all sit at +-1 for every input
  predicts one constant, and no gradient reaches the layers below it.
* ``replay``: a fresh V and V_c (the training's initialisation) fitted the way training
  fits them (`CPOUpdate.fit_critic`, the run's L-BFGS recipe, the targets recomputed with
  the critic being fitted before each fit), batch after batch, ``--passes`` times over the
  first ``--batches`` batches; once with the paper's plain inputs and once with
  ``critic_centre_inputs``. After each fit: the saturation of each hidden layer and the
  explained variance ``1 - Var(target - V) / Var(target)`` on the ``--held-out`` batches.

The replay is the fitting alone, on a fixed policy's batches seen again and again: a model of
what the roughly 1,000 fits of a 2M-timestep run do, not a training run.
"""

from __future__ import annotations

import argparse
import copy
import json
from pathlib import Path

OUT_DIR = Path(__file__).resolve().parents[2] / "results" / "diagnostics"
"""Where the JSON goes: the data stay under ``results/``, the scripts are under ``experiments/``."""

OBS_KEY = ("agents", "observation")
"""Each robot's observation in a `ConnavEnv` batch."""

SATURATED = 0.99
"""A tanh unit counts as saturated where ``|tanh| > SATURATED`` (pre-activation beyond 2.65)."""


def hidden_stats(net, obs) -> list[dict]:
    """Per hidden layer of a `connav_rl.models.ValueNet`: saturated share, pre-activation offset and spread.

    Args:
        net: the value net.
        obs: ``[M, D]`` raw observations.

    Returns:
        One dict per hidden layer: ``saturated`` (share of unit-samples with ``|tanh| > 0.99``),
        ``offset`` (mean over units of ``|mean over samples of z|``) and ``spread`` (mean over
        units of the std over samples of z).
    """
    import torch

    stats = []
    with torch.no_grad():
        inputs: list[torch.Tensor] = []
        net._mlp(net.scaler(obs), inputs)
        for layer, centre, x in list(zip(net.linear_layers, net.centres(), inputs))[:-1]:
            z = layer(x - centre)
            stats.append({"saturated": float((torch.tanh(z).abs() > SATURATED).double().mean()),
                          "offset": float(z.mean(0).abs().mean()), "spread": float(z.std(0).mean())})
    return stats


CRITICS = {"value": ("critic_network", "state_value", ("agents", "state_value"), ("agents", "value_target")),
           "cost_value": ("cost_critic_network", "cost_value", ("agents", "cost_value"),
                          ("agents", "cost_value_target"))}
"""Each critic of a `CPOLoss`: its attribute, `make_critic` kind, value key and Eq. (11) target key."""


def trained_stats(loss, held) -> dict:
    """The ``trained`` part for V and V_c of ``loss`` on the batches ``held`` (``[B, T]`` with targets)."""
    import torch
    from trained_run import centred_explained_variance  # this directory is on sys.path

    obs = held.get(OBS_KEY).reshape(-1, held.get(OBS_KEY).shape[-1])
    out = {}
    for name, (attr, _, vkey, tkey) in CRITICS.items():
        with torch.no_grad():
            pred = loss._values(getattr(loss, attr), vkey, held)
        out[name] = {"layers": hidden_stats(getattr(loss, attr).module, obs), "output_std": float(pred.std()),
                     "target_std": float(held.get(tkey).std()),
                     "ev_held_out": centred_explained_variance(pred, held.get(tkey))}
    return out


def main() -> None:
    """Command line (see the module docstring)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+")
    parser.add_argument("--batches", type=int, default=16)
    parser.add_argument("--held-out", type=int, default=4)
    parser.add_argument("--passes", type=int, default=6)
    parser.add_argument("--trained-only", action="store_true", help="the run's own critics alone, no replay")
    parser.add_argument("--tag", default="")
    args = parser.parse_args()
    for name in ("batches", "held_out", "passes"):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if not args.trained_only and len(args.runs) != 1:
        parser.error(f"the replay takes one run, got {len(args.runs)} (--trained-only takes several)")
    import torch
    from trained_run import centred_explained_variance, fresh_batches, load_run  # this directory is on sys.path

    if args.trained_only:
        out = {"held_out": args.held_out, "runs": {}}
        for run in args.runs:
            cfg, env, loss, _, _ = load_run(run, 4545)
            held = torch.cat(fresh_batches(cfg, env, loss, args.held_out), 0)
            out["runs"][run] = trained_stats(loss, held)
            print(run, json.dumps(out["runs"][run]), flush=True)
        target = OUT_DIR / f"critic_saturation{'_' + args.tag if args.tag else ''}.json"
        target.write_text(json.dumps(out, indent=1) + "\n")
        print(f"wrote {target}")
        return
    run = Path(args.runs[0])
    cfg, env, loss, update, _ = load_run(run, 4545)
    from connav_rl.models import make_critic

    batches = fresh_batches(cfg, env, loss, args.batches + args.held_out)
    fit_batches, held = batches[:args.batches], torch.cat(batches[args.batches:], 0)
    held_obs = held.get(OBS_KEY).reshape(-1, held.get(OBS_KEY).shape[-1])
    out = {"run": str(run), "batches": args.batches, "held_out": args.held_out, "passes": args.passes,
           "trained": trained_stats(loss, held), "replay": {}}
    for name, stats in out["trained"].items():
        print(name, "trained", json.dumps(stats), flush=True)
    trained = {attr: getattr(loss, attr) for attr, *_ in CRITICS.values()}
    for recipe in ("plain", "centred"):
        update.critic_centre_inputs = recipe == "centred"
        torch.manual_seed(cfg.seed)
        for attr, kind, *_ in CRITICS.values():
            setattr(loss, attr, make_critic(env.cfg, kind))
        rows = []
        for fit_index in range(args.passes * args.batches):
            batch = loss.compute_advantages(copy.copy(fit_batches[fit_index % args.batches]))
            update.fit_critics(batch)
            held_now = loss.compute_advantages(held.clone())
            row = {"fit": fit_index + 1}
            for name, (attr, _, vkey, tkey) in CRITICS.items():
                critic = getattr(loss, attr)
                with torch.no_grad():
                    pred = loss._values(critic, vkey, held_now)
                row[name] = {"saturated": [layer["saturated"] for layer in hidden_stats(critic.module, held_obs)],
                             "ev_held_out": centred_explained_variance(pred, held_now.get(tkey))}
            rows.append(row)
            if (fit_index + 1) % args.batches == 0:
                print(recipe, json.dumps(row), flush=True)
        out["replay"][recipe] = rows
    for attr, critic in trained.items():
        setattr(loss, attr, critic)
    target = OUT_DIR / f"critic_drift_{args.tag + '_' if args.tag else ''}{run.name}.json"
    target.write_text(json.dumps(out, indent=1) + "\n")
    print(f"wrote {target}")


if __name__ == "__main__":
    main()
