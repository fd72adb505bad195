"""Why the connectivity constraint hardly binds: the CPO dual's inputs on fresh batches of a run.

Usage (repository root): ``python experiments/diagnostics/cpo_terms.py results/runs/cpo_bc_n3_s0 [--batches 3]``
writes ``results/diagnostics/<run name>.json`` and prints a summary.

For each fresh 2048-step batch of the run's final policy (training maps, the run's config) it
reports the correlation of the reward and cost advantages, split by the number of steps to the
episode's termination, and the quantities of the CPO step (q, r = g.H^-1.b, s, nu, predicted
cost change). It then performs the update, as training would, so the batches follow the run.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

OUT_DIR = Path(__file__).resolve().parents[2] / "results" / "diagnostics"
"""Where the JSON goes: the data stay under ``results/``, the scripts are under ``experiments/``."""


def steps_to_termination(done, terminated):
    """``[B, T]`` steps from each team step to its episode's termination inside the batch (1e6: none)."""
    import torch

    b, t = done.shape
    out = torch.full((b, t), 10**6)
    nxt = torch.full((b,), 10**6)
    for k in reversed(range(t)):
        nxt = torch.where(done[:, k], torch.zeros_like(nxt), nxt + 1)
        out[:, k] = torch.where(terminated[:, k], torch.zeros_like(nxt), nxt)
    return out


def main() -> None:
    """Command line (see the module docstring)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run")
    parser.add_argument("--batches", type=int, default=3)
    args = parser.parse_args()
    from trained_run import load_run  # this directory is on sys.path

    run = Path(args.run)
    cfg, env, loss, update, expert = load_run(run, 12345)
    from torchrl.collectors import Collector
    collector = Collector(env, loss.actor_network, frames_per_batch=cfg.algo.frames_per_batch,
                          total_frames=cfg.algo.frames_per_batch * args.batches,
                          auto_register_policy_transforms=False)
    rows = []
    for batch in collector:
        if expert is not None:
            batch.set(("agents", "expert_action"), expert(batch.get(("agents", "observation"))))
        loss.compute_advantages(batch)
        adv = batch.get(("agents", "advantage"))[..., 0]
        cadv = batch.get(("agents", "cost_advantage"))[..., 0]
        nxt = batch.get("next")
        ste = steps_to_termination(nxt.get("done")[..., 0], nxt.get("terminated")[..., 0])
        ste = ste.unsqueeze(-1).expand_as(adv)
        a_std, c_cen = (adv - adv.mean()) / adv.std(), cadv - cadv.mean()
        row = {"corr_A_Ac": float(np.corrcoef(a_std.flatten(), c_cen.flatten())[0, 1]), "by_steps_to_end": {}}
        for lo, hi in ((0, 5), (5, 20), (20, 10**7)):
            m = (ste >= lo) & (ste < hi)
            row["by_steps_to_end"][f"[{lo},{hi})"] = {
                "samples": int(m.sum()), "mean_Ac": float(c_cen[m].mean()) if m.any() else None,
                "share_of_sum_A_Ac": float((a_std * c_cen)[m].sum() / (a_std * c_cen).sum())}
        out = update.step(batch)
        row.update({k: float(out[k]) for k in ("cpo_case", "episode_cost", "q", "r", "s", "nu", "lambda",
                                                "predicted_cost_change", "cost_surrogate_change")
                    if k in out.keys()})
        rows.append(row)
        print(json.dumps(row))
    collector.shutdown()
    target = OUT_DIR / f"{run.name}.json"
    target.write_text(json.dumps({"run": str(run), "batches": rows}, indent=1) + "\n")
    print(f"wrote {target}")


if __name__ == "__main__":
    main()
