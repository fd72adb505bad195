"""Reading training runs and evaluation JSONs, and the results table (no matplotlib).

* Runs: `find_run_dirs`, `read_run` (``config.yaml`` + ``metrics.jsonl`` of
  ``python -m connav_rl.train``), `read_validation` (its ``validation.jsonl``),
  `drop_continued`, `group_runs` (`curve_groups` splits them by threshold d), and the
  curves' numbers `series`, `smooth`, `seed_band`.
* Evaluations: `read_evals` (JSONs of ``python -m connav_rl.evaluate``), `aggregate`
  (mean +- std over seeds per algorithm and team size), `format_table` and `table_block`
  (the markdown table beside the paper's Table III), `replace_between_markers`.

The std over seeds is the population standard deviation (numpy's default, ddof = 0).
`connav_rl.figures` draws the figures from these; ``python -m connav_rl.plots`` is the
command line.
"""

from __future__ import annotations

import json
import math
import sys
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

ALGO_NAMES = {"cpo": "CPO", "trpo_bc": "TRPO+BC", "cpo_bc": "CPO+BC", "trpo": "TRPO",
              "trpo_lag_bc": "TRPO-Lagrangian+BC",
              "expert": "expert on every robot", "scripted": "scripted go-to-goal",
              "lambda2": "lambda2 controller"}
"""Display names of the ``algo`` values found in run configs and evaluation JSONs."""

ALGO_ORDER = ("cpo", "trpo_bc", "cpo_bc")
"""Row and legend order of the paper's approaches; other algorithms follow, then `REFERENCE_ALGOS`."""

REFERENCE_ALGOS = ("expert", "scripted", "lambda2")
"""Evaluations shown as reference rows (no paper numbers, no training seeds), last and in this order."""

TABLE_METRICS = (("success_rate", "success"), ("connectivity_rate", "connectivity"),
                 ("travel_time", "travel time (s)"), ("connected_success_rate", "success & connected"))
"""(JSON key, column title) of the table's metrics: the paper's three in its order, then the
rate of episodes that did both (not in the paper: its cells are blank there)."""

PAPER_METRICS = 3
"""The first `TABLE_METRICS` are the paper's; an evaluation JSON must have them."""

PAPER_TABLE3 = {
    "cpo": {3: (0.05, 0.97, 16.68), 4: (0.02, 0.98, 14.732), 5: (0.03, 0.97, 10.307)},
    "trpo_bc": {3: (0.9, 0.3, 7.853), 4: (0.95, 0.13, 9.564), 5: (0.95, 0.07, 11.421)},
    "cpo_bc": {3: (0.87, 0.73, 7.28), 4: (0.88, 0.77, 8.697), 5: (0.82, 0.71, 9.163)},
}
"""Table III of the paper: algo -> team size -> (success rate, connectivity rate, travel time s),
on 100 unseen maps, averaged over 5 seeds."""

TABLE_SIZES = (3, 4, 5)
"""Team sizes of the paper's table; sizes found in the evaluations are added."""

MARKER = "results-table"
"""Name of the markers that `table --into` writes between."""


class PlotError(ValueError):
    """Bad input to a plot command; the message says which."""


# ----------------------------------------------------------------------------- training runs


@dataclass
class Run:
    """One training run's curves and the options that group it.

    Attributes:
        path: the run directory.
        algo: ``algo.name``.
        n_robots: team size.
        seed: training seed.
        cost_limit: the constraint threshold d (``algo.cost_limit``).
        constrained: whether the run optimised under the constraint.
        rows: the rows of ``metrics.jsonl``.
        first_row: the first row of ``metrics.jsonl`` (a continuation resumed into another
            directory starts with the same row as the run it continues; `drop_continued`).
    """

    path: Path
    algo: str
    n_robots: int
    seed: int
    cost_limit: float
    constrained: bool
    rows: list[dict]
    first_row: dict | None = None


def find_run_dirs(paths: Iterable[str | Path]) -> list[Path]:
    """Run directories named by `paths`: each one itself, or those below it (sorted, unique).

    Raises:
        PlotError: a path does not exist or holds no run directory.
    """
    found: list[Path] = []
    for p in map(Path, paths):
        if not p.exists():
            raise PlotError(f"no such run directory: {p}")
        if (p / "metrics.jsonl").is_file():
            hits = [p]
        else:
            hits = sorted(m.parent for m in p.rglob("metrics.jsonl"))
        if not hits:
            raise PlotError(f"{p} holds no run directory (metrics.jsonl of python -m connav_rl.train)")
        found += [h for h in hits if h not in found]
    return found


def read_run(path: str | Path) -> Run:
    """Read a run directory's ``config.yaml`` and ``metrics.jsonl``.

    A last row without its newline (a run killed, or still running, while it wrote the row)
    is left out (`connav_rl.runlog.read_rows`).

    Raises:
        PlotError: a file is missing or unreadable.
    """
    from omegaconf import OmegaConf

    from connav_rl.runlog import read_rows

    path = Path(path)
    cfg_path, metrics_path = path / "config.yaml", path / "metrics.jsonl"
    for f in (cfg_path, metrics_path):
        if not f.is_file():
            raise PlotError(f"{path} is not a run directory: {f.name} is missing")
    cfg = OmegaConf.to_container(OmegaConf.load(cfg_path), resolve=True)
    algo = cfg.get("algo") or {}
    try:
        rows = read_rows(metrics_path)
        return Run(path, str(algo["name"]), int(cfg["n_robots"]), int(cfg.get("seed", 0)),
                   float(algo.get("cost_limit", 0.1)), bool(algo.get("constrained", True)), rows,
                   rows[0] if rows else None)
    except (KeyError, TypeError, ValueError) as err:
        raise PlotError(f"{path}: unreadable run ({type(err).__name__}: {err})") from err


def read_validation(path: str | Path) -> Run:
    """A run whose rows are its ``validation.jsonl`` (one per validation) instead of its metrics.

    Raises:
        PlotError: the run is unreadable or has no ``validation.jsonl``.
    """
    run = read_run(path)
    file = run.path / "validation.jsonl"
    if not file.is_file():
        raise PlotError(f"{run.path}: no validation.jsonl (a run made before validation, or with "
                        f"validation.every=0)")
    from connav_rl.runlog import read_rows

    try:
        rows = read_rows(file)
    except ValueError as err:
        raise PlotError(f"{run.path}: unreadable validation rows ({err})") from err
    return Run(run.path, run.algo, run.n_robots, run.seed, run.cost_limit, run.constrained, rows,
               run.first_row)


def reach(run: Run) -> int:
    """The most frames a run's rows reach (0 for a run without rows)."""
    return max((int(r.get("frames", 0)) for r in run.rows), default=0)


def drop_continued(runs: Sequence[Run]) -> list[Run]:
    """`runs` with each run that another one continues left out (one seed is one run).

    A run resumed into another directory (``hydra.run.dir=``) starts with a copy of the
    rows of the run it continues, so the two share the first metrics row to the last bit
    (its wall time included), besides algo, team size and seed. Of such runs only the one
    that got furthest (most frames) is kept, and a line on stderr says which was left out.
    """
    def origin(run: Run) -> tuple:
        first = str(run.path) if run.first_row is None else json.dumps(run.first_row, sort_keys=True)
        return run.algo, run.n_robots, run.seed, first

    groups: dict[tuple, list[Run]] = {}
    for run in runs:
        groups.setdefault(origin(run), []).append(run)
    kept = []
    for run in runs:
        furthest = max(groups[origin(run)], key=reach)
        if run is furthest:
            kept.append(run)
        else:
            print(f"left out: {run.path} (continued by {furthest.path}, the same run resumed)", file=sys.stderr)
    return kept


def series(rows: Sequence[dict], key: str) -> tuple[np.ndarray, np.ndarray]:
    """``(frames, values)`` of the rows that have a finite `key`."""
    pts = [(r["frames"], r[key]) for r in rows
           if r.get(key) is not None and math.isfinite(r[key]) and r.get("frames") is not None]
    if not pts:
        return np.zeros(0), np.zeros(0)
    x, y = np.array(pts, dtype=np.float64).T
    return x, y


def smooth(values: np.ndarray, window: int) -> np.ndarray:
    """Trailing moving average: point i is the mean of points ``max(0, i - window + 1) .. i``."""
    y = np.asarray(values, dtype=np.float64)
    if window <= 1 or y.size == 0:
        return y.copy()
    csum = np.concatenate([[0.0], np.cumsum(y)])
    hi = np.arange(1, y.size + 1)
    lo = np.maximum(hi - window, 0)
    return (csum[hi] - csum[lo]) / (hi - lo)


def seed_band(runs: Sequence[Run], key: str, window: int = 1) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean and std over runs of a smoothed metric, on the frames all the runs cover.

    Each run's curve is smoothed (`smooth`) and linearly interpolated onto the union of
    the runs' frames inside ``[max of first frames, min of last frames]``.

    Returns:
        ``(frames, mean, std)``; std is the population std (0 for one run).

    Raises:
        PlotError: a run has no value of `key`, or the runs share no frames.
    """
    curves = []
    for run in runs:
        x, y = series(run.rows, key)
        if x.size == 0:
            raise PlotError(f"{run.path}: no {key} in its rows")
        curves.append((x, smooth(y, window)))
    lo, hi = max(c[0][0] for c in curves), min(c[0][-1] for c in curves)
    if lo > hi:
        raise PlotError(f"the runs {', '.join(str(r.path) for r in runs)} share no timesteps")
    grid = np.unique(np.concatenate([c[0] for c in curves]))
    grid = grid[(grid >= lo) & (grid <= hi)]
    values = np.stack([np.interp(grid, x, y) for x, y in curves])
    return grid, values.mean(axis=0), values.std(axis=0)


def band_end_note(runs: Sequence[Run]) -> str | None:
    """A line naming the run that ends a `seed_band` early (None when the runs end together).

    The band covers only the frames every run reaches, so one run still training (or one of
    a smaller budget) cuts its whole group's curve at its own last row.
    """
    ends = {run.path: reach(run) for run in runs}
    shortest, longest = min(ends, key=ends.get), max(ends.values())
    if ends[shortest] >= longest:
        return None
    return (f"note: the band of {len(runs)} runs ends at {ends[shortest]} timesteps, where {shortest} ends "
            f"(the longest reaches {longest}): leave out a run still training")


def group_runs(runs: Sequence[Run]) -> dict[tuple[str, int], list[Run]]:
    """Runs by (algo, n_robots), in `ALGO_ORDER` then name order, seeds sorted."""
    groups: dict[tuple[str, int], list[Run]] = {}
    for run in runs:
        groups.setdefault((run.algo, run.n_robots), []).append(run)
    return {k: sorted(groups[k], key=lambda r: r.seed) for k in sorted(groups, key=_algo_key)}


def curve_groups(runs: Sequence[Run]) -> dict[tuple[str, int, float | None], list[Run]]:
    """`group_runs`, with the constrained groups split by threshold d when the runs hold several.

    Returns:
        ``(algo, n_robots, d)`` -> runs, where d is the members' ``cost_limit`` for a
        constrained group when the constrained runs do not all share one d, else None; in
        `group_runs` order, then by d.
    """
    several = len({r.cost_limit for r in runs if r.constrained}) > 1

    def threshold(run: Run) -> float | None:
        return run.cost_limit if several and run.constrained else None

    out: dict[tuple[str, int, float | None], list[Run]] = {}
    for (algo, n), members in group_runs(runs).items():
        for d in sorted({threshold(r) for r in members}, key=lambda v: (v is not None, v or 0.0)):
            out[(algo, n, d)] = [r for r in members if threshold(r) == d]
    return out


def _algo_key(key) -> tuple:
    algo, *rest = key if isinstance(key, tuple) else (key,)
    if algo in ALGO_ORDER:
        rank = ALGO_ORDER.index(algo)
    else:  # other algorithms, then the reference rows in `REFERENCE_ALGOS` order
        rank = len(ALGO_ORDER) + (1 + REFERENCE_ALGOS.index(algo) if algo in REFERENCE_ALGOS else 0)
    return (rank, algo, *rest)


def algo_label(algo: str) -> str:
    """The paper's name of an algorithm (the raw name when unknown)."""
    return ALGO_NAMES.get(algo, algo)


def cost_thresholds(runs: Sequence[Run]) -> list[float]:
    """The distinct thresholds d of the constrained runs (of all runs when none is constrained)."""
    chosen = [r for r in runs if r.constrained] or list(runs)
    return sorted({r.cost_limit for r in chosen})


def cost_units(run: Run) -> str:
    """The units of a run's ``train/J_c``: its ``algo.cost_units`` (``episode`` before the option existed)."""
    from omegaconf import OmegaConf

    algo = OmegaConf.to_container(OmegaConf.load(run.path / "config.yaml")).get("algo") or {}
    return str(algo.get("cost_units", "episode"))


# ----------------------------------------------------------------------------- results table


@dataclass(frozen=True)
class Cell:
    """Mean and std over seeds of one metric of one (algo, n_robots) group."""

    mean: float
    std: float
    n: int


def read_evals(paths: Iterable[str | Path]) -> list[dict]:
    """Evaluation JSONs of ``python -m connav_rl.evaluate``.

    Raises:
        PlotError: an unreadable file, one without algo / n_robots / metrics, two
            evaluations of the same (algo, n_robots, seed), or evaluations on different maps.
    """
    evals, seen, maps = [], {}, {}
    for path in map(Path, paths):
        try:
            doc = json.loads(path.read_text())
            algo, n = doc["algo"], int(doc["n_robots"])
            _ = [doc[k] for k, _ in TABLE_METRICS[:PAPER_METRICS]]
        except (OSError, ValueError, KeyError, TypeError) as err:
            raise PlotError(f"{path}: not an evaluation JSON of python -m connav_rl.evaluate "
                            f"({type(err).__name__}: {err})") from err
        if algo is None:
            raise PlotError(f"{path}: the evaluated policy has no algo (a policy.pt without its run's "
                            f"config.yaml?)")
        key = (algo, n, doc.get("seed"))
        if key in seen:
            raise PlotError(f"{path} and {seen[key]} both evaluate {algo} with {n} robots, seed {key[2]}")
        seen[key] = path
        where = (doc.get("split"), doc.get("map_seed"), doc.get("n_maps"), doc.get("max_cycles"))
        maps.setdefault(where, path)
        evals.append({**doc, "_path": str(path)})
    if len(maps) > 1:
        (a, pa), (b, pb) = list(maps.items())[:2]
        raise PlotError(f"the evaluations are on different maps: {pa} on {_maps_text(*a)}, "
                        f"{pb} on {_maps_text(*b)}")
    return evals


def _maps_text(split, map_seed, n_maps, max_cycles=None) -> str:
    first = f"seeds {map_seed}-{map_seed + n_maps - 1}" if map_seed is not None and n_maps else "seeds ?"
    steps = f", episodes of at most {max_cycles} steps" if max_cycles else ""
    return f"{n_maps} {split + ' ' if split else 'fresh '}maps ({first}{steps})"


def aggregate(evals: Sequence[dict]) -> dict[tuple[str, int], dict[str, Cell]]:
    """Mean and population std over seeds of every table metric, per (algo, n_robots).

    A travel time is a mean over successful episodes and is null when none succeeded; such
    seeds are left out of that metric's mean (its `Cell.n` says how many remain).
    """
    groups: dict[tuple[str, int], list[dict]] = {}
    for e in evals:
        groups.setdefault((e["algo"], int(e["n_robots"])), []).append(e)
    out = {}
    for key in sorted(groups, key=_algo_key):
        cells = {}
        for metric, _ in TABLE_METRICS:
            vals = np.array([e[metric] for e in groups[key] if e.get(metric) is not None
                             and math.isfinite(e[metric])], dtype=np.float64)
            cells[metric] = (Cell(float(vals.mean()), float(vals.std()), int(vals.size)) if vals.size
                             else Cell(math.nan, math.nan, 0))
        cells["_seeds"] = Cell(float(len(groups[key])), 0.0, len(groups[key]))
        out[key] = cells
    return out


def format_cell(cell: Cell | None, digits: int = 2) -> str:
    """``mean ± std`` (just the mean for one seed); an en dash when there is no value."""
    if cell is None or cell.n == 0:
        return "–"
    if cell.n == 1:
        return f"{cell.mean:.{digits}f}"
    return f"{cell.mean:.{digits}f} ± {cell.std:.{digits}f}"


def format_table(agg: dict[tuple[str, int], dict[str, Cell]], sizes: Sequence[int] | None = None,
                 paper: dict = PAPER_TABLE3) -> str:
    """The markdown table: one row per algorithm (ours, then the paper's), then reference rows.

    Args:
        agg: `aggregate`'s output.
        sizes: team sizes (column groups); default `TABLE_SIZES` plus any in `agg`.
        paper: the paper's numbers (`PAPER_TABLE3`).
    """
    sizes = list(sizes) if sizes else sorted(set(TABLE_SIZES) | {n for _, n in agg})
    algos = sorted({a for a, _ in agg} | set(paper), key=_algo_key)
    header = ["approach", "source"] + [f"N={n} {title}" for n in sizes for _, title in TABLE_METRICS]
    header.append("seeds (" + "/".join(f"N={n}" for n in sizes) + ")")
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for algo in algos:
        reference = algo in REFERENCE_ALGOS
        cells = [format_cell(agg.get((algo, n), {}).get(metric)) for n in sizes for metric, _ in TABLE_METRICS]
        seeds = "/".join(str(agg[(algo, n)]["_seeds"].n) if (algo, n) in agg else "0" for n in sizes)
        lines.append(_row([algo_label(algo), "reference" if reference else "ours", *cells, seeds]))
        if algo in paper:
            nums = [_paper_cell(paper[algo].get(n), i) for n in sizes for i in range(len(TABLE_METRICS))]
            lines.append(_row([algo_label(algo), "paper", *nums, "5 each"]))
    return "\n".join(lines) + "\n"


def _paper_cell(values: tuple | None, i: int) -> str:
    return "–" if values is None or i >= len(values) else f"{values[i]:.2f}"


def _row(cells: Sequence[str]) -> str:
    return "| " + " | ".join(cells) + " |"


def table_block(evals: Sequence[dict], sizes: Sequence[int] | None = None) -> str:
    """The table with a line saying which maps and files it comes from."""
    agg = aggregate(evals)
    first = evals[0]
    maps = _maps_text(first.get("split"), first.get("map_seed"), first.get("n_maps"), first.get("max_cycles"))
    note = (f"Mean ± std (population, over seeds) of {len(evals)} evaluations on the same {maps}, one "
            f"deterministic episode per map; travel time over the successful episodes only. "
            f"Paper: Table III (100 unseen maps, 5 seeds).")
    return format_table(agg, sizes) + "\n" + note + "\n"


def replace_between_markers(text: str, block: str, marker: str = MARKER) -> str:
    """`text` with what lies between ``<!-- marker:begin -->`` and ``<!-- marker:end -->`` replaced.

    Raises:
        PlotError: the markers are missing or out of order.
    """
    begin, end = f"<!-- {marker}:begin -->", f"<!-- {marker}:end -->"
    i, j = text.find(begin), text.find(end)
    if i < 0 or j < i:
        raise PlotError(f"the markers {begin} ... {end} are missing (or out of order)")
    return text[: i + len(begin)] + "\n" + block.rstrip("\n") + "\n" + text[j:]
