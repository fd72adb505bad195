"""experiments/compare_runs.py: its statistics against scipy and hand cases, its command end to end."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import pytest
from scipy import stats


@pytest.fixture(scope="module")
def cr(experiment_script):
    return experiment_script("compare_runs")


def test_welch_t_is_scipys_unequal_variance_t_of_b_minus_a(cr):
    a, b = [0.1, 0.4, 0.35], [0.9, 0.7, 0.75, 0.8]
    assert cr.welch_t(a, b) == pytest.approx(stats.ttest_ind(b, a, equal_var=False).statistic, rel=1e-12)
    assert math.isnan(cr.welch_t([1.0], b))
    assert cr.welch_t([1.0, 1.0], [1.0, 1.0]) == 0.0
    assert cr.welch_t([1.0, 1.0], [2.0, 2.0]) == math.inf


def test_window_mean_and_shares_by_hand(cr):
    rows = [{"frames": 100, "x": 1.0, "train/cpo_case": 0, "train/s_dual": -1.0, "train/constraint_violation": 0.1},
            {"frames": 200, "x": 3.0, "train/cpo_case": 1, "train/s_dual": 2.0, "train/constraint_violation": 0.0},
            {"frames": 300, "x": None, "train/cpo_case": 5, "train/s_dual": 0.0, "train/constraint_violation": -0.1},
            {"frames": 400, "train/cpo_case": 2},
            {"frames": 500, "train/cpo_case": 6},
            {"frames": 600, "train/cpo_case": 3}]
    assert cr.window_mean(rows, "x", 100, 300) == 2.0  # None and missing values are skipped
    assert cr.window_mean(rows, "x", 201, 400) != cr.window_mean(rows, "x", 201, 400)  # NaN: none there
    assert cr.infeasible_share(rows) == 0.5  # cases 0, 5 and 6 of six
    assert cr.undetected_cost_share(rows) == pytest.approx(2 / 3)  # s~ <= 0 in two of three
    assert math.isnan(cr.infeasible_share([{"frames": 1}]))
    assert cr.violated_share(rows) == pytest.approx(1 / 3)  # c > 0 in one of three (c = 0 is feasible)
    assert math.isnan(cr.violated_share([{"frames": 1}]))
    pooled = [{"train/J_c": 0.03, "train/J_c_window": 0.01, "train/constraint_violation": -0.01},  # d = 0.02: flip
              {"train/J_c": 0.03, "train/J_c_window": 0.025, "train/constraint_violation": 0.005},  # both violated
              {"train/J_c": 0.01, "train/J_c_window": 0.03, "train/constraint_violation": 0.01},  # flip
              {"train/J_c": 0.01}]  # no pooled J_c: not counted
    assert cr.window_flip_share(pooled) == pytest.approx(2 / 3)
    assert math.isnan(cr.window_flip_share(rows))


def _run(folder: Path, name: str, success: list[float], evals: Path, test_success: float) -> Path:
    run = folder / name
    run.mkdir(parents=True)
    rows = [{"frames": 100_000 * (i + 1), "train/success_rate": s, "train/J_c": 0.1, "train/cpo_case": 1,
             "train/s_dual": 1.0} for i, s in enumerate(success)]
    (run / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    evals.mkdir(parents=True, exist_ok=True)
    (evals / f"{name}.json").write_text(json.dumps({"success_rate": test_success, "connectivity_rate": 0.5,
                                                    "connected_success_rate": 0.4}))
    return run


def test_command_compares_two_groups(cr, tmp_path, monkeypatch, capsys):
    a = [_run(tmp_path / "a", f"r{i}", [0.1, 0.2 + i / 10], tmp_path / "ea", 0.3 + i / 10) for i in range(2)]
    b = [_run(tmp_path / "b", f"r{i}", [0.5, 0.6 + i / 10], tmp_path / "eb", 0.7 + i / 10) for i in range(2)]
    out = tmp_path / "out.json"
    monkeypatch.setattr(sys, "argv", ["compare_runs", "--a", *map(str, a), "--b", *map(str, b),
                                      "--window", "150000", "200000", "--evals", str(tmp_path / "ea"),
                                      str(tmp_path / "eb"), "--out", str(out)])
    cr.main()
    result = json.loads(out.read_text())
    success = result["training"]["train/success_rate"]
    assert success["a"] == pytest.approx([0.2, 0.3]) and success["b"] == pytest.approx([0.6, 0.7])
    assert success["welch_t"] == pytest.approx(stats.ttest_ind([0.6, 0.7], [0.2, 0.3], equal_var=False).statistic)
    assert result["test_maps"]["success_rate"]["b_stats"]["mean"] == pytest.approx(0.75)
    assert result["curves"]["a"]["train/success_rate"] == pytest.approx([0.1, 0.25])  # bins of 100k
    assert "train/success_rate" in capsys.readouterr().out
