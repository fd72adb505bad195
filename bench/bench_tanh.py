"""What `connav_rl.fast_tanh` buys: tanh per element, a critic fit and a whole update, with and without it.

Runs each measurement with the networks' `connav_rl.fast_tanh.tanh` (the vectorised
rational kernel) and again with it routed to `torch.tanh` (ATen's), in pairs run back to
back whose order alternates (A B, B A, A B, ...), so that both see the same load of a
shared machine and neither always runs first. Four figures:

* ``elementwise``: nanoseconds per element of ``tanh`` on a float32 tensor of 1376 x 256
  elements (the first convolution's output for a chunk of 256 robot-transitions), and of a
  multiply for scale;
* ``critic_fit``: `CPOUpdate.fit_critics` (both L-BFGS fits) on a batch of 2048 team steps;
* ``update``: one whole `CPOUpdate.step` (`bench.bench_update`'s batch and settings);
* ``end_to_end``: timesteps per second of a short training run (`bench.bench_train`,
  ``algo=cpo_bc`` at its defaults) with ``threads=1`` (how `experiments/sweep.sh` trains, two
  jobs side by side) and ``threads=2`` (the default), ``--train-pairs`` pairs each.

Usage::

    python -m bench.bench_tanh --robots 4 --repeats 5 --threads 1 --train-robots 3 --train-pairs 2

Prints the medians and the gain (ATen's time over the kernel's, or the kernel's rate over
ATen's), and writes them as JSON (default
``bench/results_tanh.json``). Not a test: nothing here asserts a speed.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time

from bench import write_result
from connav_rl.fast_tanh import aten_tanh

DEFAULT_JSON = os.path.join(os.path.dirname(__file__), "results_tanh.json")


def _pair(fn, kernel_first: bool) -> tuple[float, float]:
    """``fn()`` with the kernel and with ATen's tanh, back to back, in the order given."""
    def aten() -> float:
        with aten_tanh():
            return fn()

    if kernel_first:
        fast = fn()
        return fast, aten()
    slow = aten()
    return fn(), slow


def _timed(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def bench_end_to_end(n_robots: int, pairs: int, batches: int = 6) -> dict:
    """Timesteps/s of `bench.bench_train`, kernel and ATen, ``pairs`` interleaved pairs per thread count."""
    from bench.bench_train import bench_train

    out: dict = {}
    for threads in (1, 2):
        runs: dict[str, list[float]] = {"fast": [], "aten": []}
        def rate(t: int = threads) -> float:
            return bench_train(n_robots, batches, overrides=(f"threads={t}",))["timesteps_per_s"]

        for k in range(pairs):
            fast, aten = _pair(rate, kernel_first=k % 2 == 0)
            runs["fast"].append(fast)
            runs["aten"].append(aten)
        out[f"threads_{threads}"] = {"runs": runs, **{k: statistics.median(v) for k, v in runs.items()}}
    return {"n_robots": n_robots, "batches": batches, **out}


def bench_tanh(n_robots: int = 4, repeats: int = 5, threads: int = 1, team_steps: int = 2048,
               envs: int = 16) -> dict:
    """Medians (seconds, or ns per element) with the kernel (``fast``) and with ATen (``aten``).

    Args:
        n_robots: robots per team of the update's batch.
        repeats: timed pairs (fast, aten) after one warm-up pair.
        threads: torch intra-op threads (`connav_rl.runlog.set_threads`).
        team_steps: N_batch of the update's batch.
        envs: parallel envs of the batch.

    Returns:
        A dict with ``elementwise_ns``, ``critic_fit_s`` and ``update_s``, each
        ``{"fast": median, "aten": median}``, the runs and the machine's load average.
    """
    from connav_rl.runlog import set_threads

    set_threads(threads)
    import torch

    from bench.bench_update import make_update
    from connav_rl.fast_tanh import tanh

    loss, update, batch = make_update(n_robots, team_steps, envs)
    state = {k: v.clone() for k, v in loss.state_dict().items()}
    fitted = batch.clone()
    update.step(fitted, fit_critics=False)  # the critics' targets
    x = torch.randn(256, 32, 43) * 2

    def elementwise() -> float:
        reps = 20
        t0 = time.perf_counter()
        for _ in range(reps):
            tanh(x)
        return (time.perf_counter() - t0) / reps / x.numel() * 1e9

    def critic_fit() -> float:
        loss.load_state_dict(state)
        return _timed(lambda: update.fit_critics(fitted))

    def one_update() -> float:
        loss.load_state_dict(state)
        td = batch.clone()
        return _timed(lambda: update.step(td))

    runs: dict[str, dict[str, list[float]]] = {}
    load_before = os.getloadavg()
    for name, fn in (("elementwise_ns", elementwise), ("critic_fit_s", critic_fit), ("update_s", one_update)):
        runs[name] = {"fast": [], "aten": []}
        for k in range(repeats + 1):
            a, b = _pair(fn, kernel_first=k % 2 == 0)
            if k:  # the first pair warms up allocators, numba and autograd
                runs[name]["fast"].append(a)
                runs[name]["aten"].append(b)
    y = torch.empty_like(x)
    t0 = time.perf_counter()
    for _ in range(20):
        torch.mul(x, x, out=y)
    mul_ns = (time.perf_counter() - t0) / 20 / x.numel() * 1e9
    res = {name: {kind: statistics.median(v) for kind, v in r.items()} for name, r in runs.items()}
    res.update({
        "runs": runs, "multiply_ns": mul_ns, "n_robots": n_robots, "team_steps": team_steps,
        "envs": envs, "threads": torch.get_num_threads(), "torch": torch.__version__,
        "loadavg_before": load_before, "loadavg_after": os.getloadavg(),
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform()},
    })
    return res


def main(argv: list[str] | None = None) -> dict:
    """Command line: print the medians and write them as JSON."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--robots", type=int, default=4)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--train-robots", type=int, default=3, help="team size of the end-to-end runs")
    parser.add_argument("--train-pairs", type=int, default=2, help="end-to-end pairs per thread count (0: none)")
    parser.add_argument("--json", default=DEFAULT_JSON, help="write the result to this file")
    args = parser.parse_args(argv)
    res = bench_tanh(args.robots, args.repeats, args.threads)
    if args.train_pairs:  # last: a training run sets torch's thread count for the process
        res["end_to_end"] = bench_end_to_end(args.train_robots, args.train_pairs)
    print(f"tanh, {res['n_robots']} robots, {res['team_steps']} team steps, {res['threads']} thread(s); "
          f"medians of {args.repeats} interleaved pairs")
    print(f"  {'':<22}{'fast_tanh':>12}{'torch.tanh':>12}{'gain':>8}")
    for name, label in (("elementwise_ns", "ns per element"), ("critic_fit_s", "both critic fits (s)"),
                        ("update_s", "one update (s)")):
        fast, aten = res[name]["fast"], res[name]["aten"]
        print(f"  {label:<22}{fast:>12.3f}{aten:>12.3f}{aten / fast:>8.2f}")
    for key, e2e in res.get("end_to_end", {}).items():
        if key.startswith("threads_"):
            label = f"timesteps/s, {key.replace('_', '=')}"
            print(f"  {label:<22}{e2e['fast']:>12.0f}{e2e['aten']:>12.0f}{e2e['fast'] / e2e['aten']:>8.2f}")
    print(f"  a multiply: {res['multiply_ns']:.3f} ns per element; load average before/after "
          f"{res['loadavg_before'][0]:.2f} / {res['loadavg_after'][0]:.2f}")
    if args.json:
        write_result(res, args.json, "bench.bench_tanh", argv)
    return res


if __name__ == "__main__":
    main()
