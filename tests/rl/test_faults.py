"""Fault injection: a training run killed (SIGKILL) at chosen instants, then resumed.

Each scenario starts ``python -m connav_rl.train`` through this module's runner
(``python -m tests.rl.test_faults <point> <n> <marker> <scores> -- <train options>``),
which wraps one function of the trainer so that the process writes a marker file and
kills itself with SIGKILL at the chosen instant: while collecting a batch, inside an
update (the critic fit), halfway through writing a metrics row, a validation row or a
checkpoint, or just after writing ``policy_best.pt`` (before the validation row and the
checkpoint that cover it). The run is then resumed with ``resume=<run dir>`` alone, and
the test checks that nothing was lost or counted twice: updates and frames contiguous,
one metrics row per update and the rows up to the checkpoint unchanged, one validation
row per validation with consistent ``best`` flags, ``policy_best.pt`` the actor of the best
validation (it plays the validation maps to that row's metrics), and each CSV logger step
once.
"""

from __future__ import annotations

import collections
import io
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from omegaconf import OmegaConf

from connav_rl import cli, runlog, schema
from connav_rl.policy_file import read_policy_file
from tests.rl.test_train import FPB, REPO, TINY, _env

UPDATES = 6
"""Updates of each run: checkpoints after updates 2, 4 and 6, validations after 2, 4 and 6."""

COMMON = ["algo=cpo", f"total_frames={UPDATES * FPB}", *TINY, "checkpoint_every=2", "logger=csv",
          "progress=lines"]

SCENARIOS = {  # name: (point, n, validation scores of the killed run, of the resumed run)
    # with collect_ahead the trainer collects batch n while the critics of update n - 1 are
    # fitted, before that update's checkpoint: batch 4 is collected after checkpoint 2
    "collecting_batch_4": ("collect", 4, "", ""),
    "inside_update_4": ("update", 4, "", ""),
    "writing_metrics_row_5": ("metrics_row", 5, "", ""),
    "writing_validation_row_2": ("validation_row", 2, "", ""),
    "writing_checkpoint_2": ("checkpoint", 2, "", ""),
    # the second validation beats the first: policy_best.pt is written, then the kill; the
    # resumed run's redone validation does not beat the first one, so the file must be the
    # checkpoint's best actor again, not the killed run's
    "after_writing_policy_best_2": ("best_policy", 2, "0.5,0.9", "0.1,0.2"),
}


# ----------------------------------------------------------------------------- the runner


def _die(marker: Path, point: str) -> None:
    marker.write_text(point)
    os.kill(os.getpid(), signal.SIGKILL)


def _install(point: str, n: int, marker: Path, scores: list[float]) -> None:
    """Wrap the trainer's functions: kill the process at the `n`-th `point`; fix validation scores."""
    from connav_rl import training
    from connav_rl.envs import ConnavEnv
    from connav_rl.objectives.cpo_update import CPOUpdate

    count: collections.Counter = collections.Counter()
    real_update, real_step, real_fit = CPOUpdate.step, ConnavEnv._step, torch.optim.LBFGS.step
    real_append, real_save, real_checkpoint = runlog.append_line, torch.save, runlog.save_checkpoint
    real_validate = training.validate

    def update(self, *args, **kwargs):
        count["update"] += 1
        out = real_update(self, *args, **kwargs)
        count["updated"] += 1
        count["steps"] = 0
        return out

    def step(self, tensordict):
        count["steps"] += 1
        if point == "collect" and count["updated"] == n - 1 and count["steps"] == 5:
            _die(marker, point)
        return real_step(self, tensordict)

    def fit(self, *args, **kwargs):
        if point == "update" and count["update"] == n:
            _die(marker, point)
        return real_fit(self, *args, **kwargs)

    def append_line(path, line):
        name = Path(path).name
        count[name] += 1
        target = {"metrics_row": "metrics.jsonl", "validation_row": "validation.jsonl"}.get(point)
        if name == target and count[name] == n:
            data = (line + "\n").encode()
            fd = os.open(path, os.O_WRONLY | os.O_APPEND)
            os.write(fd, data[:len(data) // 2])
            os.close(fd)
            _die(marker, point)
        real_append(path, line)

    def save(obj, f, *args, **kwargs):
        if point == "checkpoint" and str(getattr(f, "name", "")).endswith("checkpoint.pt.tmp"):
            count["checkpoint"] += 1
            if count["checkpoint"] == n:
                buf = io.BytesIO()
                real_save(obj, buf, *args, **kwargs)
                f.write(buf.getvalue()[:len(buf.getvalue()) // 2])
                f.flush()
                _die(marker, point)
        return real_save(obj, f, *args, **kwargs)

    def save_checkpoint(path, state):
        real_checkpoint(path, state)
        if point == "best_policy" and Path(path).name == training.BEST_POLICY_FILE:
            count["best"] += 1
            if count["best"] == n:
                _die(marker, point)

    def validate(*args, **kwargs):
        metrics = real_validate(*args, **kwargs)
        count["validate"] += 1
        if scores:
            metrics[training.SELECT_BY] = scores[count["validate"] - 1]
        return metrics

    CPOUpdate.step, ConnavEnv._step, torch.optim.LBFGS.step = update, step, fit
    runlog.append_line, torch.save, runlog.save_checkpoint, training.validate = (
        append_line, save, save_checkpoint, validate)


def _main(argv: list[str]) -> None:
    point, n, marker, scores, dashes, *train_args = argv
    assert dashes == "--"
    _install(point, int(n), Path(marker), [float(s) for s in scores.split(",") if s])
    from connav_rl import train

    sys.argv = ["connav_rl.train", *train_args]
    cli.cli(train.main)


# ----------------------------------------------------------------------------- the test


def _start(args: list[str], cwd: Path, point: str = "none", n: int = 0, scores: str = "") -> subprocess.Popen:
    cmd = [sys.executable, "-m", "tests.rl.test_faults", point, str(n), str(cwd / "killed_at"), scores or ",",
           "--", *args]
    return subprocess.Popen(cmd, cwd=cwd, env=_env(pythonpath=str(REPO)), stdin=subprocess.DEVNULL,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _finish(proc: subprocess.Popen, timeout: float = 600) -> tuple[int, str, str]:
    out, err = proc.communicate(timeout=timeout)
    return proc.returncode, out, err


def _csv_steps(run_dir: Path) -> dict[str, list[int]]:
    return {p.relative_to(run_dir / "csv").as_posix(): [int(line.split(",")[0]) for line in p.read_text().splitlines()]
            for p in sorted((run_dir / "csv").rglob("*.csv"))}


def _evaluate_best(run_dir: Path) -> dict:
    """The validation metrics of ``policy_best.pt`` on the run's validation maps."""
    from connav_rl import policy_eval as ev

    return ev.run(OmegaConf.structured(ev.EvalConfig(checkpoint=str(run_dir / "policy_best.pt"), out=None,
                                                     map_seed=schema.VALIDATION_SEED0, n_maps=3)))


@pytest.mark.slow
def test_a_run_killed_at_any_of_these_instants_resumes_with_nothing_lost_or_counted_twice(tmp_path):
    import math

    from connav_rl import training

    dirs = {name: tmp_path / name for name in SCENARIOS}
    procs = {}
    for name, (point, n, scores, _) in SCENARIOS.items():  # all at once: each costs an interpreter start
        dirs[name].mkdir()
        procs[name] = _start([*COMMON, f"hydra.run.dir={dirs[name] / 'run'}"], dirs[name], point, n, scores)
    before = {}
    for name, proc in procs.items():
        rc, _, err = _finish(proc)
        cwd = dirs[name]
        assert rc == -signal.SIGKILL and (cwd / "killed_at").read_text() == SCENARIOS[name][0], (name, rc, err[-2000:])
        run_dir = cwd / "run"
        state = runlog.load_checkpoint(run_dir / "checkpoint.pt")  # the last whole checkpoint
        before[name] = (state, runlog.read_rows(run_dir / "metrics.jsonl"),
                        runlog.read_rows(run_dir / "validation.jsonl"), (run_dir / "policy_best.pt").read_bytes())
        (cwd / "killed_at").unlink()
    for name, (_, _, _, scores) in SCENARIOS.items():  # resume: only the run directory is given
        run_dir = dirs[name] / "run"
        if scores:
            procs[name] = _start([f"resume={run_dir}"], dirs[name], scores=scores)
        else:
            procs[name] = subprocess.Popen([sys.executable, "-m", "connav_rl.train", f"resume={run_dir}"],
                                           cwd=dirs[name], env=_env(), stdin=subprocess.DEVNULL,
                                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    for name, proc in procs.items():
        rc, out, err = _finish(proc)
        assert rc == 0, (name, err[-3000:])
        run_dir = dirs[name] / "run"
        state, rows_then, val_then, best_then = before[name]
        done = state["updates"]
        assert 2 <= done < UPDATES and state["frames"] == FPB * done, name
        assert f"resumed from {run_dir / 'checkpoint.pt'} at update {done}" in out, name
        # metrics: one row per update, contiguous, those up to the checkpoint unchanged
        rows = runlog.read_rows(run_dir / "metrics.jsonl")
        assert [r["update"] for r in rows] == list(range(1, UPDATES + 1)), name
        assert [r["frames"] for r in rows] == [FPB * u for u in range(1, UPDATES + 1)], name
        assert rows[:done] == rows_then[:done], name
        assert all(a["wall_time"] < b["wall_time"] for a, b in zip(rows, rows[1:])), name
        # validation: once per multiple of validation.every, best flags and best_frames consistent
        val = runlog.read_rows(run_dir / "validation.jsonl")
        assert [v["frames"] for v in val] == [2 * FPB, 4 * FPB, 6 * FPB], name
        assert [v for v in val if v["update"] <= done] == [v for v in val_then if v["update"] <= done], name
        score, best_frames = -math.inf, None
        for v in val:
            assert v["best"] == (v[training.SELECT_BY] > score), (name, v)
            if v["best"]:
                score, best_frames = v[training.SELECT_BY], v["frames"]
            assert v["best_frames"] == best_frames, (name, v)
        final = runlog.load_checkpoint(run_dir / "checkpoint.pt")
        assert (final["updates"], final["frames"]) == (UPDATES, UPDATES * FPB), name
        assert final["validation"]["best_frames"] == best_frames and final["validation"]["score"] == score, name
        best = read_policy_file(run_dir / "policy_best.pt")["actor"]
        assert best.keys() == final["validation"]["best_actor"].keys(), name
        assert all(torch.equal(best[k], final["validation"]["best_actor"][k]) for k in best), name
        if SCENARIOS[name][3]:  # scripted scores: the best is still the checkpoint's, not the killed run's
            assert best_frames == 2 * FPB and (run_dir / "policy_best.pt").read_bytes() != best_then, name
            kept = state["validation"]["best_actor"]
            assert all(torch.equal(best[k], kept[k]) for k in best), name
        else:  # the file plays the validation maps exactly as its row says
            report, row = _evaluate_best(run_dir), next(v for v in val if v["frames"] == best_frames)
            for key in training.VALIDATION_METRICS:
                assert (math.isnan(report[key]) if row[key] is None else row[key] == pytest.approx(report[key])), (
                    name, key)
        # the CSV logger: each step once per file
        steps = _csv_steps(run_dir)
        assert steps["cpo_n4_s0/scalars/frames.csv"] == [FPB * u for u in range(1, UPDATES + 1)], name
        for file, values in steps.items():
            assert values == sorted(set(values)) and values[-1] <= UPDATES * FPB, (name, file, values)
        log = (run_dir / training.LOG_FILE).read_text()
        assert "resumed from" in log and f"[{UPDATES * FPB}/{UPDATES * FPB} frames" in log, name


if __name__ == "__main__":
    _main(sys.argv[1:])
