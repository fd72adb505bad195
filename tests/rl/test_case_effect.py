"""experiments/diagnostics/case_effect.py: its fit against a process with known effects, its command."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

SCRIPT = Path(__file__).resolve().parents[2] / "experiments" / "diagnostics" / "case_effect.py"


@pytest.fixture(scope="module")
def ce():
    spec = importlib.util.spec_from_file_location("case_effect", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _process(n: int, effects: dict[int, float], seed: int = 0):
    """J_c = a Gaussian AR(1) level + batch noise + the effect of the previous update's case.

    The case depends on the batch's J_c (high J_c: a recovery case) and on independent noise, as
    CPO's case depends on c and on s. Returns ``(j_c [n], cases [n], true slope)``.
    """
    rng = np.random.default_rng(seed)
    mu, phi, sd_level, sd_noise = 0.05, 0.95, 0.01, 0.02
    level = np.empty(n)
    level[0] = mu
    for k in range(1, n):
        level[k] = mu + phi * (level[k - 1] - mu) + rng.normal(0.0, sd_level * np.sqrt(1 - phi**2))
    j_c = level + rng.normal(0.0, sd_noise, n)
    cases = np.full(n, 3)
    for k in range(n):
        score = j_c[k] + rng.normal(0.0, 0.02)
        cases[k] = 0 if score > 0.07 else 1 if score > 0.05 else 2 if score > 0.03 else 3
        if k + 1 < n:
            j_c[k + 1] += effects[int(cases[k])]
    slope = phi * sd_level**2 / (sd_level**2 + sd_noise**2) - 1.0  # E[level_{k+1} | J_k] is linear
    return j_c, cases, slope


def test_fit_recovers_known_effects_and_the_reversion_slope(ce):
    effects = {0: -0.006, 1: -0.003, 2: 0.002, 3: 0.0}
    j_c, cases, slope = _process(40_000, effects)
    fit = ce.case_effects(j_c, cases)
    assert fit["n"] == 39_999
    assert fit["slope"] == pytest.approx(slope, abs=4 * fit["slope_se"])
    for k, truth in effects.items():
        got = fit["effects"][k]
        assert got["n"] == int((cases[:-1] == k).sum())
        if k == 3:
            assert got["effect"] == 0.0
        else:
            assert abs(got["effect"] - truth) < 4 * got["se"], (k, got, truth)
            assert got["se"] < 0.001
    # the naive per-case means are far off (regression to the mean), the reason for the fit
    naive = np.mean((j_c[1:] - j_c[:-1])[cases[:-1] == 0])
    assert abs(naive - effects[0]) > 10 * fit["effects"][0]["se"]


def test_exact_data_give_exact_coefficients(ce):
    cases = np.array([3, 0, 3, 0, 3, 0, 3, 3])
    a, slope, eff = 0.01, -0.5, -0.02
    j = np.empty(len(cases))
    j[0] = 0.1
    for k in range(len(j) - 1):  # every pair (J_k, J_k+1) on the model, no noise
        j[k + 1] = j[k] + a + slope * j[k] + eff * (cases[k] == 0)
    fit = ce.case_effects(j, cases)
    assert fit["intercept"] == pytest.approx(a, abs=1e-12)
    assert fit["slope"] == pytest.approx(slope, abs=1e-12)
    assert fit["effects"][0]["effect"] == pytest.approx(eff, abs=1e-12)


def test_pooled_effect_is_the_inverse_variance_mean(ce):
    fits = [{"effects": {3: {"effect": 0.0, "se": 0.0}, 0: {"effect": 0.01, "se": 0.01}}},
            {"effects": {3: {"effect": 0.0, "se": 0.0}, 0: {"effect": -0.02, "se": 0.02},
                         1: {"effect": 0.5, "se": 1.0}}}]
    pooled = ce.pooled_effects(fits)
    # weights 1 / 0.01^2 = 10000 and 1 / 0.02^2 = 2500: (100 - 50) / 12500 = 0.004
    assert pooled[0]["effect"] == pytest.approx(0.004)
    assert pooled[0]["se"] == pytest.approx(1 / np.sqrt(12500))
    assert pooled[1] == {"effect": 0.5, "se": 1.0, "runs": 1}
    assert 3 not in pooled


def test_bad_inputs_name_the_argument(ce):
    with pytest.raises(ValueError, match="j_c and cases"):
        ce.case_effects(np.zeros(5), np.zeros(4))
    with pytest.raises(ValueError, match="baseline case 3"):
        ce.case_effects(np.arange(6.0), np.zeros(6))
    with pytest.raises(ValueError, match="too few"):
        ce.case_effects(np.arange(3.0), np.array([3, 0, 3]))


def test_command_reads_metrics_and_writes_json(ce, tmp_path, monkeypatch, capsys):
    j_c, cases, _ = _process(400, {0: -0.01, 1: 0.0, 2: 0.0, 3: 0.0}, seed=1)
    run = tmp_path / "cpo_bc_n3_s0"
    run.mkdir()
    rows = [{"frames": 2048 * (k + 1), "train/J_c": float(j), "train/cpo_case": int(c),
             "train/predicted_cost_change": -0.1 if c == 0 else 0.0, "train/predicted_cost_change_dual": 0.01}
            for k, (j, c) in enumerate(zip(j_c, cases, strict=True))]
    (run / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    monkeypatch.setattr(ce, "OUT_DIR", tmp_path)
    monkeypatch.setattr("sys.argv", ["case_effect.py", str(run), "--burn-in", "0.25", "--tag", "t"])
    ce.main()
    out = json.loads((tmp_path / "case_effect_t.json").read_text())
    assert out["pooled"]["0"]["runs"] == 1
    assert out["pooled"]["0"]["effect"] == pytest.approx(out["runs"][0]["effects"]["0"]["effect"])
    out = out["runs"]
    assert out[0]["updates"] == 300 and out[0]["n"] == 299
    assert out[0]["effects"]["0"]["predicted_cost_change"] == pytest.approx(-0.1)
    assert sum(e["share"] for e in out[0]["effects"].values()) == pytest.approx(1.0)
    assert "cpo_bc_n3_s0: J_c" in capsys.readouterr().out
    monkeypatch.setattr("sys.argv", ["case_effect.py", str(run), "--burn-in", "1.0"])
    with pytest.raises(SystemExit):
        ce.main()
