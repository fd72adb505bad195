"""Would a connectivity margin help V_c? Least squares on the team's geometry against the cost critic.

Usage (repository root): ``python experiments/diagnostics/cost_value_probe.py
results/runs_lambda2_warm_d002_le01_2m/cpo_n4_s0 [--batches 6] [--held-out 2] [--tag T]`` writes
``results/diagnostics/cost_value_probe_[<T>_]<run name>.json``.

The cost critic V_c sees one robot's observation, whose o_p holds every teammate's offset, so
the team's whole geometry is in its input; whether it has learnt what that geometry says
about the coming disconnections is what this asks. The run's final policy collects
``--batches`` batches (training maps, the run's config); `CPOLoss.compute_advantages` gives
the Eq. (11) targets of V_c (GAE lambda-returns of the per-step cost with the run's V_c). The
last ``--held-out`` batches are never fitted on. Rows, each with the explained variance
``1 - Var(target - prediction) / Var(target)`` on the fitted batches (``ev_fit``) and on the
held-out ones (``ev_held_out``):

* ``critic as trained``: the run's V_c;
* ``affine in V_c``: least squares on ``[1, V_c]`` (what a recalibration alone gains);
* ``margin features``: least squares on the team's connectivity margin alone (`margin_features`);
* ``V_c + margin features``: both, i.e. what the margin adds to the trained critic.

A held-out gain of the last row over the second is what a margin input to V_c could add
(the margin is a fixed function of the critic's input, so a large enough net could learn it).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

OUT_DIR = Path(__file__).resolve().parents[2] / "results" / "diagnostics"
"""Where the JSON goes: the data stay under ``results/``, the scripts are under ``experiments/``."""

OBS_KEY = ("agents", "observation")
"""Each robot's observation in a `ConnavEnv` batch."""


def bottleneck_distance(pos: np.ndarray) -> np.ndarray:
    """The smallest communication range that would connect the team (its minimum spanning tree's longest link).

    The minimax path distance of every pair by a Floyd-Warshall pass with ``max`` for ``+``
    and ``min`` for the choice; the team's bottleneck is the largest of them. The team is
    connected at range R_c exactly when the bottleneck is at most R_c.

    Args:
        pos: ``[..., N, 2]`` positions in metres.

    Returns:
        ``[...]`` float64 distances in metres (0 for N = 1).
    """
    pos = np.asarray(pos, dtype=np.float64)
    minimax = np.linalg.norm(pos[..., :, None, :] - pos[..., None, :, :], axis=-1)
    for k in range(pos.shape[-2]):
        via_k = np.maximum(minimax[..., :, k, None], minimax[..., None, k, :])
        minimax = np.minimum(minimax, via_k)
    return minimax.max(axis=(-2, -1))


def margin_features(obs: np.ndarray, cfg) -> np.ndarray:
    """``[..., D]`` observations -> ``[..., 7]`` features of the team's connectivity margin.

    With ``m`` the bottleneck distance over R_c (`bottleneck_distance`, > 1 when the team is
    disconnected): 1, m, m^2, max(m - 0.8, 0), max(m - 0.9, 0), the indicator m > 1, and the
    weighted lambda2 of the lambda2 controller's graph (`connav_env.controllers.weighted_lambda2`).
    """
    from connav_env.controllers import team_positions, weighted_lambda2

    pos = team_positions(obs, cfg)
    m = bottleneck_distance(pos) / cfg.comm_range
    lam2, _ = weighted_lambda2(pos, cfg.comm_range)
    return np.stack([np.ones_like(m), m, m**2, np.maximum(m - 0.8, 0), np.maximum(m - 0.9, 0),
                     (m > 1).astype(np.float64), lam2], axis=-1)


def main() -> None:
    """Command line (see the module docstring)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run")
    parser.add_argument("--batches", type=int, default=6)
    parser.add_argument("--held-out", type=int, default=2)
    parser.add_argument("--tag", default="")
    args = parser.parse_args()
    if not 0 < args.held_out < args.batches:
        parser.error(f"--held-out must be in 1..{args.batches - 1} (of --batches {args.batches}), got {args.held_out}")
    from trained_run import centred_explained_variance, fit_and_held_out, load_run  # this directory is on sys.path

    run = Path(args.run)
    cfg, env, loss, update, _ = load_run(run, 4343)
    import torch

    from connav_rl.objectives.cpo import CONNAV_KEYS

    fit, held = fit_and_held_out(cfg, env, loss, args.batches, args.held_out)
    vkey, tkey = CONNAV_KEYS["cost_value"], CONNAV_KEYS["cost_value_target"]
    y_fit, y_held = fit.get(tkey)[..., 0].double(), held.get(tkey)[..., 0].double()
    with torch.no_grad():
        v_fit = loss._values(loss.cost_critic_network, vkey, fit)[..., 0].double()
        v_held = loss._values(loss.cost_critic_network, vkey, held)[..., 0].double()
    m_fit = torch.from_numpy(margin_features(fit.get(OBS_KEY).numpy(), env.cfg))
    m_held = torch.from_numpy(margin_features(held.get(OBS_KEY).numpy(), env.cfg))
    rows = []

    def add(name: str, pred_fit, pred_held) -> None:
        rows.append({"model": name, "ev_fit": centred_explained_variance(pred_fit, y_fit),
                     "ev_held_out": centred_explained_variance(pred_held, y_held)})
        print(json.dumps(rows[-1]), flush=True)

    def least_squares(name: str, x_fit, x_held) -> None:
        w = torch.linalg.lstsq(x_fit.reshape(-1, x_fit.shape[-1]), y_fit.reshape(-1)).solution
        add(name, x_fit @ w, x_held @ w)

    add("critic as trained", v_fit, v_held)
    ones_fit, ones_held = torch.ones_like(v_fit)[..., None], torch.ones_like(v_held)[..., None]
    least_squares("affine in V_c", torch.cat([ones_fit, v_fit[..., None]], -1),
                  torch.cat([ones_held, v_held[..., None]], -1))
    least_squares("margin features", m_fit, m_held)
    least_squares("V_c + margin features", torch.cat([m_fit, v_fit[..., None]], -1),
                  torch.cat([m_held, v_held[..., None]], -1))
    disconnected = float((m_held[..., 5] > 0).double().mean())
    out = OUT_DIR / f"cost_value_probe_{args.tag + '_' if args.tag else ''}{run.name}.json"
    out.write_text(json.dumps({"run": str(run), "batches": args.batches, "held_out": args.held_out,
                               "target_std_held_out": float(y_held.std()),
                               "disconnected_share_held_out": disconnected, "rows": rows}, indent=1) + "\n")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
