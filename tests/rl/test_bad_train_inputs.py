"""The README's table of bad training and evaluation input, run row by row.

The same scheme as ``tests/env/test_bad_inputs.py`` (whose `readme_rows` reads the table):
each row of the table between the ``bad-train-inputs`` markers names a case here, and the
case must give the kind of result and the message excerpt that the row states. ``exit 1``
is what the command line gives: the case runs the entry point's job through
`connav_rl.cli.run_job` (as ``python -m connav_rl.train`` does, with the command-line
options it names), and the message must be one line starting with ``error:``. A case about
a run directory checks that none of the run's files changed.
"""

from __future__ import annotations

import io
import math
import os
import pickle
import shutil
import sys
from pathlib import Path
from types import SimpleNamespace

import pytest
from omegaconf import OmegaConf

from connav_rl import cli, runlog, schema, training
from tests.env.test_bad_inputs import check_row, readme_rows
from tests.rl.test_train import FPB, TINY, _compose

START, END = "<!-- bad-train-inputs:start -->", "<!-- bad-train-inputs:end -->"
ROWS = readme_rows(START, END)

_TEMPLATE: dict[str, Path] = {}


def _trained(tmp_path: Path) -> Path:
    """A copy of a finished tiny run (3 robots, 2 updates, checkpointed after each, CSV logs)."""
    if "run" not in _TEMPLATE:
        import tempfile

        where = Path(tempfile.mkdtemp(prefix="connav_bad_inputs_")) / "run"
        training.run(_compose("algo=cpo", "n_robots=3", *TINY, f"total_frames={2 * FPB}", "checkpoint_every=1",
                              f"validation.every={FPB}", "logger=csv", "progress=lines"), where)
        _TEMPLATE["run"] = where
    run_dir = tmp_path / "run"
    shutil.copytree(_TEMPLATE["run"], run_dir)
    return run_dir


@pytest.fixture(scope="module", autouse=True)
def _drop_template():
    yield
    if "run" in _TEMPLATE:
        shutil.rmtree(_TEMPLATE.pop("run").parent, ignore_errors=True)


def _files(run_dir: Path) -> dict[str, bytes]:
    """The run's files, Hydra's records included (the log left out: Hydra opens it before the job)."""
    return {p.relative_to(run_dir).as_posix(): p.read_bytes() for p in sorted(run_dir.rglob("*"))
            if p.is_file() and p.name != training.LOG_FILE}


def _job(monkeypatch, run, cfg, output_dir: Path, overrides: list[str]) -> None:
    """Run an entry point's job as Hydra would start it for the command-line `overrides`."""
    from hydra.core.hydra_config import HydraConfig

    subdir = schema.resume_output_subdir(OmegaConf.select(cfg, "resume", default=None), "2026-01-01_00-00-00")
    (output_dir / subdir).mkdir(parents=True, exist_ok=True)  # Hydra writes its record first
    (output_dir / subdir / "overrides.yaml").write_text(OmegaConf.to_yaml(list(overrides)))
    hydra_cfg = SimpleNamespace(runtime=SimpleNamespace(output_dir=str(output_dir)), output_subdir=subdir,
                                overrides=SimpleNamespace(task=list(overrides)))
    monkeypatch.setattr(HydraConfig, "get", staticmethod(lambda: hydra_cfg))
    cli.run_job(run, cfg)


def _train(monkeypatch, tmp_path: Path, *overrides: str) -> None:
    """``python -m connav_rl.train <overrides>`` (run directory: the resumed one, else a new one)."""
    cfg = _compose(*overrides)
    output_dir = Path(schema.resume_run_dir(cfg.resume, str(tmp_path / "new")))
    _job(monkeypatch, training.run, cfg, output_dir, list(overrides))


def _refused_without_change(monkeypatch, tmp_path: Path, run_dir: Path, *overrides: str) -> None:
    before = _files(run_dir)
    try:
        _train(monkeypatch, tmp_path, *overrides)
    finally:
        assert _files(run_dir) == before, "a refused resume changed the run's files"


# ----------------------------------------------------------------------------------------
# The cases: one function per row.
# ----------------------------------------------------------------------------------------


def _corrupt(tmp_path: Path, monkeypatch, data: bytes) -> None:
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    (run_dir / "checkpoint.pt").write_bytes(data)
    (run_dir / "metrics.jsonl").write_text('{"update": 1, "frames": 64}\n')
    _refused_without_change(monkeypatch, tmp_path, run_dir, f"resume={run_dir}")


def resume_empty_checkpoint(tmp_path, monkeypatch):
    _corrupt(tmp_path, monkeypatch, b"")


def resume_cut_short_checkpoint(tmp_path, monkeypatch):
    whole = tmp_path / "whole.pt"
    runlog.save_checkpoint(whole, {"updates": 1, "frames": 64, "loss": {}})
    data = whole.read_bytes()
    _corrupt(tmp_path, monkeypatch, data[:len(data) // 2])


def resume_garbage_checkpoint(tmp_path, monkeypatch):
    _corrupt(tmp_path, monkeypatch, bytes(range(256)) * 4)


class _Payload:
    """A pickle that would create a file when unpickled."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (Path.touch, (self.marker,))


def resume_malicious_checkpoint(tmp_path, monkeypatch):
    marker = tmp_path / "pwned"
    try:
        _corrupt(tmp_path, monkeypatch, pickle.dumps({"updates": 1, "frames": 64, "x": _Payload(marker)}, protocol=2))
    finally:
        assert not marker.exists(), "the checkpoint's pickle was run"


def resume_not_a_checkpoint(tmp_path, monkeypatch):
    run_dir = tmp_path / "run"
    runlog.save_checkpoint(run_dir / "checkpoint.pt", {"weights": 1})  # e.g. some other torch file
    _refused_without_change(monkeypatch, tmp_path, run_dir, f"resume={run_dir}")


def resume_without_checkpoint(tmp_path, monkeypatch):
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    (run_dir / "metrics.jsonl").write_text('{"update": 1, "frames": 64}\n')  # killed before its first one
    _refused_without_change(monkeypatch, tmp_path, run_dir, f"resume={run_dir}")


def resume_changes_seed(tmp_path, monkeypatch):
    run_dir = _trained(tmp_path)
    _refused_without_change(monkeypatch, tmp_path, run_dir, f"resume={run_dir}", "seed=1")


def resume_run_dir_alone(tmp_path, monkeypatch):
    run_dir = _trained(tmp_path)
    rows = runlog.read_rows(run_dir / "metrics.jsonl")
    _train(monkeypatch, tmp_path, f"resume={run_dir}")  # nothing left to do: 2 of 2 updates
    resumed = OmegaConf.load(run_dir / "config.yaml")
    assert (resumed.n_robots, resumed.algo.name, resumed.num_envs, resumed.total_frames) == (3, "cpo", 2, 2 * FPB)
    assert runlog.read_rows(run_dir / "metrics.jsonl") == rows
    assert not (tmp_path / "new").exists()  # no other run directory


def resume_torn_rows(tmp_path, monkeypatch):
    run_dir = _trained(tmp_path)
    with (run_dir / "metrics.jsonl").open("ab") as f:
        f.write(b'{"update": 3, "frames": 192, "wall_ti')  # the write a kill cut short
    with (run_dir / "validation.jsonl").open("ab") as f:
        f.write(b'{"update": 3, "fr')
    _train(monkeypatch, tmp_path, f"resume={run_dir}", f"total_frames={3 * FPB}")
    text = (run_dir / "metrics.jsonl").read_text()
    assert text.endswith("\n")
    assert [r["update"] for r in runlog.read_rows(run_dir / "metrics.jsonl")] == [1, 2, 3]
    assert [r["frames"] for r in runlog.read_rows(run_dir / "validation.jsonl")] == [FPB, 2 * FPB, 3 * FPB]


def train_seed_negative(tmp_path, monkeypatch):
    _train(monkeypatch, tmp_path, "seed=-1")


def train_progress_unknown(tmp_path, monkeypatch):
    _train(monkeypatch, tmp_path, "progress=nope")


def progress_zero_columns(tmp_path, monkeypatch):
    import fcntl
    import pty
    import struct
    import termios

    master, slave = pty.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 24, 0, 0, 0))  # rows 24, columns 0
    out = io.StringIO()
    try:
        with os.fdopen(slave, "w") as tty, monkeypatch.context() as m:
            m.setattr(sys, "stderr", tty)
            m.setattr(sys, "stdout", out)
            progress = runlog.Progress(2 * FPB, mode="auto", every_s=math.inf, log_file=tmp_path / "train.log")
            for _ in range(2):
                progress.update(FPB, {"train/success_rate": 0.5})
            progress.close()
    finally:
        os.close(master)
    assert "[128/128 frames" in out.getvalue() and "success_rate=0.5" in out.getvalue()
    assert "[128/128 frames" in (tmp_path / "train.log").read_text()


def _evaluate(tmp_path, monkeypatch, **options) -> None:
    from connav_rl import policy_eval as ev

    def evaluated(*args, **kwargs):
        raise AssertionError("the maps were played before the output path was checked")

    monkeypatch.setattr(ev, "run_evaluation", evaluated)
    cfg = OmegaConf.structured(ev.EvalConfig(checkpoint="scripted", n_robots=2, n_maps=1, **options))
    _job(monkeypatch, ev.run, cfg, tmp_path, [f"{k}={v}" for k, v in options.items()])


def evaluate_gif_unwritable(tmp_path, monkeypatch):
    (tmp_path / "results").write_text("a file, not a folder")
    _evaluate(tmp_path, monkeypatch, out=None, gif=str(tmp_path / "results" / "team.gif"))


def evaluate_out_unwritable(tmp_path, monkeypatch):
    (tmp_path / "results").write_text("a file, not a folder")
    _evaluate(tmp_path, monkeypatch, out=str(tmp_path / "results" / "sub" / "eval.json"))


CASES = {name: fn for name, fn in list(globals().items())
         if callable(fn) and not name.startswith("_") and getattr(fn, "__module__", None) == __name__
         and name not in {"readme_rows", "check_row"}}


# ----------------------------------------------------------------------------------------
# The tests.
# ----------------------------------------------------------------------------------------


def test_every_case_has_a_row_and_every_row_a_case():
    rows = [case for case, _, _ in ROWS]
    assert len(rows) == len(set(rows)), "a case is listed twice"
    assert set(rows) == set(CASES)


@pytest.mark.parametrize("case, kind, excerpt", ROWS, ids=[r[0] for r in ROWS])
def test_readme_row(case, kind, excerpt, tmp_path, monkeypatch):
    message = check_row(CASES[case], kind, excerpt, tmp_path, monkeypatch)
    if kind == "exit 1":
        assert message.startswith("error: "), message
