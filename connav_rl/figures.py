"""The matplotlib figures of ``python -m connav_rl.plots``: learning curves, validation curves, lambda2.

Each function writes one PNG through matplotlib's object-oriented API (no pyplot: no GUI
backend, no global state); matplotlib is imported inside the functions. The runs and their
bands come from `connav_rl.reporting`.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from connav_rl.reporting import Run, algo_label, curve_groups, seed_band

ALGO_COLOURS = {"cpo": "tab:blue", "trpo_bc": "tab:orange", "cpo_bc": "tab:green", "trpo_lag_bc": "tab:red"}

CONNECTIVITY_THRESHOLD = 0.0
"""lambda2 above this: connected (`connav_env.graph.LAMBDA2_ZERO` clamps round-off to 0)."""

VALIDATION_PANELS = (("success_rate", "success rate"), ("connectivity_rate", "connectivity rate"),
                     ("connected_success_rate", "connected-success rate"))
"""(validation.jsonl key, panel title) of the validation figure."""


def group_label(algo: str, n: int, d: float | None, n_seeds: int, show_size: bool) -> str:
    """A curve's legend entry: ``CPO+BC (N=3), d = 0.02, 2 seeds`` (size and d only when they tell groups apart)."""
    size = f" (N={n})" if show_size else ""
    threshold = "" if d is None else f", d = {d:g}"
    return f"{algo_label(algo)}{size}{threshold}, {n_seeds} seed" + ("s" if n_seeds != 1 else "")


def _draw_bands(ax, groups: dict[tuple[str, int, float | None], list[Run]], key: str, window: int,
                marker: str | None = None) -> None:
    """A mean line and a +- std band of ``key`` per `curve_groups` group on ``ax``.

    Colours follow the approach (`ALGO_COLOURS`) while the groups differ in the approach
    only; with several team sizes or thresholds matplotlib's cycle tells them apart.
    """
    several_sizes = len({n for _, n, _ in groups}) > 1
    several_d = any(d is not None for _, _, d in groups)
    for (algo, n, d), members in groups.items():
        x, mean, std = seed_band(members, key, window)
        label = group_label(algo, n, d, len(members), several_sizes)
        colour = ALGO_COLOURS.get(algo) if not (several_sizes or several_d) else None
        (line,) = ax.plot(x, mean, marker=marker, label=label, color=colour, lw=1.5)
        ax.fill_between(x, mean - std, mean + std, color=line.get_color(), alpha=0.25, lw=0)


def plot_validation(runs: Sequence[Run], out: str | Path) -> Path:
    """The validation figure: one panel per `VALIDATION_PANELS` metric, a band per `curve_groups` group.

    Args:
        runs: runs from `read_validation`.
        out: PNG path.

    Returns:
        The path written.
    """
    from matplotlib.figure import Figure
    from matplotlib.ticker import FuncFormatter

    fig = Figure(figsize=(12.0, 3.8), dpi=120, layout="constrained")
    axes = fig.subplots(1, len(VALIDATION_PANELS), sharey=True)
    groups = curve_groups(runs)
    for ax, (key, title) in zip(axes, VALIDATION_PANELS):
        _draw_bands(ax, groups, key, window=1, marker=".")
        ax.set_title(title)
        ax.set_xlabel("timesteps")
        ax.xaxis.set_major_formatter(FuncFormatter(lambda x, _: f"{x / 1000:g}k"))
        ax.set_ylim(0.0, 1.0)
    sizes = ", ".join(map(str, sorted({n for _, n, _ in groups})))
    axes[0].set_ylabel(f"deterministic, validation maps ({sizes} robots)")
    axes[0].legend(fontsize=8)
    return _save(fig, out)


def plot_curves(runs: Sequence[Run], key: str, out: str | Path, ylabel: str, window: int = 10,
                thresholds: Sequence[float] = ()) -> Path:
    """One learning-curve figure: a mean line and std band per (algo, n_robots[, d]) group (`curve_groups`).

    Args:
        runs: the runs.
        key: the metrics column to plot.
        out: PNG path.
        ylabel: y axis label.
        window: smoothing window in updates.
        thresholds: values drawn as black dashed horizontal lines (Fig. 5b's d).

    Returns:
        The path written.
    """
    fig, ax = _figure()
    groups = curve_groups(runs)
    _draw_bands(ax, groups, key, window)
    for d in thresholds:
        ax.axhline(d, color="black", ls="--", lw=1.2, label=f"threshold d = {d:g}")
    ax.set_xlabel("timesteps")
    ax.set_ylabel(ylabel)
    sizes = sorted({n for _, n, _ in groups})
    ax.set_title(f"{', '.join(map(str, sizes))} robots, smoothed over {window} updates")
    ax.legend(fontsize=8)
    return _save(fig, out)


# ----------------------------------------------------------------------------- lambda2


def plot_lambda2(episodes: Sequence[dict], labels: Sequence[str], out: str | Path, title: str = "") -> Path:
    """lambda2 against time for recorded episodes (`connav_rl.policy_eval.record_episode`), Fig. 5c style."""
    fig, ax = _figure()
    for episode, label in zip(episodes, labels):
        ax.plot(episode["time"], episode["lambda2"], drawstyle="steps-post", lw=1.5,
                label=f"{label} ({episode['outcome']}, {episode['steps'] * episode['dt']:.1f} s)")
    ax.axhline(CONNECTIVITY_THRESHOLD, color="black", ls="--", lw=1.2,
               label="connectivity threshold (connected iff $\\lambda_2 > 0$)")
    top = max(float(np.max(e["lambda2"])) for e in episodes)
    ax.set_ylim(-0.05 * max(top, 1.0), 1.15 * max(top, 1.0))
    ax.set_xlabel("time (s)")
    ax.set_ylabel("algebraic connectivity $\\lambda_2$")
    ax.set_title(title)
    ax.legend(fontsize=8)
    return _save(fig, out)


def _figure():
    from matplotlib.figure import Figure  # no pyplot: no GUI backend, no global state

    fig = Figure(figsize=(6.0, 4.0), dpi=120, layout="constrained")
    return fig, fig.add_subplot()


def _save(fig, out: str | Path) -> Path:
    """Write ``fig`` to ``out`` atomically (a temporary file beside it, then a rename)."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp")
    fig.savefig(tmp, format=out.suffix.lstrip(".") or None)
    os.replace(tmp, out)
    return out
