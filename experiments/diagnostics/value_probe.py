"""Is V's weak fit the network or the data? A linear model of a few features against the critic.

Usage (repository root): ``python experiments/diagnostics/value_probe.py results/runs/cpo_bc_n3_s0
[--batches 6] [--held-out 2]`` writes ``results/diagnostics/value_probe_<run name>.json``.

The run's final policy collects ``--batches`` batches (training maps, the run's config) and
`CPOLoss.compute_advantages` gives the Eq. (11) targets of V (GAE lambda-returns with the
run's critic). The last ``--held-out`` batches are never fitted on. Rows, each with the
explained variance ``1 - Var(target - prediction) / Var(target)`` on the fitted batches
(``ev_fit``) and on the held-out ones (``ev_held_out``):

* ``linear features``: least squares on 7 + 2 (N - 1) features of each robot's own
  observation (11 for 3 robots): 1, the distance to the goal d, d^2, d^3, the goal vector
  (2), the nearest lidar reading and the teammates' offsets (2 (N - 1));
* ``critic as trained``: the run's V;
* ``adam lr <lr>, <k> epochs``: a copy of the run's V fitted by Adam (mini-batches of 16
  env windows, the loss of `CPOUpdate.fit_critic` on standardised targets).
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

ADAM_LRS = (1e-3, 3e-4)
ADAM_EPOCHS = (10, 50, 100)


def features(obs, layout):
    """``[..., D]`` observations -> ``[..., F]`` features of the ``linear features`` row."""
    import torch

    goal = obs[..., layout["goal"]]
    d = goal.norm(dim=-1, keepdim=True)
    nearest = obs[..., layout["lidar"]].min(-1, keepdim=True).values
    return torch.cat([torch.ones_like(d), d, d**2, d**3, goal, nearest, obs[..., layout["teammates"]]], -1)


def main() -> None:
    """Command line (see the module docstring)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run")
    parser.add_argument("--batches", type=int, default=6)
    parser.add_argument("--held-out", type=int, default=2)
    args = parser.parse_args()
    from trained_run import centred_explained_variance, fit_and_held_out, load_run  # this directory is on sys.path

    run = Path(args.run)
    cfg, env, loss, update, _ = load_run(run, 4242)
    import torch

    from connav_env.config import obs_layout
    from connav_rl.objectives.cpo import CONNAV_KEYS

    fit, held = fit_and_held_out(cfg, env, loss, args.batches, args.held_out)
    vkey, tkey = CONNAV_KEYS["value"], CONNAV_KEYS["value_target"]
    y_fit, y_held = fit.get(tkey)[..., 0].double(), held.get(tkey)[..., 0].double()
    rows = []

    def add(name: str, pred_fit, pred_held, **extra) -> None:
        rows.append({"model": name, "ev_fit": None if pred_fit is None else centred_explained_variance(pred_fit, y_fit),
                     "ev_held_out": centred_explained_variance(pred_held, y_held), **extra})
        print(json.dumps(rows[-1]), flush=True)

    layout = obs_layout(cfg.n_robots, env.cfg.n_beams)
    x_fit = features(fit.get(OBS_KEY), layout).double()
    x_held = features(held.get(OBS_KEY), layout).double()
    w = torch.linalg.lstsq(x_fit.reshape(-1, x_fit.shape[-1]), y_fit.reshape(-1)).solution
    add("linear features", x_fit @ w, x_held @ w, n_features=int(x_fit.shape[-1]))
    critic = loss.critic_network
    with torch.no_grad():
        add("critic as trained", loss._values(critic, vkey, fit)[..., 0].double(),
            loss._values(critic, vkey, held)[..., 0].double())
    inputs = fit.select(*critic.in_keys).copy()
    target = fit.get(tkey)
    n_rows = fit.shape[0]
    for lr in ADAM_LRS:
        fitted = copy.deepcopy(critic)
        net = getattr(fitted, "module", None)
        scale = net.renormalize(target) if hasattr(net, "renormalize") else 1.0
        optim = torch.optim.Adam(fitted.parameters(), lr=lr)
        for epoch in range(1, max(ADAM_EPOCHS) + 1):
            perm = torch.randperm(n_rows)
            for start in range(0, n_rows, 16):
                sel = perm[start:start + 16]
                optim.zero_grad()
                loss_value = (fitted(inputs[sel]).get(vkey) - target[sel]).pow(2).mean() / scale**2  # Eq. (11)
                loss_value.backward()
                optim.step()
            if epoch in ADAM_EPOCHS:
                with torch.no_grad():
                    add(f"adam lr {lr:g}, {epoch} epochs", loss._values(fitted, vkey, fit)[..., 0].double(),
                        loss._values(fitted, vkey, held)[..., 0].double(), lr=lr, epochs=epoch)
    out = OUT_DIR / f"value_probe_{run.name}.json"
    out.write_text(json.dumps({"run": str(run), "batches": args.batches, "held_out": args.held_out,
                               "target_std_held_out": float(y_held.std()), "rows": rows}, indent=1) + "\n")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
