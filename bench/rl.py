"""The torch side of `make bench`: update, training and collection speed.

One CPO+BC update (`bench.bench_update`), end-to-end training (`bench.bench_train`) and
where a batch's collection goes (`bench.bench_collect`).

`bench.run` imports `bench_rl` when torch is installed and merges its dict into
``bench/results.json``; its ``rl_rows`` join the printed table.
"""

from __future__ import annotations

from bench.bench_update import bench_update

UPDATE_ROW = "CPO+BC update, 2048 team steps x 4 robots, s"


def bench_rl(repeats: int, quick: bool = False) -> dict:
    """Median time of `CPOUpdate.step` at N_batch = 2048 team steps x 4 robots, one thread.

    The batch size is the point of the number, so ``quick`` keeps it and only cuts the
    timed runs to one. Runs `connav_rl.runlog.set_threads` first: `bench.run` steps the
    numba environment before this, and a numba parallel region resets torch's threads.

    Args:
        repeats: timed runs (after one warm-up run).
        quick: one timed run (smoke test).

    Then the end-to-end training speed at the defaults for 3, 4 and 5 robots
    (`bench.bench_train`, 6 batches each; 3 with ``quick``).

    Then where one batch's collection goes for 4 robots (`bench.bench_collect`).

    Returns:
        ``{"update_8192_s": median seconds, "update_8192": the full `bench_update` result,
        "train_cpo_bc_n{N}": the `bench_train` results, "collect_n4": the `bench_collect`
        result, "rl_rows": the printed rows}``.
    """
    res = bench_update(team_steps=2048, n_robots=4, envs=16, repeats=1 if quick else repeats,
                       threads=1)
    rows = [(UPDATE_ROW, res["median_s"]), ("  its arithmetic, GFLOP", res["gflop_per_update"]),
            ("  achieved GFLOP/s (matmul peak here: {:.0f})".format(res["matmul_gflops"]), res["achieved_gflops"])]
    out = {"update_8192_s": res["median_s"], "update_8192": res}
    from bench.bench_train import bench_train

    for n in (3, 4, 5):  # end to end at the training defaults (python -m connav_rl.train algo=cpo_bc)
        train = bench_train(n, batches=3 if quick else 6)
        out[f"train_cpo_bc_n{n}"] = train
        rows += [(f"train algo=cpo_bc N={n}, timesteps/s", train["timesteps_per_s"]),
                 ("  projected 2M-timestep run, min", train["projected_2M_min"])]
        rows += [(f"  {k[5:]}, s per batch", v) for k, v in train["phases_s"].items()]
    from bench.bench_collect import bench_collect

    collect = bench_collect(4, repeats=1 if quick else repeats)
    out["collect_n4"] = collect
    rows += [("collection N=4, s per batch", collect["collector_s"])]
    rows += [(f"  {k[:-2]}, s per batch", collect[k]) for k in ("sim_s", "wrapper_s", "policy_s",
                                                                  "collector_rest_s")]
    out["rl_rows"] = rows
    return out
