"""experiments/sweep.sh: which jobs it trains, skips or resumes (training replaced by a stub)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[2] / "experiments" / "sweep.sh"


@pytest.fixture()
def sweep(tmp_path):
    """Run sweep.sh on jobs lines with a PYTHON that runs `-c` snippets and records the rest."""
    stub = tmp_path / "python"
    stub.write_text(f'#!/usr/bin/env bash\nif [ "$1" = -c ]; then exec {sys.executable} "$@"; fi\n'
                    'echo "$*" >> "$TRAIN_CALLS"\n')
    stub.chmod(0o755)
    runs, calls = tmp_path / "runs", tmp_path / "calls.txt"
    runs.mkdir()

    def run(lines: list[str]) -> tuple[str, list[str]]:
        jobs = tmp_path / "jobs.txt"
        jobs.write_text("# a comment\n\n" + "\n".join(lines) + "\n")
        env = {**os.environ, "PYTHON": str(stub), "RUNS_DIR": str(runs), "JOBS": "1",
               "TRAIN_CALLS": str(calls)}
        out = subprocess.run(["bash", str(SCRIPT), str(jobs)], env=env, capture_output=True,
                             text=True, check=True).stdout
        return out, calls.read_text().splitlines() if calls.exists() else []

    return run, runs


def _metrics(run_dir: Path, frames: int) -> None:
    run_dir.mkdir(parents=True, exist_ok=True)
    rows = [{"frames": 2048, "update": 1}, {"frames": frames, "update": 2}]
    (run_dir / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))


def test_a_new_job_is_trained_with_its_overrides(sweep):
    run, runs = sweep
    out, calls = run(["cpo_bc 3 0 4096 algo.lambda_e=0.1"])
    assert f"start {runs}/cpo_bc_n3_s0" in out
    assert len(calls) == 1
    call = calls[0].split()
    assert call[:2] == ["-m", "connav_rl.train"]
    for arg in ("algo=cpo_bc", "n_robots=3", "seed=0", "total_frames=4096", "algo.lambda_e=0.1",
                "threads=1", f"hydra.run.dir={runs}/cpo_bc_n3_s0"):
        assert arg in call
    assert not any(a.startswith("resume=") for a in call)


def test_finished_runs_are_skipped_with_or_without_their_weights(sweep):
    run, runs = sweep
    (runs / "cpo_n3_s0").mkdir()
    (runs / "cpo_n3_s0" / "policy.pt").write_bytes(b"")
    _metrics(runs / "cpo_n3_s1", 4096)  # finished, weights not here (a fresh checkout)
    out, calls = run(["cpo 3 0 4096", "cpo 3 1 4096"])
    assert calls == []
    assert f"skip {runs}/cpo_n3_s0" in out
    assert f"skip {runs}/cpo_n3_s1 (finished; its weights are not here)" in out
    assert (runs / "cpo_n3_s1" / "metrics.jsonl").read_text().count("\n") == 2  # untouched


def test_an_unfinished_run_resumes_from_its_checkpoint_or_starts_again(sweep):
    run, runs = sweep
    _metrics(runs / "cpo_n4_s0", 2048)
    (runs / "cpo_n4_s0" / "checkpoint.pt").write_bytes(b"")
    _metrics(runs / "cpo_n4_s1", 2048)  # cut before its first checkpoint
    _metrics(runs / "cpo_n4_s2", 8192)  # finished, but a checkpoint says it may go on
    (runs / "cpo_n4_s2" / "checkpoint.pt").write_bytes(b"")
    _, calls = run(["cpo 4 0 4096", "cpo 4 1 4096", "cpo 4 2 4096"])
    assert len(calls) == 3
    assert f"resume={runs}/cpo_n4_s0" in calls[0].split()
    assert not any(a.startswith("resume=") for a in calls[1].split())
    assert f"resume={runs}/cpo_n4_s2" in calls[2].split()
