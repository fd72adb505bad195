"""``python -m connav_rl.plots``: curves from synthetic runs, lambda2 and GIF of an episode, the results table.

The validation band is checked against numbers worked out by hand; the figures are checked
to be real PNG / GIF files.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from omegaconf import OmegaConf

from connav_rl import plots, reporting
from tests.rl.test_reporting import _eval, _run

PNG = b"\x89PNG\r\n\x1a\n"

def _error(argv) -> str:
    with pytest.raises(SystemExit) as exc:
        plots.main(argv)
    assert isinstance(exc.value.code, str) and "\n" not in exc.value.code, exc.value.code
    return exc.value.code


def test_curves_command_writes_both_pngs_from_run_folders(tmp_path):
    rng = np.random.default_rng(0)
    for algo, constrained in (("cpo", True), ("trpo_bc", False), ("cpo_bc", True)):
        for seed in range(3):
            _run(tmp_path / "runs", algo, 3, seed, rng.normal(size=30).cumsum(), rng.random(30),
                 constrained=constrained, cost_limit=0.1 if constrained else 5.0)
    _run(tmp_path / "runs", "cpo_bc", 4, 0, [1.0, 2.0], [0.1, 0.1])  # filtered out by --n-robots
    a, b = tmp_path / "fig" / "a.png", tmp_path / "fig" / "b.png"
    plots.main(["curves", str(tmp_path / "runs"), "--n-robots", "3", "--smooth", "5",
                "--out-reward", str(a), "--out-cost", str(b)])
    for f in (a, b):
        assert f.read_bytes()[:8] == PNG and f.stat().st_size > 5000
    runs = [reporting.read_run(d) for d in reporting.find_run_dirs([tmp_path / "runs"])]
    assert len(runs) == 10
    assert reporting.cost_thresholds([r for r in runs if r.n_robots == 3]) == [0.1]  # the constrained runs' d


def test_curves_command_names_a_run_that_cuts_its_band_short(tmp_path, capsys):
    _run(tmp_path / "runs", "cpo", 3, 0, [1.0, 2.0, 3.0, 4.0], [0.1] * 4)
    short = _run(tmp_path / "runs", "cpo", 3, 1, [1.0, 2.0], [0.1] * 2)  # still training
    plots.main(["curves", str(tmp_path / "runs"), "--out-reward", str(tmp_path / "a.png"),
                "--out-cost", str(tmp_path / "b.png")])
    err = capsys.readouterr().err
    note = f"ends at 1024 timesteps, where {short} ends (the longest reaches 2048)"
    assert err.count(note) == 1  # two figures, one note


def test_constraint_figure_keeps_per_step_runs_apart_from_per_episode_ones(tmp_path, capsys):
    step = _run(tmp_path / "runs", "cpo_bc", 3, 0, [1.0, 2.0], [0.2, 0.1])
    cfg = OmegaConf.load(step / "config.yaml")
    cfg.algo.cost_units = "step"
    (step / "config.yaml").write_text(OmegaConf.to_yaml(cfg))
    old = _run(tmp_path / "runs", "cpo_bc", 3, 1, [1.0, 2.0], [40.0, 30.0])  # no cost_units: per episode
    assert [reporting.cost_units(reporting.read_run(p)) for p in (step, old)] == ["step", "episode"]
    a, b = tmp_path / "a.png", tmp_path / "b.png"
    plots.main(["curves", str(tmp_path / "runs"), "--out-reward", str(a), "--out-cost", str(b)])
    out = capsys.readouterr().out
    assert f"left out of {b}: {old}" in out and "(2 runs) and" in out and "(1 runs)" in out


def test_curves_command_errors_are_one_line(tmp_path):
    assert _error(["curves", str(tmp_path / "nothing")]).startswith("error: no such run directory")
    (tmp_path / "empty").mkdir()
    assert "holds no run directory" in _error(["curves", str(tmp_path / "empty")])
    _run(tmp_path / "runs", "cpo", 3, 0, [1.0], [0.0])
    assert "no run left" in _error(["curves", str(tmp_path / "runs"), "--n-robots", "5"])
    assert "no train/foo" in _error(["curves", str(tmp_path / "runs"), "--reward-key", "train/foo",
                                     "--out-reward", str(tmp_path / "a.png"), "--out-cost", str(tmp_path / "b.png")])
    assert _error(["bogus"]).startswith("error: python -m connav_rl.plots: argument command")


def test_lambda2_command_plots_two_policies_on_the_same_map(tmp_path, capsys):
    from connav_rl.policies import load_policy
    from connav_rl.policy_eval import record_episode

    out = tmp_path / "fig5c.png"
    plots.main(["lambda2", "scripted", "expert", "--n-robots", "3", "--map-index", "2",
                "--max-cycles", "40", "--out", str(out)])
    assert out.read_bytes()[:8] == PNG
    printed = capsys.readouterr().out
    for name, label in (("scripted", "scripted go-to-goal"), ("expert", "expert on every robot")):
        e = record_episode(load_policy(name, 3), map_index=2, split="test", max_cycles=40)
        assert e["map_seed"] == 100_002
        assert (f"{label}: {e['outcome']} after {e['steps']} steps, connected throughout: "
                f"{bool(e['connected'].all())}") in printed
    assert "--labels: 3 labels for 2 checkpoints" in _error(
        ["lambda2", "scripted", "expert", "--labels", "a", "b", "c", "--out", str(tmp_path / "x.png")])
    assert "no run directory or file at nope" in _error(["lambda2", "nope", "--out", str(tmp_path / "x.png")])


def test_gif_command_renders_one_episode(tmp_path):
    from PIL import Image

    from connav_rl.policies import load_policy
    from connav_rl.policy_eval import record_episode

    out = tmp_path / "ep.gif"
    plots.main(["gif", "scripted", "--n-robots", "3", "--map-seed", "777", "--max-cycles", "12",
                "--size", "128", "--out", str(out)])
    episode = record_episode(load_policy("scripted", 3), map_index=0, map_seed=777, max_cycles=12)
    with Image.open(out) as im:
        assert im.size == (128, 128) and im.n_frames == episode["steps"] + 1


def test_table_goes_between_the_markers_of_a_file(tmp_path):
    files = [_eval(tmp_path, "cpo", 3, 0, 0.1, 0.9, 12.0)]
    doc = tmp_path / "RESULTS.md"
    doc.write_text("# Results\n\nintro\n<!-- results-table:begin -->\nold\n<!-- results-table:end -->\ntail\n")
    plots.main(["table", *map(str, files), "--into", str(doc)])
    text = doc.read_text()
    assert text.startswith("# Results\n\nintro\n<!-- results-table:begin -->\n| approach |")
    assert text.endswith("<!-- results-table:end -->\ntail\n") and "old" not in text
    assert "1 evaluations on the same 100 test maps (seeds 100000-100099" in text
    plots.main(["table", *map(str, files), "--into", str(doc)])
    assert doc.read_text() == text  # idempotent
    doc.write_text("no markers\n")
    assert "markers" in _error(["table", *map(str, files), "--into", str(doc)])


def test_table_with_another_marker_and_a_caption_leaves_the_first_table_alone(tmp_path):
    files = [_eval(tmp_path, "cpo", 3, 0, 0.1, 0.9, 12.0)]
    doc = tmp_path / "RESULTS.md"
    doc.write_text("<!-- results-table:begin -->\nfirst\n<!-- results-table:end -->\n"
                   "<!-- best:begin -->\nold\n<!-- best:end -->\n")
    plots.main(["table", *map(str, files), "--into", str(doc), "--marker", "best", "--caption", "Selected."])
    text = doc.read_text()
    assert text.startswith("<!-- results-table:begin -->\nfirst\n<!-- results-table:end -->\n<!-- best:begin -->\n|")
    assert "\nSelected. Mean ± std (population, over seeds) of 1 evaluations" in text and "old" not in text


def _validation_rows(path: Path, rows: list[tuple[int, float, float, float]]) -> None:
    (path / "validation.jsonl").write_text("".join(
        json.dumps({"update": f // 512, "frames": f, "success_rate": s, "connectivity_rate": c,
                    "connected_success_rate": b}) + "\n" for f, s, c, b in rows))


def test_validation_runs_read_their_rows_and_band_over_seeds(tmp_path):
    a = _run(tmp_path / "runs", "cpo_bc", 3, 0, [1.0] * 4, [0.0] * 4)
    b = _run(tmp_path / "runs", "cpo_bc", 3, 1, [1.0] * 4, [0.0] * 4)
    _validation_rows(a, [(1024, 0.2, 0.8, 0.1), (2048, 0.6, 0.4, 0.3)])
    _validation_rows(b, [(1024, 0.4, 0.6, 0.3), (2048, 0.8, 0.6, 0.5)])
    runs = [reporting.read_validation(d) for d in (a, b)]
    x, mean, std = reporting.seed_band(runs, "connected_success_rate")
    np.testing.assert_array_equal(x, [1024, 2048])
    np.testing.assert_allclose(mean, [0.2, 0.4])
    np.testing.assert_allclose(std, [0.1, 0.1])
    out = tmp_path / "val.png"
    plots.main(["validation", str(tmp_path / "runs"), "--n-robots", "3", "--out", str(out)])
    assert out.read_bytes()[:8] == PNG and out.stat().st_size > 5000
    c = _run(tmp_path / "old", "cpo", 3, 0, [1.0], [0.0])  # no validation.jsonl
    assert "no validation.jsonl" in _error(["validation", str(c)])
    _run(tmp_path / "runs", "cpo", 3, 0, [1.0], [0.0])  # beside runs that have one: skipped
    plots.main(["validation", str(tmp_path / "runs"), "--out", str(out)])


def test_table_refuses_duplicates_and_mixed_maps(tmp_path):
    a = _eval(tmp_path, "cpo", 3, 0, 0.1, 0.9, 12.0)
    (tmp_path / "copy").mkdir()
    b = _eval(tmp_path / "copy", "cpo", 3, 0, 0.2, 0.9, 12.0)
    assert "both evaluate cpo with 3 robots, seed 0" in _error(["table", str(a), str(b)])
    c = _eval(tmp_path, "cpo", 3, 1, 0.1, 0.9, 12.0, n_maps=10)
    assert "different maps" in _error(["table", str(a), str(c)])
    (tmp_path / "bad.json").write_text("{}")
    assert "not an evaluation JSON" in _error(["table", str(tmp_path / "bad.json")])


def test_curves_keep_runs_of_different_thresholds_apart(tmp_path):
    for root, d in (("a", 0.1), ("b", 0.02)):
        for seed in range(2):
            _run(tmp_path / root, "cpo_bc", 3, seed, [1.0, 2.0], [0.1, 0.1], constrained=True, cost_limit=d)
    _run(tmp_path / "a", "trpo_bc", 3, 0, [1.0, 2.0], [0.3, 0.4], constrained=False, cost_limit=0.1)
    runs = [reporting.read_run(p) for p in reporting.find_run_dirs([tmp_path / "a", tmp_path / "b"])]
    groups = reporting.curve_groups(runs)
    assert list(groups) == [("trpo_bc", 3, None), ("cpo_bc", 3, 0.02), ("cpo_bc", 3, 0.1)]
    assert [r.cost_limit for r in groups[("cpo_bc", 3, 0.02)]] == [0.02, 0.02]
    assert [r.seed for r in groups[("cpo_bc", 3, 0.1)]] == [0, 1]
    # one threshold: the groups of group_runs, unsplit
    one = [r for r in runs if r.cost_limit == 0.1]
    assert list(reporting.curve_groups(one)) == [(a, n, None) for a, n in reporting.group_runs(one)]
    b = tmp_path / "b.png"
    plots.main(["curves", str(tmp_path / "a"), str(tmp_path / "b"), "--out-reward", str(tmp_path / "a.png"),
                "--out-cost", str(b)])
    assert b.read_bytes()[:8] == PNG


def test_group_labels_by_hand():
    from connav_rl.figures import group_label

    assert group_label("cpo_bc", 3, 0.02, 2, False) == "CPO+BC, d = 0.02, 2 seeds"
    assert group_label("trpo_bc", 4, None, 1, True) == "TRPO+BC (N=4), 1 seed"
