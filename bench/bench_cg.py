"""What the sample-space CG buys: one update with it and with the parameter-space CG, in pairs.

`connav_rl.objectives.fisher.LayerwiseGaussianFisher.solve` runs the CPO step's CG solves
with the large linear layers' part in sample space (on the Gram matrix of their Jacobian);
with `sample_space_layers` made to choose no layer it is the parameter-space CG of
`connav_rl.objectives.trust_region.conjugate_gradient`. This times `CPOUpdate.step` on
`bench.bench_update`'s batch both ways, in pairs run back to back whose order alternates,
and reports the medians of the whole update and of its CPO-step phase (the Fisher factors,
the CG solves and the dual), and how far the dual scalars q, r and s of the two ways are
apart (rounding only: the iterates are the same in exact arithmetic).

Usage::

    python -m bench.bench_cg --robots 4 --pairs 5 --threads 1

Writes JSON (default ``bench/results_cg.json``). Not a test: nothing here asserts a speed.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import platform
import statistics
import time

from bench import write_result

DEFAULT_JSON = os.path.join(os.path.dirname(__file__), "results_cg.json")


@contextlib.contextmanager
def parameter_space_cg():
    """Within: `LayerwiseGaussianFisher.solve` takes no layer to sample space."""
    from connav_rl.objectives.fisher import LayerwiseGaussianFisher

    chooser = LayerwiseGaussianFisher.sample_space_layers
    LayerwiseGaussianFisher.sample_space_layers = lambda self, n_vec, iters: []
    try:
        yield
    finally:
        LayerwiseGaussianFisher.sample_space_layers = chooser


def bench_cg(n_robots: int = 4, pairs: int = 5, threads: int = 1, team_steps: int = 2048,
             envs: int = 16) -> dict:
    """Medians of the update and its CPO step, sample space (``sample``) and parameter space (``param``)."""
    from connav_rl.runlog import set_threads

    set_threads(threads)
    import torch

    from bench.bench_update import make_update

    loss, update, batch = make_update(n_robots, team_steps, envs)
    state = {k: v.clone() for k, v in loss.state_dict().items()}

    def step() -> dict:
        loss.load_state_dict(state)
        t0 = time.perf_counter()
        out = update.step(batch.clone())
        return {"update_s": time.perf_counter() - t0, "cpo_step_s": float(out["time_cpo_step"]),
                **{k: float(out[k]) for k in ("q", "r", "s", "s_dual")}}

    step()  # warm-up
    runs: dict[str, list[dict]] = {"sample": [], "param": []}
    for k in range(pairs):
        for mode in (("sample", "param") if k % 2 == 0 else ("param", "sample")):
            with parameter_space_cg() if mode == "param" else contextlib.nullcontext():
                runs[mode].append(step())
    med = {m: {key: statistics.median(r[key] for r in rs) for key in ("update_s", "cpo_step_s")}
           for m, rs in runs.items()}
    scalars = {key: max(abs(s[key] - p[key]) / max(abs(p[key]), 1e-30)
                        for s, p in zip(runs["sample"], runs["param"], strict=True))
               for key in ("q", "r", "s", "s_dual")}
    return {
        "n_robots": n_robots, "team_steps": team_steps, "envs": envs, "pairs": pairs,
        "threads": torch.get_num_threads(), "torch": torch.__version__,
        "median": med,
        "gain_update": med["param"]["update_s"] / med["sample"]["update_s"],
        "gain_cpo_step": med["param"]["cpo_step_s"] / med["sample"]["cpo_step_s"],
        "max_relative_difference": scalars,
        "runs": runs,
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform()},
    }


def main(argv: list[str] | None = None) -> dict:
    """Command line: print the medians and the gains, write the JSON."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--robots", type=int, default=4)
    parser.add_argument("--pairs", type=int, default=5)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--json", default=DEFAULT_JSON, help="write the result to this file")
    args = parser.parse_args(argv)
    res = bench_cg(args.robots, args.pairs, args.threads)
    print(f"{'':>8} {'update s':>9} {'CPO step s':>11}")
    for mode in ("sample", "param"):
        print(f"{mode:>8} {res['median'][mode]['update_s']:9.3f} {res['median'][mode]['cpo_step_s']:11.3f}")
    print(f"gain: update {res['gain_update']:.2f}x, CPO step {res['gain_cpo_step']:.2f}x; "
          f"q/r/s/s~ apart by at most "
          + " / ".join(f"{v:.1e}" for v in res["max_relative_difference"].values()))
    if args.json:
        write_result(res, args.json, "bench.bench_cg", argv)
    return res


if __name__ == "__main__":
    main()
