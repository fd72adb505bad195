"""Figures and tables of the paper's section IV-A from the project's own runs: ``python -m connav_rl.plots``.

Subcommands (``python -m connav_rl.plots <subcommand> --help`` for the options):

* ``curves RUN...``: learning curves like Fig. 5a (average episode reward) and Fig. 5b
  (constraint value, with the threshold d = ``algo.cost_limit`` as a black dashed line)
  against team timesteps: runs grouped by algorithm (and team size when several are
  given), each run smoothed by a trailing moving average, then the mean and a +- one
  standard deviation band over seeds. A RUN is a run directory of
  ``python -m connav_rl.train`` (``config.yaml`` + ``metrics.jsonl``) or a folder
  holding such directories at any depth.
* ``lambda2 CHECKPOINT...``: the algebraic connectivity lambda2 over one episode of each
  policy on the same unseen map, like Fig. 5c (simulated here; the paper's is a
  real-robot run), with the connectivity threshold dashed: the graph is connected
  exactly when lambda2 > 0 (`connav_env.graph`).
* ``table EVAL...``: the results table from evaluation JSONs of
  ``python -m connav_rl.evaluate`` (one per run): a row per algorithm, a column group
  per team size (success rate, connectivity rate, travel time, and the rate of episodes
  that did both, which the paper does not report), mean +- std over seeds,
  each row followed by the paper's Table III numbers, then reference rows
  (``expert``, ``scripted``, ``lambda2``). Printed, written to ``--out``, or put between the
  ``<!-- results-table:begin -->`` / ``<!-- results-table:end -->`` markers of
  ``--into`` (e.g. ``docs/RESULTS.md``; ``--marker NAME`` picks other markers, for a
  second table such as that of the validation-selected policies).
* ``validation RUN...``: the runs' validation curves (``validation.jsonl``, written by
  the trainer): success, connectivity and connected-success rates of the deterministic
  policy on the held-out validation maps against team timesteps, mean and +- one std
  band over seeds per algorithm, unsmoothed.
* ``gif CHECKPOINT``: one episode of a policy on an unseen map as an animated GIF
  (`connav_env.render`).

The std over seeds is the population standard deviation (numpy's default, ddof = 0).
Every error is one line on stderr and exit status 1.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from connav_rl.figures import plot_curves, plot_lambda2, plot_validation
from connav_rl.reporting import (
    MARKER,
    PlotError,
    Run,
    algo_label,
    band_end_note,
    cost_thresholds,
    cost_units,
    curve_groups,
    drop_continued,
    find_run_dirs,
    read_evals,
    read_run,
    read_validation,
    replace_between_markers,
    table_block,
)
from connav_rl.runlog import write_atomic


class _Parser(argparse.ArgumentParser):
    """argparse that reports a usage error in one line."""

    def error(self, message: str):
        sys.exit(f"error: {self.prog}: {message} (see --help)")


def _parser() -> argparse.ArgumentParser:
    p = _Parser(prog="python -m connav_rl.plots", description=__doc__.split("\n")[0])
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)

    c = sub.add_parser("curves", help="learning curves (Fig. 5a reward, 5b constraint value)")
    c.add_argument("runs", nargs="+", help="run directories, or folders holding them")
    c.add_argument("--n-robots", type=int, default=None, help="only runs of this team size")
    c.add_argument("--algos", nargs="+", default=None, help="only these algos (default: all)")
    c.add_argument("--reward-key", default="train/episode_reward")
    c.add_argument("--cost-key", default="train/J_c",
                   help="constraint value column (default train/J_c, the estimate the CPO step uses; "
                        "train/episode_cost is the mean cost of the episodes that ended)")
    c.add_argument("--smooth", type=int, default=10, help="moving-average window in updates (default 10)")
    c.add_argument("--out-reward", default="fig5a_reward.png")
    c.add_argument("--out-cost", default="fig5b_constraint.png")

    for name, helptext in (("lambda2", "lambda2 over one episode of each policy (Fig. 5c)"),
                           ("gif", "one episode of a policy as an animated GIF")):
        s = sub.add_parser(name, help=helptext)
        s.add_argument("checkpoints", nargs="+" if name == "lambda2" else 1,
                       help="run directory, checkpoint.pt, policy.pt, shipped, expert, scripted or lambda2")
        s.add_argument("--n-robots", type=int, default=None, help="team size (default: the run's)")
        s.add_argument("--map-index", type=int, default=0, help="map K of the range (default 0)")
        s.add_argument("--map-seed", type=int, default=None,
                       help="first seed of a fresh map range (default: the test split)")
        s.add_argument("--max-cycles", type=int, default=None, help="episode length (default: the run's)")
        if name == "lambda2":
            s.add_argument("--labels", nargs="+", default=None, help="legend labels (default: the algos)")
            s.add_argument("--out", default="fig5c_lambda2.png")
        else:
            s.add_argument("--out", default="episode.gif")
            s.add_argument("--fps", type=float, default=10.0)
            s.add_argument("--size", type=int, default=512, help="frame side in pixels")

    t = sub.add_parser("table", help="results table (Table III layout) from evaluation JSONs")
    t.add_argument("evals", nargs="+", help="evaluation JSONs of python -m connav_rl.evaluate")
    t.add_argument("--sizes", type=int, nargs="+", default=None, help="team sizes (default 3 4 5 + found)")
    dest = t.add_mutually_exclusive_group()
    dest.add_argument("--out", default=None, help="write the table to this file")
    dest.add_argument("--into", default=None,
                      help=f"replace the text between the <!-- {MARKER}:begin/end --> markers of this file")
    t.add_argument("--marker", default=MARKER, help=f"the markers' name for --into (default {MARKER})")
    t.add_argument("--caption", default=None, help="a sentence put before the table's note")

    v = sub.add_parser("validation", help="validation curves (validation.jsonl) of runs")
    v.add_argument("runs", nargs="+", help="run directories, or folders holding them")
    v.add_argument("--n-robots", type=int, default=None, help="only runs of this team size")
    v.add_argument("--algos", nargs="+", default=None, help="only these algos (default: all)")
    v.add_argument("--out", default="validation.png")
    return p


def _select_runs(args, read=read_run) -> list[Run]:
    runs = drop_continued([read(d) for d in find_run_dirs(args.runs)])
    if args.n_robots is not None:
        runs = [r for r in runs if r.n_robots == args.n_robots]
    if args.algos:
        runs = [r for r in runs if r.algo in args.algos]
    if not runs:
        raise PlotError("no run left after --n-robots / --algos")
    return runs


def _note_band_ends(runs: list[Run]) -> None:
    """Name on stderr, once per seed band, the run that cuts the band short (`band_end_note`)."""
    for members in curve_groups(runs).values():
        if (note := band_end_note(members)) is not None:
            print(note, file=sys.stderr)


def _cmd_curves(args) -> list[Path]:
    if args.smooth < 1:
        raise PlotError(f"--smooth must be >= 1, got {args.smooth}")
    runs = _select_runs(args)
    _note_band_ends(runs)
    a = plot_curves(runs, args.reward_key, args.out_reward, "average episode reward", args.smooth)
    units = {r.path: cost_units(r) for r in runs}
    unit = "step" if "step" in units.values() else "episode"
    same = [r for r in runs if units[r.path] == unit]  # J_c per step and per episode do not mix
    for r in runs:
        if units[r.path] != unit:
            print(f"left out of {args.out_cost}: {r.path} (J_c per {units[r.path]}, not per {unit})")
    b = plot_curves(same, args.cost_key, args.out_cost, f"constraint value $J_c$ (per {unit})", args.smooth,
                    thresholds=cost_thresholds(same))
    print(f"wrote {a} ({len(runs)} runs) and {b} ({len(same)} runs)")
    return [a, b]


def _episode_options(args) -> dict:
    if args.map_index < 0:
        raise PlotError(f"--map-index must be >= 0, got {args.map_index}")
    from connav_env.maps import N_SPLIT_MAPS

    if args.map_seed is None and args.map_index >= N_SPLIT_MAPS:
        raise PlotError(f"--map-index must be < {N_SPLIT_MAPS} on the test split, got {args.map_index}")
    if args.map_seed is not None and args.map_seed < 0:
        raise PlotError(f"--map-seed must be >= 0, got {args.map_seed}")
    if args.max_cycles is not None and args.max_cycles < 1:
        raise PlotError(f"--max-cycles must be >= 1, got {args.max_cycles}")
    opts = {"map_index": args.map_index, "split": "test", "map_seed": args.map_seed}
    return opts


def _load_policies(args) -> list:
    from connav_rl.policies import load_policy, locate

    found = [locate(c, args.n_robots) for c in args.checkpoints]  # bad names fail before torch loads
    from connav_rl.runlog import set_threads

    set_threads(1)
    return [load_policy(f) for f in found]


def _cmd_lambda2(args) -> Path:
    from connav_rl.policy_eval import env_kwargs_for, record_episode

    opts = _episode_options(args)
    if args.labels is not None and len(args.labels) != len(args.checkpoints):
        raise PlotError(f"--labels: {len(args.labels)} labels for {len(args.checkpoints)} checkpoints")
    policies = _load_policies(args)
    sizes = {p.n_robots for p in policies}
    if len(sizes) > 1:
        raise PlotError(f"the policies drive different team sizes ({sorted(sizes)}); compare one team size")
    episodes = [record_episode(p, **opts, **env_kwargs_for(p, args.max_cycles)) for p in policies]
    labels = args.labels or [algo_label(p.info["algo"] or p.info["checkpoint"]) for p in policies]
    title = f"{policies[0].n_robots} robots, unseen map seed {episodes[0]['map_seed']}"
    out = plot_lambda2(episodes, labels, args.out, title)
    for label, e in zip(labels, episodes):
        print(f"{label}: {e['outcome']} after {e['steps']} steps, connected throughout: {bool(e['connected'].all())}")
    print(f"wrote {out}")
    return out


def _cmd_gif(args) -> Path:
    from connav_rl.policy_eval import env_kwargs_for, episode_line, save_episode_gif

    opts = _episode_options(args)
    if args.size < 64:
        raise PlotError(f"--size must be >= 64, got {args.size}")
    if not args.fps > 0:
        raise PlotError(f"--fps must be > 0, got {args.fps}")
    (policy,) = _load_policies(args)
    episode = save_episode_gif(policy, args.out, fps=args.fps, size=args.size, **opts,
                               **env_kwargs_for(policy, args.max_cycles))
    print(f"{episode_line(episode)}; wrote {args.out} ({len(episode['frames'])} frames)")
    return Path(args.out)


def _cmd_validation(args) -> Path:
    dirs = find_run_dirs(args.runs)
    missing = [d for d in dirs if not (d / "validation.jsonl").is_file()]
    if missing and len(missing) < len(dirs):  # e.g. runs made before validation existed
        print(f"skipped {len(missing)} runs without validation.jsonl: {', '.join(map(str, missing))}",
              file=sys.stderr)
        args.runs = [d for d in dirs if d not in missing]
    runs = _select_runs(args, read_validation)
    _note_band_ends(runs)
    out = plot_validation(runs, args.out)
    print(f"wrote {out}")
    return out


def _cmd_table(args) -> str:
    block = table_block(read_evals(args.evals), args.sizes)
    if args.caption:
        table, note = block.rstrip("\n").rsplit("\n", 1)
        block = f"{table}\n{args.caption.strip()} {note}\n"
    if args.into:
        path = Path(args.into)
        if not path.is_file():
            raise PlotError(f"--into: no such file {path}")
        write_atomic(path, replace_between_markers(path.read_text(), block, args.marker))
        print(f"updated the table in {path}")
    elif args.out:
        write_atomic(args.out, block)
        print(f"wrote {args.out}")
    else:
        print(block, end="")
    return block


COMMANDS = {"curves": _cmd_curves, "lambda2": _cmd_lambda2, "gif": _cmd_gif, "table": _cmd_table,
            "validation": _cmd_validation}


def main(argv: Sequence[str] | None = None):
    """Command-line entry point (see the module docstring); returns the subcommand's result."""
    from connav_rl.schema import ConfigError

    args = _parser().parse_args(argv)
    try:
        return COMMANDS[args.command](args)
    except (PlotError, ConfigError) as err:
        sys.exit(f"error: {err}")


if __name__ == "__main__":
    main(sys.argv[1:])
