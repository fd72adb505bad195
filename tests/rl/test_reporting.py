"""`connav_rl.reporting`: smoothing, seed bands and the results table's numbers from synthetic runs.

The smoothing, the seed band and the table's mean +- std are checked against numbers
worked out by hand.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from omegaconf import OmegaConf

from connav_rl import reporting


def _run(root: Path, algo: str, n: int, seed: int, reward, cost, frames_per_batch: int = 512,
         constrained: bool = True, cost_limit: float = 0.1) -> Path:
    path = root / f"{algo}_n{n}_s{seed}"
    path.mkdir(parents=True)
    cfg = {"n_robots": n, "seed": seed, "algo": {"name": algo, "constrained": constrained,
                                                   "cost_limit": cost_limit}}
    (path / "config.yaml").write_text(OmegaConf.to_yaml(OmegaConf.create(cfg)))
    rows = [{"update": i + 1, "frames": (i + 1) * frames_per_batch, "train/episode_reward": r,
             "train/J_c": c, "train/episode_cost": c}
            for i, (r, c) in enumerate(zip(reward, cost))]
    (path / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    return path


def _eval(root: Path, algo: str, n: int, seed, success: float, connectivity: float, travel,
          n_maps: int = 100, map_seed: int = 100_000, both: float | None = None) -> Path:
    path = root / f"{algo}_n{n}_s{seed}.json"
    doc = {"algo": algo, "n_robots": n, "seed": seed, "success_rate": success,
           "connectivity_rate": connectivity, "travel_time": travel, "split": "test",
           "map_seed": map_seed, "n_maps": n_maps, "max_cycles": 300}
    if both is not None:  # evaluations written before connected_success_rate existed lack it
        doc["connected_success_rate"] = both
    path.write_text(json.dumps(doc))
    return path


def test_smooth_is_a_trailing_moving_average():
    np.testing.assert_allclose(reporting.smooth(np.array([1.0, 2.0, 3.0, 4.0]), 2), [1.0, 1.5, 2.5, 3.5])
    np.testing.assert_allclose(reporting.smooth(np.array([3.0, 0.0, 6.0]), 5), [3.0, 1.5, 3.0])
    np.testing.assert_allclose(reporting.smooth(np.array([1.0, 5.0]), 1), [1.0, 5.0])


def test_seed_band_is_the_mean_and_population_std_over_runs_on_the_shared_frames(tmp_path):
    a = reporting.read_run(_run(tmp_path, "cpo_bc", 3, 0, [0.0, 2.0, 4.0, 6.0], [1, 1, 1, 1]))
    b = reporting.read_run(_run(tmp_path, "cpo_bc", 3, 1, [2.0, 2.0, 2.0], [1, 1, 1]))  # a shorter run
    x, mean, std = reporting.seed_band([a, b], "train/episode_reward", window=1)
    np.testing.assert_array_equal(x, [512, 1024, 1536])
    np.testing.assert_allclose(mean, [1.0, 2.0, 3.0])
    np.testing.assert_allclose(std, [1.0, 0.0, 1.0])
    x, mean, _ = reporting.seed_band([a, b], "train/episode_reward", window=2)
    np.testing.assert_allclose(mean, [(0 + 2) / 2, (1 + 2) / 2, (3 + 2) / 2])


def test_a_run_that_ends_the_band_early_is_named(tmp_path):
    a = reporting.read_run(_run(tmp_path, "cpo_bc", 3, 0, [0.0, 2.0, 4.0, 6.0], [1, 1, 1, 1]))
    b = reporting.read_run(_run(tmp_path, "cpo_bc", 3, 1, [2.0, 2.0, 2.0], [1, 1, 1]))  # still training
    c = reporting.read_run(_run(tmp_path, "cpo_bc", 3, 2, [1.0, 1.0, 1.0, 1.0], [1, 1, 1, 1]))
    assert reporting.band_end_note([a, b, c]) == (
        f"note: the band of 3 runs ends at 1536 timesteps, where {b.path} ends (the longest reaches 2048): "
        f"leave out a run still training")
    assert reporting.band_end_note([a, c]) is None
    assert reporting.band_end_note([b]) is None


def test_rows_without_the_metric_are_skipped(tmp_path):
    run = reporting.read_run(_run(tmp_path, "cpo", 3, 0, [1.0, 2.0], [0.5, 0.5]))
    run.rows[0].pop("train/episode_reward")
    run.rows.append({"update": 3, "frames": 1536, "train/episode_reward": None})
    x, y = reporting.series(run.rows, "train/episode_reward")
    np.testing.assert_array_equal(x, [1024])
    np.testing.assert_array_equal(y, [2.0])


def test_table_mean_and_std_against_a_hand_computation(tmp_path):
    files = [
        _eval(tmp_path, "cpo_bc", 4, 0, 0.8, 0.70, 9.0, both=0.6),
        _eval(tmp_path, "cpo_bc", 4, 1, 0.9, 0.80, 11.0, both=0.7),
        _eval(tmp_path, "cpo_bc", 4, 2, 1.0, 0.75, None, both=0.8),  # no success: left out of the travel time
        _eval(tmp_path, "trpo_bc", 3, 0, 0.5, 0.25, 7.5),
        _eval(tmp_path, "lambda2", 4, None, 0.94, 1.0, 8.0, both=0.94),
        _eval(tmp_path, "scripted", 4, None, 0.96, 0.87, 8.4),
    ]
    agg = reporting.aggregate(reporting.read_evals(files))
    cell = agg[("cpo_bc", 4)]
    # by hand: mean(0.8, 0.9, 1.0) = 0.9, population std = sqrt((0.01 + 0 + 0.01) / 3) = 0.08165
    assert cell["success_rate"].mean == pytest.approx(0.9)
    assert cell["success_rate"].std == pytest.approx(0.0816497, abs=1e-6)
    assert cell["connectivity_rate"].std == pytest.approx(0.0408248, abs=1e-6)  # sqrt(0.005 / 3)
    assert (cell["travel_time"].mean, cell["travel_time"].std, cell["travel_time"].n) == (10.0, 1.0, 2)
    table = reporting.format_table(agg)
    lines = table.splitlines()
    assert lines[0].startswith("| approach | source | N=3 success | N=3 connectivity | N=3 travel time (s) |")
    row = next(ln for ln in lines if ln.startswith("| CPO+BC | ours |"))
    assert "| 0.90 ± 0.08 | 0.75 ± 0.04 | 10.00 ± 1.00 | 0.70 ± 0.08 |" in row and row.endswith("| 0/3/0 |")
    assert lines[0].endswith("N=5 success & connected | seeds (N=3/N=4/N=5) |")
    paper = next(ln for ln in lines if ln.startswith("| CPO+BC | paper |"))  # the paper has no "both"
    assert "| 0.87 | 0.73 | 7.28 | – | 0.88 | 0.77 | 8.70 | – | 0.82 | 0.71 | 9.16 | – |" in paper
    trpo = next(ln for ln in lines if ln.startswith("| TRPO+BC | ours |"))
    assert "| 0.50 | 0.25 | 7.50 | – | – |" in trpo  # one seed: the mean alone; an older JSON: no "both"
    ordered = [ln.split("|")[1].strip() for ln in lines[2:]]
    assert ordered.index("CPO") < ordered.index("TRPO+BC") < ordered.index("CPO+BC") < ordered.index(
        "scripted go-to-goal") < ordered.index("lambda2 controller") == len(ordered) - 1
    assert "| scripted go-to-goal | reference | – | – | – | – | 0.96 | 0.87 | 8.40 | – |" in table
    assert "| lambda2 controller | reference | – | – | – | – | 0.94 | 1.00 | 8.00 | 0.94 | – |" in table
