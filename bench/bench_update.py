"""Wall time of one full CPO+BC update (`CPOUpdate.step`) on a paper-sized batch; not a test.

N_batch counts timesteps of the *team* (paper Table II: 2048): a batch of 2048 timesteps
of 4 robots is 8192 robot-transitions, laid out as ``[envs, T]`` with the robots in the
``agents`` group (``[envs, T, 4]``), exactly what the connav TorchRL env and a TorchRL
collector produce. The networks are those of `connav_rl.models` (lidar Conv1D encoder,
obs dim 90 + 2 + 2 + 6 = 100). The loss has the training defaults (`connav_rl.schema.AlgoConfig`:
GAE, lambda_e = 0.1, per-step cost, cross-fitted dual). One update = advantages and Eq. 11
targets, g and b (and their halves), the KL Fisher-vector product, three CG solves of
``cg_iters`` products in lockstep, the CPO step, the backtracking line search and both
L-BFGS critic fits. The data are synthetic
(random observations, rewards and costs); only their shapes matter for the time, except
for the number of line-search backtracks (the JSON's ``line_search_evaluations``: the step
sizes tried, median over the runs).

Threads: `connav_rl.runlog.set_threads` is called first (numba's OpenMP layer and torch
share libgomp, see there). Other processes share a small machine, so compare medians
taken in one sitting, and quote ``loadavg`` (written to the JSON) with them.

Usage::

    python -m bench.bench_update --threads 1          # 2048 team steps x 4 robots, 7 runs
    python -m bench.bench_update --threads 2 --fisher autograd --json out.json
    python -m bench.bench_update --repeats 1 --profile [--aten-tanh] --json ''   # op shares

Prints the median and every run (seconds) and the median time of each phase, and writes
them as JSON (default ``bench/results_update.json``).
"""

from __future__ import annotations

import argparse
import contextlib
import os
import platform
import statistics
import time

from bench import write_result

DEFAULT_JSON = os.path.join(os.path.dirname(__file__), "results_update.json")


def make_batch(cfg, actor, team_steps: int, envs: int, seed: int = 0):
    """A synthetic rollout ``[envs, team_steps // envs]`` in the connav layout."""
    import torch
    from tensordict import TensorDict

    g = torch.Generator().manual_seed(seed)
    n, d = cfg.n_robots, cfg.obs_dim
    t = team_steps // envs
    obs = torch.rand(envs, t + 1, n, d, generator=g)
    done = torch.rand(envs, t, 1, generator=g) < 1.0 / 150.0  # episodes of ~15 s
    td = TensorDict({
        "agents": TensorDict({"observation": obs[:, :-1],
                              "expert_action": 0.5 * torch.randn(envs, t, n, 2, generator=g)},
                             [envs, t, n]),
        "episode_length": torch.randint(0, 300, (envs, t, 1), generator=g).float(),
        "next": TensorDict({
            "agents": TensorDict({"observation": obs[:, 1:],
                                  "reward": torch.randn(envs, t, n, 1, generator=g)},
                                 [envs, t, n]),
            "cost": (torch.rand(envs, t, 1, generator=g) < 0.05).float(),
            "done": done, "terminated": done.clone(),
        }, [envs, t]),
    }, [envs, t])
    with torch.no_grad():
        actor(td)
    return td


def make_update(n_robots: int = 4, team_steps: int = 2048, envs: int = 16, seed: int = 0, **algo):
    """Fresh networks of ``seed``, their CPO+BC loss and update, and a `make_batch` batch for them.

    Args:
        n_robots: robots per team.
        team_steps: N_batch of the batch.
        envs: parallel envs of the batch.
        seed: torch's seed for the networks and the data's.
        **algo: `connav_rl.schema.AlgoConfig` fields; the training defaults otherwise
            (``conf/algo/cpo_bc.yaml``).

    Returns:
        ``(loss, update, batch)``: the `CPOLoss`, its `CPOUpdate` and the batch.
    """
    import torch

    from connav_env.config import EnvConfig
    from connav_rl.models import make_actor, make_critic
    from connav_rl.objectives import CONNAV_KEYS, CPOLoss, CPOUpdate
    from connav_rl.schema import AlgoConfig

    torch.manual_seed(seed)
    cfg = EnvConfig(n_robots=n_robots)
    actor = make_actor(cfg)
    config = AlgoConfig(**algo)
    loss = CPOLoss.from_config(actor, make_critic(cfg, "state_value"), make_critic(cfg, "cost_value"), config)
    loss.set_keys(**CONNAV_KEYS)
    return loss, CPOUpdate.from_config(loss, config), make_batch(cfg, actor, team_steps, envs, seed)


MATRIX_OPS = ("aten::mm", "aten::addmm", "aten::bmm", "aten::convolution_backward",
              "aten::mkldnn_convolution")
"""The profiler's names of the matrix products and convolutions."""
TANH_OPS = ("aten::tanh", "_Tanh", "aten::tanh_backward")
"""The profiler's names of the nets' tanh (ATen's, the `connav_rl.fast_tanh` kernel) and its derivative."""


def profile_shares(run) -> dict[str, float]:
    """Self CPU time of one ``run()`` (an update) by torch's profiler: total, matrix products, tanh.

    Returns:
        ``total_s``, ``matrix_products_s`` / ``_share`` (`MATRIX_OPS`) and ``tanh_s`` /
        ``_share`` (`TANH_OPS`).
    """
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU]) as prof:
        run()
    self_s = {e.key: e.self_cpu_time_total / 1e6 for e in prof.key_averages()}
    total = sum(self_s.values())
    out = {"total_s": total}
    for name, ops in (("matrix_products", MATRIX_OPS), ("tanh", TANH_OPS)):
        out[f"{name}_s"] = sum(self_s.get(op, 0.0) for op in ops)
        out[f"{name}_share"] = out[f"{name}_s"] / total
    return out


def count_flops(run, update, state: dict) -> tuple[float, dict[str, float]]:
    """Floating-point operations of one ``run()`` (an update), by torch's FLOP counter.

    Counts the matrix products and convolutions (forward and backward), which are nearly
    all of an update's arithmetic; the networks are reset to ``state`` first.

    Returns:
        The total and the FLOPs of each phase of `CPOUpdate.step` (``time_*`` names).
    """
    from torch.utils.flop_counter import FlopCounterMode

    update.loss.load_state_dict(state)
    marks: list[tuple[str, float]] = []
    with FlopCounterMode(display=False) as counter:
        update.phase_hook = lambda name: marks.append((name, float(counter.get_total_flops())))
        try:
            run()
        finally:
            update.phase_hook = None
    per_phase, last = {}, 0.0
    for name, total in marks:
        per_phase[name], last = total - last, total
    return float(counter.get_total_flops()), per_phase


def matmul_gflops(n: int = 1024, repeats: int = 9) -> float:
    """This machine's float32 matrix-product speed on torch's current threads (GFLOP/s, median)."""
    import torch

    a, b = torch.randn(n, n), torch.randn(n, n)
    a @ b
    speeds = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        a @ b
        speeds.append(2 * n**3 / (time.perf_counter() - t0) / 1e9)
    return statistics.median(speeds)


def bench_update(team_steps: int = 2048, n_robots: int = 4, envs: int = 16, repeats: int = 7,
                 cg_iters: int = 10, fvp_subsample: int = 5, critic_iters: int = 20,
                 threads: int = 1, seed: int = 0, fisher: str = "auto", profile: bool = False) -> dict:
    """Median wall time of `CPOUpdate.step` (seconds) and of each of its phases.

    Args:
        team_steps: N_batch, timesteps of the team.
        n_robots: robots per team (the batch holds ``team_steps * n_robots`` transitions).
        envs: parallel envs the batch is split into (``T = team_steps // envs``).
        repeats: timed runs after one warm-up run.
        cg_iters: CG iterations per solve.
        fvp_subsample: Fisher-vector product on every k-th team timestep.
        critic_iters: L-BFGS iterations per critic fit.
        threads: torch intra-op threads (set with `connav_rl.runlog.set_threads`).
        seed: data and network seed.
        fisher: `CPOUpdateConfig.fisher` (``auto``, ``layerwise``, ``analytic``, ``autograd``).
        profile: also profile one update (`profile_shares`, the result's ``profile``).

    Returns:
        A dict with ``median_s``, ``runs_s``, ``phases_s`` (medians), the Fisher product
        used, the settings and the machine's load average.
    """
    from connav_rl.runlog import set_threads

    set_threads(threads)  # before torch work: numba's OpenMP layer resets torch's threads
    import torch

    loss, update, batch = make_update(n_robots, team_steps, envs, seed, cg_iters=cg_iters,
                                      fvp_subsample=fvp_subsample, critic_iters=critic_iters,
                                      fisher=fisher)
    state = {k: v.clone() for k, v in loss.state_dict().items()}
    runs, phases, backtracks = [], [], []
    load_before = os.getloadavg()
    for k in range(repeats + 1):
        loss.load_state_dict(state)  # every run updates the same networks on the same batch
        td = batch.clone()
        t0 = time.perf_counter()
        out = update.step(td)
        dt = time.perf_counter() - t0
        if k:  # the first run warms up allocators and autograd
            runs.append(dt)
            phases.append({key: float(v) for key, v in out.items() if key.startswith("time_")})
            backtracks.append(int(out["backtracks"]))
    if profile:
        loss.load_state_dict(state)
        shares = profile_shares(lambda: update.step(batch.clone()))
    flops, phase_flops = count_flops(lambda: update.step(batch.clone()), update, state)
    peak = matmul_gflops()
    phases_s = {key: statistics.median(p[key] for p in phases) for key in phases[0]}
    return {
        "gflop_per_update": flops / 1e9, "matmul_gflops": peak,
        "arithmetic_bound_s": flops / 1e9 / peak,
        "gflop_per_phase": {k: v / 1e9 for k, v in phase_flops.items()},
        "achieved_gflops": flops / 1e9 / statistics.median(runs),
        "achieved_gflops_per_phase": {k: phase_flops[k] / 1e9 / max(phases_s[k], 1e-9)
                                      for k in phase_flops},
        "team_steps": team_steps, "n_robots": n_robots,
        "robot_transitions": (team_steps // envs) * envs * n_robots, "envs": envs,
        "cg_iters": cg_iters, "fvp_subsample": fvp_subsample, "critic_iters": critic_iters,
        "fisher": fisher, "fisher_used": update.last_fisher,
        "threads": torch.get_num_threads(), "torch": torch.__version__,
        "median_s": statistics.median(runs), "runs_s": runs,
        "phases_s": phases_s,
        "line_search_evaluations": statistics.median(backtracks),
        "loadavg_before": load_before, "loadavg_after": os.getloadavg(),
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform()},
        **({"profile": shares} if profile else {}),
    }


def main(argv: list[str] | None = None) -> dict:
    """Command line: print the timings and write them as JSON."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--team-steps", type=int, default=2048)
    parser.add_argument("--robots", type=int, default=4)
    parser.add_argument("--envs", type=int, default=16)
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--cg-iters", type=int, default=10)
    parser.add_argument("--fvp-subsample", type=int, default=5)
    parser.add_argument("--critic-iters", type=int, default=20)
    parser.add_argument("--fisher", default="auto",
                        choices=["auto", "layerwise", "analytic", "autograd"])
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--profile", action="store_true",
                        help="also profile one update: the self CPU time of matrix products and tanh")
    parser.add_argument("--aten-tanh", action="store_true",
                        help="the nets' tanh by torch.tanh (connav_rl.fast_tanh.aten_tanh), for comparison")
    parser.add_argument("--json", default=DEFAULT_JSON, help="write the result to this file")
    args = parser.parse_args(argv)
    from connav_rl.fast_tanh import aten_tanh

    with aten_tanh() if args.aten_tanh else contextlib.nullcontext():
        res = bench_update(args.team_steps, args.robots, args.envs, args.repeats, args.cg_iters,
                           args.fvp_subsample, args.critic_iters, args.threads, fisher=args.fisher,
                           profile=args.profile)
    res["aten_tanh"] = args.aten_tanh
    print(f"CPOUpdate.step: {res['team_steps']} team steps x {res['n_robots']} robots = "
          f"{res['robot_transitions']} transitions, CG {res['cg_iters']}, fvp_subsample "
          f"{res['fvp_subsample']} ({res['fisher_used']} Fisher), L-BFGS "
          f"{res['critic_iters']}, {res['threads']} threads")
    print(f"  median {res['median_s']:.3f} s   runs " +
          " ".join(f"{t:.3f}" for t in res["runs_s"]))
    print(f"  {res['gflop_per_update']:.1f} GFLOP per update (matrix products and convolutions); "
          f"float32 matmul here {res['matmul_gflops']:.0f} GFLOP/s on {res['threads']} thread(s): "
          f"arithmetic alone needs >= {res['arithmetic_bound_s']:.2f} s")
    print("  phases (median s): " + ", ".join(
        f"{k[5:]} {v:.3f}" for k, v in res["phases_s"].items()))
    print("  phases (GFLOP, achieved GFLOP/s): " + ", ".join(
        f"{k[5:]} {v:.1f} ({res['achieved_gflops_per_phase'][k]:.0f})"
        for k, v in res["gflop_per_phase"].items()))
    print(f"  achieved {res['achieved_gflops']:.0f} GFLOP/s over the whole update")
    if "profile" in res:
        prof = res["profile"]
        print(f"  profile of one update: {prof['total_s']:.2f} s self CPU, matrix products "
              f"{prof['matrix_products_share']:.0%}, tanh {prof['tanh_share']:.0%}")
    print(f"  load average before/after: {res['loadavg_before'][0]:.2f} / "
          f"{res['loadavg_after'][0]:.2f}")
    if args.json:
        write_result(res, args.json, "bench.bench_update", argv)
    return res


if __name__ == "__main__":
    main()
