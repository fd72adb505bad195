"""Gain study of the lambda2-gradient controller on the *validation* maps (never the test maps).

Usage (repository root)::

    python experiments/diagnostics/lambda2_gains.py

plays `connav_env.controllers.lambda2_controller` with every pair of ``gain`` (the size of
the connectivity term, m^2/s) and ``epsilon`` (the lambda2 threshold of its
``csch^2(lambda2 - epsilon)`` gain) on a grid, for 3, 4 and 5 robots, one deterministic
episode on each of the 100 validation maps (seeds 200000-200099, those of the trainer's
model selection; a range that meets the test maps, seeds 100000-100099, is refused). The
other parameters keep their defaults. ``gain = 0`` (no connectivity term: `go_to_goal`
without its cohesion) is played once, as the navigation-only end of the trade-off.

It writes ``results/diagnostics/lambda2_gains.json`` (every setting's success,
connectivity, connected-success, collision and timeout rates and travel time per team
size, the seeds of the maps that ended in a timeout, and the chosen setting) and
``docs/results/lambda2_gains.png`` (success against connectivity per team size, one line
per epsilon through the gains; connected-success against the gain), and prints one line
per setting. About 4 minutes on 2 cores.

Choice: the setting with the highest connected-success rate (reached the zone and stayed
connected throughout), averaged over the three team sizes and over the setting and its
grid neighbours one step away in gain or epsilon (one map is 0.01, and many settings tie
within a map or two: the average prefers the middle of a plateau to its edge); ties within
0.005 go to the smallest gain. The controller's defaults are that setting (the script says
whether they still are).
"""

from __future__ import annotations

import argparse
import inspect
import json
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
KEYS = ("success_rate", "connectivity_rate", "connected_success_rate", "collision_rate", "timeout_rate",
        "travel_time")
GAINS = (0.0, 0.003, 0.01, 0.03, 0.1, 0.3, 1.0)
EPSILONS = (0.0, 0.1, 0.4)
TEAM_SIZES = (3, 4, 5)
TIE = 0.005


def play(n: int, gain: float, epsilon: float, map_seed: int, n_maps: int) -> dict:
    """One setting on the maps: the metrics and the seeds of the maps that timed out."""
    from connav_env.config import EnvConfig
    from connav_env.controllers import lambda2_controller
    from connav_env.evaluation import evaluate

    cfg = EnvConfig(n_robots=n)
    res = evaluate(lambda o: lambda2_controller(o, cfg, gain=gain, epsilon=epsilon), n_robots=n,
                   map_seed=map_seed, n_maps=n_maps)
    row = {k: (None if isinstance(res[k], float) and np.isnan(res[k]) else res[k]) for k in KEYS}
    row["timeout_maps"] = [e["map_seed"] for e in res["episodes"] if e["outcome"] == "timeout"]
    row["disconnected_maps"] = [e["map_seed"] for e in res["episodes"] if not e["connected"]]
    return row


def choose(settings: list[dict]) -> dict:
    """The chosen setting (see the module docstring)."""
    def mean_cs(s):
        return float(np.mean([s["by_n"][str(n)]["connected_success_rate"] for n in TEAM_SIZES]))

    on = {(s["gain"], s["epsilon"]): s for s in settings if s["gain"] > 0}
    gains, epsilons = sorted({g for g, _ in on}), sorted({e for _, e in on})

    def smoothed(s):  # the setting and its neighbours one grid step away in gain or epsilon
        i, j = gains.index(s["gain"]), epsilons.index(s["epsilon"])
        near = [(i, j), (i - 1, j), (i + 1, j), (i, j - 1), (i, j + 1)]
        return float(np.mean([mean_cs(on[gains[a], epsilons[b]]) for a, b in near
                              if 0 <= a < len(gains) and 0 <= b < len(epsilons)]))

    scored = [(smoothed(s), s) for s in on.values()]
    best = max(score for score, _ in scored)
    tied = [s for score, s in scored if score >= best - TIE]
    return sorted(tied, key=lambda s: (s["gain"], s["epsilon"]))[0]


def plot(settings: list[dict], chosen: dict, out: Path) -> None:
    """Success vs connectivity per team size (a line per epsilon), connected-success vs gain."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(16, 4.2))
    axes = fig.subplots(1, len(TEAM_SIZES) + 1)
    colours = dict(zip(EPSILONS, ("tab:blue", "tab:orange", "tab:green")))
    off = next(s for s in settings if s["gain"] == 0)
    for ax, n in zip(axes, TEAM_SIZES):
        key = str(n)
        for eps in EPSILONS:
            line = [off] + [s for s in settings if s["epsilon"] == eps and s["gain"] > 0]
            x = [s["by_n"][key]["connectivity_rate"] for s in line]
            y = [s["by_n"][key]["success_rate"] for s in line]
            ax.plot(x, y, "o-", color=colours[eps], label=f"epsilon = {eps:g}", alpha=0.8)
            if eps == EPSILONS[0]:
                for s, xi, yi in zip(line, x, y):
                    ax.annotate(f"{s['gain']:g}", (xi, yi), textcoords="offset points", xytext=(4, -10),
                                fontsize=7)
        c = chosen["by_n"][key]
        ax.plot([c["connectivity_rate"]], [c["success_rate"]], "*", color="k", markersize=14,
                label="chosen", zorder=5)
        ax.axvline(0.97, color="grey", ls=":", lw=1)
        ax.axhline(0.90, color="grey", ls=":", lw=1)
        ax.set_title(f"N = {n} (validation maps)")
        ax.set_xlabel("connectivity rate")
        ax.set_ylabel("success rate")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8, loc="lower left", title="labels: gain (m^2/s)", title_fontsize=7)
    ax = axes[-1]
    floor = min(s["gain"] for s in settings if s["gain"] > 0) / 3  # where gain 0 is drawn on a log axis
    for n, marker in zip(TEAM_SIZES, "osd"):
        for eps in EPSILONS:
            line = [off] + [s for s in settings if s["epsilon"] == eps and s["gain"] > 0]
            ax.plot([s["gain"] or floor for s in line],
                    [s["by_n"][str(n)]["connected_success_rate"] for s in line], marker=marker, ls="-",
                    color=colours[eps], alpha=0.7, label=f"N = {n}" if eps == EPSILONS[0] else None)
    ax.set_xscale("log")
    ax.set_xlabel(f"gain (m^2/s; gain 0 drawn at {floor:.0e})")
    ax.set_ylabel("success & connected rate")
    ax.set_title("connected success (colour: epsilon)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.suptitle("lambda2-gradient controller: gain study on 100 validation maps (seeds "
                 f"{settings[0]['map_seed']}-{settings[0]['map_seed'] + settings[0]['n_maps'] - 1}); dotted: "
                 "the targets (connectivity 0.97, success 0.90)", fontsize=10)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)


def main(argv: list[str] | None = None) -> dict:
    """Command line (see the module docstring); returns the JSON document."""
    from connav_env.controllers import lambda2_controller
    from connav_env.maps import N_SPLIT_MAPS, TEST_SEED0

    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--map-seed", type=int, default=200_000, help="first validation map seed (default 200000)")
    p.add_argument("--n-maps", type=int, default=100, help="maps (default 100)")
    p.add_argument("--out-json", default=str(ROOT / "results/diagnostics/lambda2_gains.json"))
    p.add_argument("--out-png", default=str(ROOT / "docs/results/lambda2_gains.png"))
    args = p.parse_args(argv)
    if args.n_maps < 1:
        p.error(f"--n-maps must be >= 1, got {args.n_maps}")
    if args.map_seed < TEST_SEED0 + N_SPLIT_MAPS and args.map_seed + args.n_maps > TEST_SEED0:
        p.error(f"--map-seed {args.map_seed} --n-maps {args.n_maps} meets the test maps "
                f"(seeds {TEST_SEED0}-{TEST_SEED0 + N_SPLIT_MAPS - 1}): tune on validation maps only")

    settings = []
    grid = [(0.0, EPSILONS[1])] + [(g, e) for e in EPSILONS for g in GAINS if g > 0]
    for gain, eps in grid:
        t0 = time.perf_counter()
        by_n = {str(n): play(n, gain, eps, args.map_seed, args.n_maps) for n in TEAM_SIZES}
        s = {"gain": gain, "epsilon": eps, "map_seed": args.map_seed, "n_maps": args.n_maps, "by_n": by_n}
        settings.append(s)
        cells = "  ".join(f"N={n}: {by_n[str(n)]['success_rate']:.2f}/{by_n[str(n)]['connectivity_rate']:.2f}"
                          f"/{by_n[str(n)]['connected_success_rate']:.2f}" for n in TEAM_SIZES)
        print(f"gain {gain:<6g} epsilon {eps:<4g} success/connectivity/both {cells}  "
              f"[{time.perf_counter() - t0:.0f} s]", flush=True)
    chosen = choose(settings)
    defaults = {k: v.default for k, v in inspect.signature(lambda2_controller).parameters.items()
                if k in ("gain", "epsilon")}
    doc = {
        "what": "lambda2_controller gain study on validation maps (experiments/diagnostics/lambda2_gains.py)",
        "command": "python experiments/diagnostics/lambda2_gains.py",
        "maps": {"map_seed": args.map_seed, "n_maps": args.n_maps},
        "team_sizes": list(TEAM_SIZES),
        "rule": "highest connected-success rate averaged over the team sizes and over the setting and "
                f"its grid neighbours (one step in gain or epsilon); ties within {TIE} -> smallest gain",
        "chosen": {"gain": chosen["gain"], "epsilon": chosen["epsilon"]},
        "controller_defaults": defaults,
        "defaults_are_chosen": defaults == {"gain": chosen["gain"], "epsilon": chosen["epsilon"]},
        "settings": settings,
    }
    out = Path(args.out_json)
    out.write_text(json.dumps(doc, indent=1) + "\n")
    plot(settings, chosen, Path(args.out_png))
    print(f"chosen: gain {chosen['gain']:g}, epsilon {chosen['epsilon']:g} (controller defaults "
          f"{defaults}{'' if doc['defaults_are_chosen'] else ': NOT the chosen setting'})")
    print(f"wrote {out} and {args.out_png}")
    return doc


if __name__ == "__main__":
    main()
