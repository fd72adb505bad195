"""Does `connav_rl.fast_tanh` change an update by more than float32 rounding already does?

Usage (repository root): ``python experiments/diagnostics/fast_tanh_update.py [--robots 3 4 5]
[--seeds 0 1 2]`` writes ``results/diagnostics/fast_tanh_update.json`` and prints one row per
team size and seed.

One `CPOUpdate.step` at the training defaults on `bench.bench_update`'s synthetic batch
(2048 team steps; fresh networks of the given seed), one thread, four ways:

* ``aten``: every tanh by `torch.tanh` (the reference);
* ``kernel``: the networks' own tanh (`connav_rl.fast_tanh`, the default);
* ``aten_2_threads``: `torch.tanh` with two threads (other summation orders);
* ``aten_ulp``: `torch.tanh` on observations scaled by ``1 + 2^-23`` (one rounding step).

Per way against ``aten``: the relative difference of the policy step ``|dtheta - dtheta_ref| /
|dtheta_ref|``, of the critics' parameters after their L-BFGS fits, the CPO case, and the fitted
critics' losses. If the kernel's differences are of the size of the last two ways', the kernel
changes an update no more than the rounding that any machine or thread count changes anyway;
the learning curves then differ as two machines' do (training is not bit-reproducible across
machines, docs/STATUS.md).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))  # the repository root: bench.bench_update

OUT = Path("results/diagnostics/fast_tanh_update.json")


def compare(n_robots: int, seed: int) -> dict:
    """The four updates of the module docstring for one team size and network seed."""
    import torch

    from bench.bench_update import make_update
    from connav_rl.fast_tanh import aten_tanh
    from connav_rl.objectives.cpo_update import flat_params

    loss, update, batch = make_update(n_robots, 2048, 16, seed)
    ulp = batch.clone()
    for key in (("agents", "observation"), ("next", "agents", "observation")):
        ulp.set(key, batch.get(key) * (1 + 2**-23))
    state = {k: v.clone() for k, v in loss.state_dict().items()}
    theta0 = flat_params(loss.actor_params).clone()

    def critics() -> torch.Tensor:
        return torch.cat([p.detach().flatten() for c in (loss.critic_network, loss.cost_critic_network)
                          for p in c.parameters()])

    def one(td, threads: int, aten: bool) -> dict:
        torch.set_num_threads(threads)
        loss.load_state_dict(state)
        with aten_tanh() if aten else contextlib.nullcontext():
            out = update.step(td.clone())
        torch.set_num_threads(1)
        return {"step": flat_params(loss.actor_params) - theta0, "critics": critics(),
                "case": int(out["cpo_case"]), "loss_critic_fitted": float(out["loss_critic_fitted"]),
                "loss_cost_critic_fitted": float(out["loss_cost_critic_fitted"])}

    ref = one(batch, 1, True)
    row: dict = {"n_robots": n_robots, "seed": seed, "aten": {k: v for k, v in ref.items()
                                                              if k not in ("step", "critics")}}
    for name, td, threads, aten in (("kernel", batch, 1, False), ("aten_2_threads", batch, 2, True),
                                    ("aten_ulp", ulp, 1, True)):
        got = one(td, threads, aten)
        row[name] = {
            "policy_step_rel_diff": float((got["step"] - ref["step"]).norm() / ref["step"].norm()),
            "critics_rel_diff": float((got["critics"] - ref["critics"]).norm() / ref["critics"].norm()),
            **{k: v for k, v in got.items() if k not in ("step", "critics")},
        }
    return row


def main(argv: list[str] | None = None) -> list[dict]:
    """Command line: print one row per team size and seed, write the JSON."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--robots", type=int, nargs="+", default=[3, 4, 5])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--out", type=Path, default=OUT)
    args = parser.parse_args(argv)
    from connav_rl.runlog import set_threads

    set_threads(1)
    rows = []
    print("N seed | policy step rel. diff: kernel / 2 threads / 1 ULP | critics: kernel / 2 threads / 1 ULP")
    for n in args.robots:
        for seed in args.seeds:
            r = compare(n, seed)
            rows.append(r)
            ways = ("kernel", "aten_2_threads", "aten_ulp")
            print(f"{n} {seed:>4} | " + " / ".join(f"{r[w]['policy_step_rel_diff']:.1e}" for w in ways)
                  + " | " + " / ".join(f"{r[w]['critics_rel_diff']:.1e}" for w in ways))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    command = " ".join(["python experiments/diagnostics/fast_tanh_update.py",
                        *(argv if argv is not None else sys.argv[1:])])
    args.out.write_text(json.dumps({"command": command, "rows": rows}, indent=2))
    print(f"wrote {args.out}")
    return rows


if __name__ == "__main__":
    main()
