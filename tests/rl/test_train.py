"""The training entry point through its real CLI: smoke runs, sweeps, resume, packaging, bad configs.

Every run is a subprocess of ``python -m connav_rl.train`` with a tiny budget (4 updates
of 64 team timesteps, 2 envs, 20-step episodes) and its own cwd, as a user would start
it. The BC algorithms get a small untrained expert written by the test (``expert=``),
so the tests do not depend on the shipped weights.
"""

from __future__ import annotations

import dataclasses
import io
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf
from tensordict import TensorDict

from connav_env.config import EnvConfig
from connav_rl import runlog, schema, training
from connav_rl.expert import ExpertNet, save_expert
from connav_rl.models import ModelConfig
from connav_rl.policy_file import read_policy_file
from connav_rl.resume import _resume_state, recorded_config, resumed_config
from connav_rl.training import episode_metrics

REPO = Path(__file__).resolve().parents[2]
FPB = 64
TINY = ["num_envs=2", f"algo.frames_per_batch={FPB}", "algo.critic_iters=2", "algo.cg_iters=3",
        "env.max_cycles=20", "threads=1", f"validation.every={2 * FPB}", "validation.n_maps=3",
        "algo.bc_pretrain.frames=32"]
"""A tiny run at the defaults otherwise: the warm start's 4 rounds included, 32 team timesteps each."""
PER_UPDATE = ("train/episode_reward", "train/episode_cost", "train/success_rate",
              "train/connectivity_rate", "train/kl", "train/cpo_case", "train/loss_bc",
              "timesteps_per_s")
"""Metrics every row has (each batch of 2 x 32 steps ends episodes of at most 20 steps)."""


def _env(home: Path | None = None, pythonpath: str | None = str(REPO)) -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("WANDB_", "HYDRA_"))}
    env.pop("PYTHONPATH", None)
    if pythonpath is not None:
        env["PYTHONPATH"] = pythonpath
    if home is not None:
        env["HOME"] = str(home)
        env.pop("XDG_CONFIG_HOME", None)
        env.pop("XDG_CACHE_HOME", None)
    return env


def _train(args: list[str], cwd: Path, env: dict | None = None, timeout: float = 300,
           popen: bool = False):
    cmd = [sys.executable, "-m", "connav_rl.train", *args]
    kwargs = {"cwd": cwd, "env": env or _env(), "stdin": subprocess.DEVNULL, "text": True}
    if popen:
        return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, **kwargs)
    proc = subprocess.run(cmd, capture_output=True, timeout=timeout, **kwargs)
    assert proc.returncode == 0, f"rc={proc.returncode}\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
    return proc


def _strict_json(text: str):
    def no_constant(name):
        raise ValueError(f"non-JSON constant {name}")

    return json.loads(text, parse_constant=no_constant)


def _rows(run_dir: Path) -> list[dict]:
    path = run_dir / "metrics.jsonl"
    return [_strict_json(line) for line in path.read_text().splitlines() if line.strip()]


def _check_run_dir(run_dir: Path, algo: str, updates: int, seed: int = 0) -> list[dict]:
    """The artifacts of a finished run: policy, resolved config, per-update metrics."""
    record = read_policy_file(run_dir / "policy.pt")
    policy = record["actor"]
    assert policy and all(isinstance(v, torch.Tensor) for v in policy.values())
    text = (run_dir / "config.yaml").read_text()
    assert "${" not in text  # resolved
    cfg = OmegaConf.create(text)
    assert (cfg.algo.name, cfg.seed, cfg.n_robots) == (algo, seed, 4)
    recorded = json.loads((run_dir / "env_config.json").read_text())  # every env constant
    assert recorded == dataclasses.asdict(EnvConfig(n_robots=4, **{k: v for k, v in cfg.env.items()
                                                                    if k != "split"}))
    rows = _rows(run_dir)
    # the policy file describes itself: the same constants, the default model, the run and its config
    assert {"n_robots": record["n_robots"], **record["env"]} == recorded
    assert record["model"] == {k: list(v) if isinstance(v, tuple) else v
                               for k, v in dataclasses.asdict(ModelConfig()).items()}
    assert (record["run"]["algo"], record["run"]["seed"]) == (algo, seed)
    assert (record["run"]["frames"], record["run"]["updates"]) == (rows[-1]["frames"], updates)
    assert record["run"]["config"] == OmegaConf.to_container(cfg) and record["provenance"] == {}
    assert [r["update"] for r in rows] == list(range(1, updates + 1))
    assert [r["frames"] for r in rows] == [FPB * u for u in range(1, updates + 1)]
    for row in rows:
        missing = [k for k in PER_UPDATE if k not in row]
        assert not missing, f"update {row['update']} lacks {missing}"
        assert 0 <= row["train/success_rate"] <= 1 and 0 <= row["train/connectivity_rate"] <= 1
        assert row["train/episode_cost"] >= 0 and row["timesteps_per_s"] > 0
        assert row["train/kl"] >= 0
        # CPOCase: 0-3 are the CPO cases, 4 the TRPO step (5, the partial recovery step, and 6, the held
        # policy, are off here)
        trpo = algo in ("trpo_bc", "trpo_lag_bc")
        assert row["train/cpo_case"] == 4 if trpo else row["train/cpo_case"] in (0, 1, 2, 3)
        assert ("train/lagrange_multiplier" in row) == (algo == "trpo_lag_bc")
        # travel time is reported exactly when some episode of the batch succeeded
        assert ("train/travel_time" in row) == (row["train/success_rate"] > 0)
    validation = [_strict_json(line) for line in (run_dir / "validation.jsonl").read_text().splitlines()]
    every = cfg.validation.every
    expected = sorted({f for f in range(every, FPB * updates + 1, every)} | {FPB * updates})
    assert [v["frames"] for v in validation] == expected  # each multiple of `every`, and the end
    assert all(0 <= v[k] <= 1 for v in validation for k in ("success_rate", "connected_success_rate"))
    assert (run_dir / "policy_best.pt").is_file()
    return rows


@pytest.fixture(scope="module")
def expert_path(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("expert") / "expert.pt"
    torch.manual_seed(0)
    save_expert(ExpertNet(EnvConfig(n_robots=1)), path)
    return path


# ---------------------------------------------------------------------------- smoke runs


@pytest.mark.parametrize("algo", ["cpo", "trpo_bc", "cpo_bc", "trpo_lag_bc"])
def test_smoke_run_of_each_algo_writes_the_artifacts(algo, tmp_path, expert_path):
    run_dir = tmp_path / "run"
    args = [f"algo={algo}", "total_frames=256", *TINY, f"hydra.run.dir={run_dir}"]
    if algo != "cpo":
        args.append(f"expert={expert_path}")
    home = tmp_path / "home"
    home.mkdir()
    if algo == "cpo":  # the default logger: wandb, offline, no account, WANDB_MODE unset
        env = _env(home=home)
    else:
        args.append("logger=csv")
        env = None
    proc = _train(args, cwd=tmp_path, env=env)
    rows = _check_run_dir(run_dir, algo, updates=4)
    bc = [r["train/loss_bc"] for r in rows]
    assert all(v == 0 for v in bc) if algo == "cpo" else all(v > 0 for v in bc)
    summary = _strict_json(proc.stdout.strip().splitlines()[-1])
    assert summary["frames"] == 256 and summary["update"] == 4
    assert "[256/256 frames" in proc.stdout  # plain progress lines (not a terminal)
    assert f"run directory: {run_dir}" in proc.stdout  # where the outputs are, said at the start
    log = (run_dir / "train.log").read_text()  # the progress lines and the summary, not an empty file
    assert "[256/256 frames" in log and log.strip().splitlines()[-1] == proc.stdout.strip().splitlines()[-1]
    if algo == "cpo":
        offline = list((run_dir / "wandb").glob("offline-run-*"))
        assert len(offline) == 1, list(run_dir.rglob("*"))
        record = next(offline[0].glob("run-*.wandb")).read_bytes()  # the offline run's log
        assert b"train/success_rate" in record and b"n_robots" in record  # metrics and config
        assert "wandb login" not in proc.stderr.lower() and "api key" not in proc.stderr.lower()
        assert not (home / ".netrc").exists()
        assert f"wandb offline run {offline[0].name.rsplit('-', 1)[-1]}: {offline[0]}" in proc.stdout
        assert f"wandb sync {offline[0]}" in proc.stdout
    else:
        assert list((run_dir / "csv").rglob("*.csv"))
        assert f"csv logs: {run_dir / 'csv'}" in proc.stdout


def test_episode_metrics_against_a_hand_made_batch():
    # 2 envs x 3 steps; env 0 succeeds at t=1 after 40 steps, env 1 fails at t=2 (cost 3)
    done = torch.tensor([[0, 1, 0], [0, 0, 1]], dtype=torch.bool)[..., None]
    success = torch.tensor([[0, 1, 0], [0, 0, 0]], dtype=torch.bool)[..., None]
    nxt = TensorDict({
        "done": done, "success": success, "collision": ~success & done,
        "episode_length": torch.tensor([[39, 40, 1], [7, 8, 9]])[..., None],
        "episode_cost": torch.tensor([[0.0, 0.0, 0.0], [1.0, 2.0, 3.0]])[..., None],
        "episode_reward": torch.tensor([[5.0, 100.0, 0.0], [-1.0, -2.0, -50.0]])[..., None],
    }, batch_size=[2, 3])
    out = episode_metrics(TensorDict({"next": nxt}, batch_size=[2, 3]), dt=0.1)
    assert out["train/episode_reward"] == pytest.approx(25.0)
    assert out["train/episode_cost"] == pytest.approx(1.5)
    assert out["train/success_rate"] == 0.5 and out["train/connectivity_rate"] == 0.5
    assert out["train/travel_time"] == pytest.approx(4.0)
    assert out["train/episodes"] == 2
    no_success = nxt.clone()
    no_success.set("success", torch.zeros_like(success))
    assert "train/travel_time" not in episode_metrics(TensorDict({"next": no_success}, [2, 3]), 0.1)


# ---------------------------------------------------------------------------- sweeps


def _without_timings(rows: list[dict]) -> list[dict]:
    return [{k: v for k, v in r.items() if k not in ("wall_time", "timesteps_per_s") and not k.startswith("time_")}
            for r in rows]


def _sweep(sweep: Path, launcher: list[str], seeds: str, tmp_path: Path, expert: Path) -> dict[int, list[dict]]:
    """A two-job multirun with the default (wandb) logger; the rows of each job by seed."""
    home = tmp_path / f"home_{sweep.name}"
    home.mkdir()
    _train(["--multirun", "algo=cpo_bc", f"seed={seeds}", *launcher, "total_frames=128", *TINY,
            f"expert={expert}", f"hydra.sweep.dir={sweep}"], cwd=tmp_path, env=_env(home=home))
    dirs = sorted(p for p in sweep.iterdir() if p.is_dir())
    assert [d.name for d in dirs] == ["cpo_bc_n4_s0", "cpo_bc_n4_s1"]
    rows, wandb_ids = {}, set()
    for seed, run_dir in enumerate(dirs):
        rows[seed] = _check_run_dir(run_dir, "cpo_bc", updates=2, seed=seed)
        assert f"seed={seed}" in (run_dir / ".hydra" / "overrides.yaml").read_text()
        offline = list((run_dir / "wandb").glob("offline-run-*"))  # its own logger run
        assert len(offline) == 1
        wandb_ids.add(offline[0].name.rsplit("-", 1)[-1])
        ckpt = runlog.load_checkpoint(run_dir / "checkpoint.pt")
        assert ckpt["config"]["seed"] == seed and ckpt["logger_id"] in wandb_ids
    assert len(wandb_ids) == 2  # one wandb run per job
    # different seeds, different maps and actions
    assert [r["train/episode_reward"] for r in rows[0]] != [r["train/episode_reward"] for r in rows[1]]
    assert [r["train/kl"] for r in rows[0]] != [r["train/kl"] for r in rows[1]]
    return rows


@pytest.mark.slow
def test_multirun_jobs_are_isolated_on_joblib_and_in_one_process(tmp_path, expert_path):
    # joblib: each job in its own worker process, in parallel
    parallel = _sweep(tmp_path / "joblib", ["hydra/launcher=joblib", "hydra.launcher.n_jobs=2"], "0,1",
                      tmp_path, expert_path)
    # Hydra's basic launcher runs the jobs one after another in this one process: the job of
    # seed 0 runs after the one of seed 1 and must still train exactly as in a fresh process
    serial = _sweep(tmp_path / "basic", [], "1,0", tmp_path, expert_path)
    for seed in (0, 1):
        assert _without_timings(serial[seed]) == _without_timings(parallel[seed]), seed


@pytest.mark.slow
def test_submitit_local_launcher_runs_a_job(tmp_path):
    sweep = tmp_path / "sweep"
    _train(["--multirun", "algo=cpo", "seed=3", "hydra/launcher=submitit_local",
            "hydra.launcher.timeout_min=10", "hydra.launcher.cpus_per_task=${threads}",
            "total_frames=128", *TINY, "logger=none", f"hydra.sweep.dir={sweep}"], cwd=tmp_path)
    _check_run_dir(sweep / "cpo_n4_s3", "cpo", updates=2, seed=3)
    logs = list((sweep / ".submitit").rglob("*_log.out"))
    assert len(logs) == 1 and '"frames": 128' in logs[0].read_text()


def test_slurm_preset_composes(tmp_path):
    proc = _train(["hydra/launcher=slurm", "--cfg", "hydra", "-p", "hydra.launcher"], cwd=tmp_path)
    launcher = OmegaConf.create(proc.stdout)
    assert launcher._target_.endswith("SlurmLauncher")
    assert launcher.timeout_min > 0 and launcher.tasks_per_node == 1
    assert OmegaConf.to_container(launcher)["cpus_per_task"] == "${threads}"  # one job's threads


# ---------------------------------------------------------------------------- kill and resume


def _wait_rows(path: Path, n: int, proc: subprocess.Popen, timeout: float = 180) -> None:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if path.is_file() and len([r for r in path.read_text().splitlines() if r.strip()]) >= n:
            return
        if proc.poll() is not None:
            raise AssertionError(f"the run ended early (rc={proc.returncode}):\n{proc.stderr.read()[-3000:]}")
        time.sleep(0.02)
    raise AssertionError(f"no {n} metrics rows after {timeout} s")


def _kill(proc: subprocess.Popen) -> None:
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=30)
    proc.stdout.close()
    proc.stderr.close()


@pytest.mark.slow
def test_sigkill_then_resume_loses_no_update(tmp_path):
    total_updates = 10
    common = ["algo=cpo", f"total_frames={FPB * total_updates}", *TINY, "checkpoint_every=1",
              "logger=none"]
    first = tmp_path / "first"
    proc = _train([*common, f"hydra.run.dir={first}"], cwd=tmp_path, popen=True)
    _wait_rows(first / "metrics.jsonl", 2, proc)
    _kill(proc)
    before = _rows(first)
    state = torch.load(first / "checkpoint.pt", weights_only=True)  # loads under weights_only
    done = state["updates"]
    assert 1 <= done < total_updates and state["frames"] == FPB * done
    assert set(state) >= {"loss", "frames", "updates", "wall_time", "rng", "config"}
    assert any("critic" in k for k in state["loss"]) and any("actor" in k for k in state["loss"])
    assert len(before) in (done, done + 1)  # a row may be written just before its checkpoint

    # resume into a new directory: the rows up to the checkpoint come along, the rest is redone
    second = tmp_path / "second"
    proc = _train([*common, f"resume={first}", f"hydra.run.dir={second}"], cwd=tmp_path)
    rows = _check_run_dir(second, "cpo", updates=total_updates)
    assert rows[:done] == before[:done]  # no completed update lost or changed
    assert rows[done]["wall_time"] > rows[done - 1]["wall_time"]  # counters continue
    final = torch.load(second / "checkpoint.pt", weights_only=True)
    assert (final["updates"], final["frames"]) == (total_updates, FPB * total_updates)
    assert _strict_json(proc.stdout.strip().splitlines()[-1])["frames"] == FPB * total_updates


def _wandb_steps(offline_dir: Path) -> tuple[str, list[int]]:
    """The run id and the history steps of a wandb offline run (its ``run-<id>.wandb`` log).

    The file is wandb's record log: a 7-byte header, then 32 KiB blocks of records, each a
    7-byte header (checksum, little-endian length, kind: 1 whole, 2 first, 3 middle, 4 last)
    and a part of one protobuf `Record`.
    """
    from wandb.proto import wandb_internal_pb2

    data = next(offline_dir.glob("run-*.wandb")).read_bytes()
    block, pos, buf, run_id, steps = 32768, 7, b"", None, []
    while pos + 7 <= len(data):
        if block - pos % block < 7:  # the rest of a block is padding
            pos += block - pos % block
            continue
        length, kind = int.from_bytes(data[pos + 4:pos + 6], "little"), data[pos + 6]
        chunk, pos = data[pos + 7:pos + 7 + length], pos + 7 + length
        buf = chunk if kind in (1, 2) else buf + chunk
        if kind in (1, 4):
            record = wandb_internal_pb2.Record()
            record.ParseFromString(buf)
            if record.WhichOneof("record_type") == "history":
                steps.append(record.history.step.num)
            elif record.WhichOneof("record_type") == "run":
                run_id = record.run.run_id
    return run_id, steps


def test_resume_alone_continues_in_the_run_directory_and_the_wandb_run(tmp_path):
    home = tmp_path / "home"
    home.mkdir()
    env = _env(home=home)
    # the default run directory, runs/<algo>_n<N>_s<seed>/<time>, and the default logger (wandb)
    _train(["algo=cpo", f"total_frames={2 * FPB}", *TINY, "checkpoint_every=1"], cwd=tmp_path, env=env)
    (run_dir,) = (tmp_path / "runs" / "cpo_n4_s0").iterdir()
    with (run_dir / "metrics.jsonl").open("a") as f:
        f.write('{"update": 3, "frames": 192, "train/kl"')  # a row a kill cut short
    proc = _train([f"resume={run_dir}", f"total_frames={4 * FPB}"], cwd=tmp_path, env=env)
    assert [p.name for p in (tmp_path / "runs" / "cpo_n4_s0").iterdir()] == [run_dir.name]  # one directory
    _check_run_dir(run_dir, "cpo", updates=4)  # the run's own options: 4 robots, cpo, the tiny budget
    assert "algo=cpo" in (run_dir / ".hydra" / "overrides.yaml").read_text()  # the first job's record kept
    (resume_record,) = (run_dir / ".hydra").glob("resume-*")
    assert f"resume={run_dir}" in (resume_record / "overrides.yaml").read_text()
    out = proc.stdout
    assert f"run directory: {run_dir}" in out and f"resumed from {run_dir / 'checkpoint.pt'} at update 2" in out
    # wandb: the same run id continues at the global step frames, so no step is logged twice
    offline = sorted((run_dir / "wandb").glob("offline-run-*"))
    assert len(offline) == 2 and f"wandb sync {offline[1]}" in out
    (first_id, first), (second_id, second) = (_wandb_steps(d) for d in offline)
    assert first_id == second_id == runlog.load_checkpoint(run_dir / "checkpoint.pt")["logger_id"]
    assert first == [FPB, 2 * FPB] and second == [3 * FPB, 4 * FPB]
    log = (run_dir / "train.log").read_text()  # both jobs' progress and summaries
    assert f"[{2 * FPB}/{2 * FPB} frames" in log and f"[{4 * FPB}/{4 * FPB} frames" in log
    assert log.count('"run_dir"') == 2


def test_rows_are_appended_whole_and_a_torn_last_line_is_dropped(tmp_path):
    path = tmp_path / "rows.jsonl"
    runlog.append_row(path, {"update": 1, "x": math.nan})
    runlog.append_row(path, {"update": 2, "x": 1.5})
    assert runlog.read_rows(path) == [{"update": 1, "x": None}, {"update": 2, "x": 1.5}]
    with path.open("ab") as f:
        f.write(b'{"update": 3, "x": 2')  # cut by a kill
    assert runlog.read_rows(path) == [{"update": 1, "x": None}, {"update": 2, "x": 1.5}]
    with path.open("ab") as f:
        f.write(b'.5}')  # even a cut row that parses is not whole without its newline
    assert len(runlog.read_rows(path)) == 2
    path.write_text('{"update": 1}\n{"upd\n{"update": 3}\n')  # a bad line inside: not a torn write
    with pytest.raises(ValueError, match=r"rows\.jsonl, line 2: not a JSON row"):
        runlog.read_rows(path)


def test_csv_logs_are_cut_to_the_checkpoint(tmp_path):
    src = tmp_path / "a" / "csv"
    scalars = src / "cpo_n4_s0" / "scalars"
    scalars.mkdir(parents=True)
    (scalars / "train").mkdir()
    (scalars / "train" / "kl.csv").write_text("64,0.1\n128,0.2\n192,0.3\n25")  # 192: after the checkpoint
    (scalars / "frames.csv").write_text("64,64.0\n128,128.0\n")
    dst = tmp_path / "b" / "csv"
    (dst / "old").mkdir(parents=True)
    (dst / "old" / "stale.csv").write_text("1,1\n")  # another run's file
    runlog.keep_csv_scalars(src, dst, 128)  # resumed into another directory: copied, cut
    assert (dst / "cpo_n4_s0" / "scalars" / "train" / "kl.csv").read_text() == "64,0.1\n128,0.2\n"
    assert not (dst / "old" / "stale.csv").exists()
    runlog.keep_csv_scalars(src, src, 64)  # in place
    assert (scalars / "train" / "kl.csv").read_text() == "64,0.1\n"
    assert (scalars / "frames.csv").read_text() == "64,64.0\n"


def _fake_run(path: Path, seed: int, rows: list[dict]) -> None:
    path.mkdir(parents=True)
    (path / "config.yaml").write_text(OmegaConf.to_yaml({"algo": {"name": "cpo_bc", "cost_limit": 0.1},
                                                         "n_robots": 3, "seed": seed}))
    (path / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))


def test_plots_count_a_run_and_its_continuation_in_another_directory_once(tmp_path, capsys):
    from types import SimpleNamespace

    from connav_rl import plots, reporting

    def rows(seed, updates, redo=None):
        return [{"update": u, "frames": FPB * u, "wall_time": 1.0 + u + seed / 10 + (0.5 if redo and u >= redo else 0),
                 "train/episode_reward": float(u)} for u in updates]

    _fake_run(tmp_path / "runs" / "a", 0, rows(0, range(1, 4)))  # killed after update 3
    # resumed from its checkpoint at update 2 into another directory: rows 1-2 copied, then 3-6 redone
    _fake_run(tmp_path / "runs" / "b", 0, rows(0, range(1, 3)) + rows(0, range(3, 7), redo=3))
    _fake_run(tmp_path / "runs" / "c", 1, rows(1, range(1, 7)))  # another seed
    _fake_run(tmp_path / "runs" / "d", 0, [{**r, "wall_time": r["wall_time"] + 0.01} for r in rows(0, range(1, 7))])
    runs = plots._select_runs(SimpleNamespace(runs=[str(tmp_path / "runs")], n_robots=None, algos=None))
    assert sorted(r.path.name for r in runs) == ["b", "c", "d"]  # d: the same seed run again, not resumed
    assert f"left out: {tmp_path / 'runs' / 'a'} (continued by {tmp_path / 'runs' / 'b'}" in capsys.readouterr().err
    with (tmp_path / "runs" / "c" / "metrics.jsonl").open("a") as f:
        f.write('{"update": 7, "fra')  # a run still writing its row
    assert len(reporting.read_run(tmp_path / "runs" / "c").rows) == 6


def _compose(*overrides: str):
    schema.register()
    with initialize_config_dir(config_dir=schema.CONF_DIR, version_base="1.3"):
        return compose("config", overrides=list(overrides))


def test_resume_in_place_drops_the_rows_after_the_checkpoint(tmp_path):
    cfg = _compose("algo=cpo", f"resume={tmp_path}")
    saved = OmegaConf.to_container(cfg, resolve=True)
    runlog.save_checkpoint(tmp_path / "checkpoint.pt", {"updates": 2, "frames": 128, "config": saved})
    rows = [{"update": u, "frames": FPB * u} for u in (1, 2, 3)]  # update 3 was not checkpointed
    metrics = tmp_path / "metrics.jsonl"
    metrics.write_text("".join(json.dumps(r) + "\n" for r in rows))
    state = _resume_state(cfg, metrics)
    assert state["updates"] == 2 and _rows(tmp_path) == rows[:2]
    elsewhere = tmp_path / "new" / "metrics.jsonl"  # resuming into another directory copies them
    elsewhere.parent.mkdir()
    _resume_state(cfg, elsewhere)
    assert _rows(elsewhere.parent) == rows[:2] and _rows(tmp_path) == rows[:2]


def test_resume_drops_the_validation_rows_after_the_checkpoint(tmp_path):
    cfg = _compose("algo=cpo", f"resume={tmp_path}")
    runlog.save_checkpoint(tmp_path / "checkpoint.pt", {"updates": 2, "frames": 128,
                                                        "config": OmegaConf.to_container(cfg, resolve=True)})
    rows = [{"update": u, "frames": FPB * u, "connected_success_rate": 0.1 * u} for u in (1, 2, 3)]
    (tmp_path / "validation.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    elsewhere = tmp_path / "new"
    elsewhere.mkdir()
    (elsewhere / "validation.jsonl").write_text("stale\n")  # replaced by the checkpoint's rows
    for where in (elsewhere, tmp_path):  # into another directory (copied), then in place
        _resume_state(cfg, where / "metrics.jsonl")
        kept = [json.loads(x) for x in (where / "validation.jsonl").read_text().splitlines()]
        assert kept == rows[:2]
    # a source without validation rows leaves none behind in the destination
    (tmp_path / "validation.jsonl").unlink()
    _resume_state(cfg, elsewhere / "metrics.jsonl")
    assert not (elsewhere / "validation.jsonl").exists()
    # the validation maps must match: a best score is only comparable on the same maps
    with pytest.raises(schema.ConfigError, match=r"^resume: the checkpoint was trained with validation="):
        _resume_state(_compose("algo=cpo", "validation.n_maps=50", f"resume={tmp_path}"), tmp_path / "m.jsonl")
    _resume_state(_compose("algo=cpo", "validation.every=10000", f"resume={tmp_path}"), tmp_path / "m.jsonl")


def _scripted_validation(scores: list[float], seen: list[dict]):
    """A stand-in for `training.validate`: returns `scores` in turn, recording the actor it saw."""
    calls = iter(scores)

    def fake(actor, n_robots, validation, env_kwargs):
        seen.append({k: v.detach().clone() for k, v in actor.state_dict().items()})
        return {k: next(calls) if k == training.SELECT_BY else 0.0 for k in training.VALIDATION_METRICS}

    return fake


def test_policy_best_is_the_actor_of_the_first_highest_validation_and_survives_resume(
        tmp_path, expert_path, monkeypatch):
    seen: list[dict] = []
    monkeypatch.setattr(training, "validate", _scripted_validation([0.2, 0.5, 0.5, 0.1, 0.4, 0.3], seen))
    base = ["algo=trpo_bc", f"expert={expert_path}", *TINY, f"validation.every={FPB}", "logger=none",
            "progress=false", "checkpoint_every=4"]
    run_dir = tmp_path / "run"
    training.run(_compose(*base, "total_frames=256"), run_dir)
    best_file = read_policy_file(run_dir / "policy_best.pt")
    best = best_file["actor"]
    rows = [json.loads(x) for x in (run_dir / "validation.jsonl").read_text().splitlines()]
    assert [r["best"] for r in rows] == [True, True, False, False]  # a tie keeps the earlier actor
    assert [r["best_frames"] for r in rows] == [64, 128, 128, 128]
    assert len(seen) == 4 and seen[1].keys() == best.keys()
    assert all(torch.equal(best[k], seen[1][k]) for k in best)
    assert not all(torch.equal(seen[1][k], seen[3][k]) for k in best)  # the actor did change since
    final = read_policy_file(run_dir / "policy.pt")["actor"]
    assert all(torch.equal(final[k], seen[3][k]) for k in final)  # the last validation saw the final actor
    # resumed for 2 more updates: neither 0.4 nor 0.3 beats 0.5, so the restored file stays
    (run_dir / "policy_best.pt").unlink()  # the checkpoint restores it
    training.run(_compose(*base, "total_frames=384", f"resume={run_dir}"), run_dir)
    rows = [json.loads(x) for x in (run_dir / "validation.jsonl").read_text().splitlines()]
    assert [r["best"] for r in rows] == [True, True, False, False, False, False]
    restored = read_policy_file(run_dir / "policy_best.pt")
    best = restored["actor"]
    assert all(torch.equal(best[k], seen[1][k]) for k in best)
    # the weights' frames and updates, and the validation that selected them, survive the resume
    assert (best_file["run"]["frames"], best_file["run"]["updates"]) == (128, 2)
    assert best_file["provenance"] == {"best_validation": {training.SELECT_BY: 0.5, "frames": 128, "updates": 2}}
    assert restored["provenance"] == best_file["provenance"]
    assert {k: v for k, v in restored["run"].items() if k != "config"} == {
        k: v for k, v in best_file["run"].items() if k != "config"}


def test_validation_rows_match_the_evaluate_command_on_the_same_maps(tmp_path, expert_path):
    from connav_rl import policy_eval as ev

    run_dir = tmp_path / "run"
    _train(["algo=cpo_bc", f"expert={expert_path}", "total_frames=128", *TINY, "logger=none",
            f"hydra.run.dir={run_dir}"], cwd=tmp_path)
    row = json.loads((run_dir / "validation.jsonl").read_text().splitlines()[-1])
    assert row["frames"] == 128
    report = ev.run(OmegaConf.structured(ev.EvalConfig(checkpoint=str(run_dir / "policy.pt"), out=None,
                                                       map_seed=schema.VALIDATION_SEED0, n_maps=3)))
    assert report["max_cycles"] == 20  # the run's episode length
    for key in training.VALIDATION_METRICS:
        if row[key] is None:  # NaN in strict JSON
            assert math.isnan(report[key]), key
        else:
            assert row[key] == pytest.approx(report[key]), key


def test_resume_accepts_a_checkpoint_older_than_a_new_option_at_its_default(tmp_path):
    saved = OmegaConf.to_container(_compose("algo=cpo"), resolve=True)
    del saved["algo"]["cost_gae_lambda"]  # a checkpoint written before the option existed
    runlog.save_checkpoint(tmp_path / "checkpoint.pt", {"updates": 1, "frames": 64, "config": saved})
    assert _resume_state(_compose("algo=cpo", f"resume={tmp_path}"), tmp_path / "m.jsonl")["updates"] == 1
    with pytest.raises(schema.ConfigError, match=r"^resume: the checkpoint was trained with algo="):
        _resume_state(_compose("algo=cpo", "algo.cost_gae_lambda=0.5", f"resume={tmp_path}"),
                      tmp_path / "m.jsonl")


def test_a_config_older_than_the_warm_start_ran_without_one():
    """Options whose default changed since they were added take the value the old run had."""
    saved = OmegaConf.to_container(_compose("algo=cpo_bc"), resolve=True)
    del saved["algo"]["bc_pretrain"], saved["algo"]["lambda_e_fade"]  # written before both options
    then = recorded_config(saved)
    assert then["algo"]["bc_pretrain"] == {**saved_defaults("algo.bc_pretrain"), "rounds": 0, "epochs": 4,
                                           "teacher": "expert"}
    assert then["algo"]["lambda_e_fade"] == 0  # added at its default of today
    saved["algo"]["bc_pretrain"] = {"rounds": 4, "frames": 16384, "epochs": 5, "lr": 1e-3, "minibatch": 1024}
    assert recorded_config(saved)["algo"]["bc_pretrain"]["teacher"] == "expert"  # before the teacher option
    today = OmegaConf.to_container(_compose("algo=cpo_bc"), resolve=True)
    assert recorded_config(today) == today  # a config of today is complete
    resumed = resumed_config(_compose("algo=cpo_bc", "resume=x"), {**saved, "resume": None}, given=["resume"])
    assert resumed.algo.bc_pretrain.teacher == "expert" and resumed.algo.bc_pretrain.rounds == 4


def saved_defaults(section: str) -> dict:
    """Today's defaults of a config section (``algo.bc_pretrain``)."""
    node = OmegaConf.to_container(OmegaConf.structured(schema.TrainConfig), resolve=True)
    for key in section.split("."):
        node = node[key]
    return node


def test_resume_rejects_another_task_or_a_missing_checkpoint(tmp_path):
    saved = OmegaConf.to_container(_compose("algo=cpo", "n_robots=3"), resolve=True)
    runlog.save_checkpoint(tmp_path / "checkpoint.pt", {"updates": 1, "frames": 64, "config": saved})
    metrics = tmp_path / "new.jsonl"
    with pytest.raises(schema.ConfigError, match=r"^resume: the checkpoint was trained with n_robots=3, "
                                                  r"this run has n_robots=4"):
        _resume_state(_compose("algo=cpo", f"resume={tmp_path}"), metrics)
    with pytest.raises(schema.ConfigError, match=r"^resume: the checkpoint was trained with algo="):
        _resume_state(_compose("algo=trpo_bc", "n_robots=3", f"resume={tmp_path}"), metrics)
    with pytest.raises(schema.ConfigError, match=r"^resume: no checkpoint at"):
        _resume_state(_compose(f"resume={tmp_path / 'nothing'}"), metrics)
    assert not metrics.exists()


def test_checkpoint_rng_state_roundtrips_under_weights_only(tmp_path):
    torch.manual_seed(3)
    np.random.seed(4)
    np.random.standard_normal()  # leaves a cached gaussian in the legacy state
    runlog.save_checkpoint(tmp_path / "c.pt", {"rng": runlog.rng_state(), "n": 1})
    expected = torch.rand(3), np.random.standard_normal(3), np.random.rand()
    runlog.set_rng_state(runlog.load_checkpoint(tmp_path / "c.pt")["rng"])
    got = torch.rand(3), np.random.standard_normal(3), np.random.rand()
    assert torch.equal(expected[0], got[0])
    np.testing.assert_array_equal(expected[1], got[1])
    assert expected[2] == got[2]
    assert not (tmp_path / "c.pt.tmp").exists()


# ---------------------------------------------------------------------------- packaging


def _config_source(run_dir: Path) -> str:
    hydra_cfg = OmegaConf.load(run_dir / ".hydra" / "hydra.yaml")
    return next(s.path for s in hydra_cfg.hydra.runtime.config_sources if s.provider == "main")


@pytest.mark.slow
def test_built_wheel_runs_from_outside_the_repo(tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(REPO / name, src / name)
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", "*.nbi", "*.nbc")
    for name in ("connav_env", "connav_rl", "conf"):
        shutil.copytree(REPO / name, src / name, ignore=ignore)
    dist = tmp_path / "dist"
    pip = [sys.executable, "-m", "pip", "--disable-pip-version-check", "-q"]
    subprocess.run([*pip, "wheel", "--no-deps", "--no-build-isolation", "-w", str(dist), str(src)],
                   check=True, capture_output=True, timeout=300)
    wheel = next(dist.glob("connav_env-*.whl"))
    shipped = {n.removeprefix("connav_rl/conf/") for n in zipfile.ZipFile(wheel).namelist()
               if n.startswith("connav_rl/conf/") and n.endswith(".yaml")}
    in_repo = {p.relative_to(REPO / "conf").as_posix() for p in (REPO / "conf").rglob("*.yaml")}
    assert shipped == in_repo
    site = tmp_path / "site"
    subprocess.run([*pip, "install", "--no-deps", "--target", str(site), str(wheel)],
                   check=True, capture_output=True, timeout=300)
    cwd = tmp_path / "elsewhere"
    cwd.mkdir()
    env = _env(pythonpath=str(site))
    where = subprocess.run([sys.executable, "-c", "import connav_rl.schema as c; print(c.__file__, c.CONF_DIR)"],
                           cwd=cwd, env=env, capture_output=True, text=True, check=True).stdout.split()
    assert all(Path(p).is_relative_to(site) for p in where), where
    run_dir = cwd / "run"
    _train(["algo=cpo", "total_frames=128", *TINY, "logger=csv", f"hydra.run.dir={run_dir}"], cwd=cwd, env=env)
    _check_run_dir(run_dir, "cpo", updates=2)
    assert Path(_config_source(run_dir)) == site / "connav_rl" / "conf"


def test_editable_install_runs_from_outside_the_repo(tmp_path):
    env = _env(pythonpath=None)
    where = subprocess.run([sys.executable, "-c", "import connav_rl; print(connav_rl.__file__)"],
                           cwd=tmp_path, env=env, capture_output=True, text=True)
    assert where.returncode == 0 and Path(where.stdout.strip()).is_relative_to(REPO), (
        "the README installs connav_env in editable mode from this checkout")
    run_dir = tmp_path / "run"
    _train(["algo=cpo", "total_frames=128", *TINY, "logger=none", f"hydra.run.dir={run_dir}"],
           cwd=tmp_path, env=env)
    _check_run_dir(run_dir, "cpo", updates=2)
    assert Path(_config_source(run_dir)) == REPO / "conf"


# ---------------------------------------------------------------------------- bad configs

BAD = {
    "algo=foo": "algo",
    "n_robots=1": "n_robots",
    "total_frames=-5": "total_frames",
    "algo.cost_limit=-0.1": "algo.cost_limit",
    "foo=1": "foo",
    "+foo=1": "foo",
    "n_robots=abc": "n_robots",
    "algo.lagrangian_lr=0.01": "algo.lagrangian_lr",  # with algo=cpo_bc (constrained)
    "algo.cost_gae_lambda=1.5": "algo.cost_gae_lambda",
    "validation.map_seed=100050": "validation.map_seed",  # inside the test split
    "seed=-1": "seed",
    "progress=nope": "progress",
}


@pytest.mark.parametrize(("override", "message"), [
    ("validation.every=-1", r"^validation\.every must be >= 0"),
    ("validation.n_maps=0", r"^validation\.n_maps must be >= 1"),
    ("validation.map_seed=-3", r"^validation\.map_seed must be >= 0"),
    ("validation.map_seed=99990", r"^validation\.map_seed: the maps 99990\.\.100089 meet the test split"),
    ("validation.map_seed=100099", r"^validation\.map_seed: the maps 100099\.\.100198 meet the test split"),
])
def test_bad_validation_options_are_named(override, message):
    with pytest.raises(schema.ConfigError, match=message):
        schema.validate_train(_compose(override))


@pytest.mark.parametrize(("override", "message"), [
    ("algo.cost_units=trajectory", r"^algo\.cost_units must be step or episode"),
    ("algo.cost_terminal=stop", r"^algo\.cost_terminal must be continue, end or absorbing, got .stop."),
    ("algo.recovery_fraction=0", r"^algo\.recovery_fraction must be in \(0, 1\], got 0"),
    ("algo.recovery_fraction=1.5", r"^algo\.recovery_fraction must be in \(0, 1\], got 1\.5"),
    ("algo.infeasible_step=stay", r"^algo\.infeasible_step must be one of recovery, hold, got .stay."),
])
def test_bad_constraint_options_are_named(override, message):
    with pytest.raises(schema.ConfigError, match=message):
        schema.validate_train(_compose(override))


@pytest.mark.parametrize(("override", "message"), [
    ("algo.lambda_e_fade=-1", r"^algo\.lambda_e_fade must be >= 0 \(0: a constant lambda_e\), got -1"),
    ("algo=cpo algo.lambda_e_fade=1000", r"^algo\.lambda_e_fade=1000 fades the BC term, which algo cpo"),
])
def test_bad_fade_options_are_named(override, message):
    with pytest.raises(schema.ConfigError, match=message):
        schema.validate_train(_compose(*override.split()))


def test_faded_lambda_e_by_hand():
    assert training.faded_lambda_e(0.1, 0, 10**9) == 0.1  # off: the paper's constant lambda_e
    assert training.faded_lambda_e(0.1, 1000, 0) == 0.1
    assert training.faded_lambda_e(0.1, 1000, 250) == pytest.approx(0.075)
    assert training.faded_lambda_e(0.1, 1000, 1000) == 0.0
    assert training.faded_lambda_e(0.1, 1000, 5000) == 0.0


def test_a_faded_bc_term_is_logged_per_update_and_its_error_still_measured(tmp_path, expert_path):
    cfg = _compose("algo=cpo_bc", f"expert={expert_path}", *TINY, "validation.every=0", "logger=none",
                   "progress=false", f"total_frames={4 * FPB}", "algo.lambda_e=0.1",
                   f"algo.lambda_e_fade={2 * FPB}")
    training.run(cfg, tmp_path / "run")
    rows = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert [r["train/lambda_e"] for r in rows] == pytest.approx([0.1, 0.05, 0.0, 0.0])  # frames 0, 64, 128, 192
    assert all(r["train/bc_mse"] > 0 for r in rows)
    assert [r["train/loss_bc"] for r in rows] == pytest.approx([0.1 * r["train/bc_mse"] * (1 - i / 2) if i < 2
                                                               else 0.0 for i, r in enumerate(rows)])


def test_pooled_cost_by_hand():
    assert training.pooled_cost([(0.1, 2048.0)]) == pytest.approx(0.1)  # one batch: its own J_c
    assert training.pooled_cost([(0.1, 2048.0), (0.3, 2048.0)]) == pytest.approx(0.2)
    assert training.pooled_cost([(1.0, 1.0), (0.0, 3.0)]) == pytest.approx(0.25)  # per episode: 1 of 4 episodes
    with pytest.raises(ValueError, match=r"^window: needs a batch"):
        training.pooled_cost([])


def test_bad_cost_window_is_named():
    with pytest.raises(schema.ConfigError, match=r"^algo\.cost_window must be >= 1 \(1: each batch's own J_c\), got 0"):
        schema.validate_train(_compose("algo.cost_window=0"))


def test_a_pooled_cost_decides_the_step_logs_both_estimates_and_survives_resume(tmp_path, expert_path):
    base = ["algo=cpo_bc", f"expert={expert_path}", *TINY, "validation.every=0", "logger=none",
            "progress=false", "checkpoint_every=1", "algo.cost_window=3"]
    run_dir = tmp_path / "run"
    training.run(_compose(*base, f"total_frames={4 * FPB}"), run_dir)
    state = torch.load(run_dir / "checkpoint.pt", weights_only=True)
    rows = _rows(run_dir)
    j_c = [r["train/J_c"] for r in rows]
    assert [pair[0] for pair in state["cost_window"]] == pytest.approx(j_c[-3:])  # the last 3 batches
    assert [pair[1] for pair in state["cost_window"]] == [FPB] * 3  # per step: team timesteps
    training.run(_compose(*base, f"total_frames={6 * FPB}", f"resume={run_dir}"), run_dir)
    rows = _rows(run_dir)
    j_c = [r["train/J_c"] for r in rows]
    assert len(rows) == 6 and len(set(j_c)) > 1  # the batches' own estimates differ
    for k, row in enumerate(rows):  # the window runs on across the resume at update 4
        pooled = sum(j_c[max(0, k - 2):k + 1]) / len(j_c[max(0, k - 2):k + 1])
        assert row["train/J_c_window"] == pytest.approx(pooled), k
        assert row["train/constraint_violation"] == pytest.approx(pooled - 0.02), k  # the step's c
    for k in (1, 2, 3, 5):  # the measured change stays that of the batches' own estimates
        assert rows[k]["train/J_c_change"] == pytest.approx(j_c[k] - j_c[k - 1]), k
    assert rows[4]["train/J_c_change"] is None  # NaN: no previous batch in the resumed process
    # train/J_c is the quantity of a run without the window: its first update pools one batch,
    # so both runs take the same first step and collect the same second batch
    plain = tmp_path / "plain"
    training.run(_compose(*base[:-1], f"total_frames={2 * FPB}"), plain)
    assert [r["train/J_c"] for r in _rows(plain)] == pytest.approx(j_c[:2])
    assert "train/J_c_window" not in _rows(plain)[0]


def test_centred_critic_inputs_reach_the_fits_and_leave_the_first_step_alone(tmp_path, expert_path):
    base = ["algo=cpo_bc", f"expert={expert_path}", *TINY, "validation.every=0", "logger=none",
            "progress=false", f"total_frames={2 * FPB}"]
    runs = {}
    for centre in (False, True):
        run_dir = tmp_path / f"centre_{centre}"
        training.run(_compose(*base, f"algo.critic_centre_inputs={str(centre).lower()}"), run_dir)
        state = torch.load(run_dir / "checkpoint.pt", weights_only=True)["loss"]
        centres = {k: v for k, v in state.items() if ".centre" in k}
        assert len(centres) == 6  # three linear layers in each of V and V_c
        assert all(bool(v.any()) == centre for v in centres.values()), centre
        runs[centre] = _rows(run_dir)
    # centring keeps every output, so the first update's advantages, step and the second batch
    # are those of the plain fit; the critics fitted after the first update are not
    assert [r["train/J_c"] for r in runs[True]] == pytest.approx([r["train/J_c"] for r in runs[False]])
    assert runs[True][0]["train/ev_cost_critic"] == pytest.approx(runs[False][0]["train/ev_cost_critic"])
    assert runs[True][1]["train/ev_critic"] != pytest.approx(runs[False][1]["train/ev_critic"])


def test_critic_batches_fit_the_critics_on_the_last_batches_together(tmp_path, expert_path, monkeypatch):
    from connav_rl.objectives.cpo_update import CPOUpdate

    keys = [("agents", "observation"), ("agents", "value_target"), ("agents", "cost_value_target")]
    seen = []
    fit = CPOUpdate.fit_critics

    def recording(self, tensordict):
        seen.append([tensordict.get(key).clone() for key in keys])
        return fit(self, tensordict)

    monkeypatch.setattr(CPOUpdate, "fit_critics", recording)
    base = ["algo=cpo_bc", f"expert={expert_path}", *TINY, "validation.every=0", "logger=none",
            "progress=false", "checkpoint_every=1"]
    training.run(_compose(*base, f"total_frames={4 * FPB}", "algo.critic_batches=3"), tmp_path / "pooled")
    pooled, seen[:] = list(seen), []
    training.run(_compose(*base, f"total_frames={2 * FPB}"), tmp_path / "plain")
    plain, seen[:] = list(seen), []
    n = plain[0][0].shape[0]  # the num_envs rows of one batch
    # fit k sees batches max(1, k - 2)..k, oldest first, each with the targets of its own update
    assert [fit_data[0].shape[0] for fit_data in pooled] == [n, 2 * n, 3 * n, 3 * n]
    for new, old in zip(pooled[3], pooled[2]):
        torch.testing.assert_close(new[:2 * n], old[n:], rtol=0, atol=0)
    # the first fit is the plain one, so the first step and the second batch are too: the
    # second fit holds the plain run's first two batches, inputs and targets
    for k, (pooled_x, x0, x1) in enumerate(zip(pooled[1], plain[0], plain[1])):
        torch.testing.assert_close(pooled_x, torch.cat([x0, x1]), rtol=0, atol=0, msg=keys[k])
    rows_pooled, rows_plain = _rows(tmp_path / "pooled"), _rows(tmp_path / "plain")
    assert [r["train/J_c"] for r in rows_pooled[:2]] == pytest.approx([r["train/J_c"] for r in rows_plain])
    # a resumed run fits on the batches the checkpoint kept, then on its own
    training.run(_compose(*base, f"total_frames={5 * FPB}", "algo.critic_batches=3",
                          f"resume={tmp_path / 'pooled'}"), tmp_path / "pooled")
    (resumed,) = seen
    assert resumed[0].shape[0] == 3 * n
    for new, old in zip(resumed, pooled[3]):
        torch.testing.assert_close(new[:2 * n], old[n:], rtol=0, atol=0)
    message = r"^algo\.critic_batches must be >= 1 \(1: the critics fit their own batch\), got 0"
    with pytest.raises(schema.ConfigError, match=message):
        schema.validate_train(_compose("algo.critic_batches=0"))


def test_critic_data_survives_the_checkpoint_format():
    td = TensorDict({"agents": TensorDict({"observation": torch.rand(4, 5, 3, 7)}, batch_size=[4, 5, 3]),
                     "x": torch.rand(4, 5)}, batch_size=[4, 5])
    state = training.critic_data_state([td, td * 2])
    buffer = io.BytesIO()
    torch.save({"critic_data": state}, buffer)
    buffer.seek(0)
    back = training.critic_data_from_state(torch.load(buffer, weights_only=True)["critic_data"])
    assert len(back) == 2 and back[0].batch_size == td.batch_size
    for restored, original in zip(back, [td, td * 2]):
        assert set(restored.keys(True, True)) == {("agents", "observation"), "x"}
        for key in restored.keys(True, True):
            assert torch.equal(restored.get(key), original.get(key)), key
    assert training.critic_data_from_state(training.critic_data_state([])) == []


def test_constraint_options_reach_the_loss_and_the_update_log_on_the_real_env(tmp_path, expert_path):
    cfg = _compose("algo=cpo_bc", f"expert={expert_path}", *TINY, "algo.cost_units=episode",
                   "algo.cost_terminal=end", "algo.debias_dual=false", "algo.recovery_fraction=0.5",
                   "algo.infeasible_step=hold")
    _, loss, update, _ = training.build(cfg)
    assert (loss.cost_units, loss.cost_terminal, update.debias_dual) == ("episode", "end", False)
    assert update.recovery_fraction == 0.5 and update.infeasible_step == "hold"
    cfg = _compose("algo=cpo_bc", f"expert={expert_path}", *TINY, "validation.every=0", "logger=none",
                   "progress=false", "total_frames=128")
    _, loss, update, _ = training.build(cfg)
    assert (loss.cost_units, loss.cost_terminal, update.debias_dual) == ("step", "continue", True)
    row = training.run(cfg, tmp_path / "run")
    assert row["frames"] == 128 and 0.0 <= row["train/J_c"] <= 1.0  # per step: a fraction
    for key in ("train/r_dual", "train/s_dual", "train/action_speed", "train/expert_speed",
                "train/predicted_cost_change", "train/predicted_kl", "train/cpo_case"):
        assert math.isfinite(row[key]), key
    assert 0.0 < row["train/expert_speed"] <= 0.7 + 1e-6
    assert not (tmp_path / "run" / "validation.jsonl").exists()  # validation.every=0: off


def test_scripted_teacher_labels_the_batch_with_the_go_to_goal_controller(tmp_path, monkeypatch):
    from connav_env.controllers import go_to_goal
    from connav_rl.expert import ControllerTeacher
    from connav_rl.objectives.cpo_update import CPOUpdate

    cfg = _compose("algo=trpo_bc", "expert=scripted", *TINY, "validation.every=0", "logger=none",
                   "progress=false", "total_frames=64")
    env, _, _, teacher = training.build(cfg)
    assert isinstance(teacher, ControllerTeacher)
    seen = []
    real_step = CPOUpdate.step

    def spy(self, batch, *args, **kwargs):
        seen.append(batch.clone())
        return real_step(self, batch, *args, **kwargs)

    monkeypatch.setattr(CPOUpdate, "step", spy)
    training.run(cfg, tmp_path / "run")
    (batch,) = seen
    obs = batch.get(("agents", "observation")).numpy()
    expected = go_to_goal(obs, env.cfg)  # the controller on the team's raw observations
    np.testing.assert_allclose(batch.get(("agents", "expert_action")).numpy(), expected, rtol=1e-6, atol=1e-6)
    assert np.abs(expected).max() > 0


def test_the_final_policy_is_written_atomically(tmp_path, monkeypatch):
    written = []
    real_save = runlog.save_checkpoint

    def spy(path, state):
        written.append(Path(path).name)
        real_save(path, state)

    monkeypatch.setattr(runlog, "save_checkpoint", spy)
    cfg = _compose("algo=cpo", *TINY, "validation.every=0", "logger=none", "progress=false", "total_frames=64")
    training.run(cfg, tmp_path / "run")
    assert "policy.pt" in written  # through save_checkpoint: a temporary file renamed over the old one
    assert sorted(p.name for p in (tmp_path / "run").glob("*.tmp")) == []


def test_validation_ranges_beside_the_test_split_pass():
    schema.validate_train(_compose("validation.map_seed=99900"))  # 99900..99999
    schema.validate_train(_compose("validation.map_seed=100100", "validation.every=0"))


def test_bad_configs_fail_at_start_in_one_line(tmp_path):
    procs = {}
    for i, override in enumerate(BAD):  # all at once: each costs an interpreter start
        cwd = tmp_path / f"case{i}"
        cwd.mkdir()
        procs[override] = (cwd, _train([override, "logger=none", f"hydra.run.dir={cwd / 'run'}"],
                                       cwd=cwd, popen=True))
    for override, option in BAD.items():
        cwd, proc = procs[override]
        out, err = proc.communicate(timeout=180)
        lines = err.strip().splitlines()
        assert proc.returncode != 0, override
        assert len(lines) == 1 and lines[0].startswith("error: "), (override, err)
        assert option in lines[0], (override, lines[0])
        assert not list(cwd.rglob("metrics.jsonl")) and "frames" not in out, override


# ---------------------------------------------------------------------------- progress


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_progress_bar_on_a_terminal_plain_lines_otherwise(monkeypatch, capsys):
    metrics = {"train/episode_reward": 1.5, "train/success_rate": 0.25}
    terminal = _Terminal()
    monkeypatch.setattr(sys, "stderr", terminal)
    bar = runlog.Progress(256, mode="auto")
    for _ in range(4):
        bar.update(64, metrics)
    bar.close()
    drawn = terminal.getvalue()
    assert "256/256" in drawn and "success_rate=0.25" in drawn and "\r" in drawn
    assert capsys.readouterr().out == ""

    monkeypatch.setattr(sys, "stderr", io.StringIO())  # not a terminal
    lines = runlog.Progress(256, initial=64, mode="auto", every_s=math.inf)
    for _ in range(3):
        lines.update(64, metrics)
    lines.close()
    printed = capsys.readouterr().out.splitlines()
    # the first update and the last one (an hour between lines would print none in between)
    assert len(printed) == 2 and printed[0].startswith("[128/256 frames") and printed[1].startswith("[256/256")
    assert "episode_reward=1.5" in printed[1] and "\r" not in "".join(printed)
    assert sys.stderr.getvalue() == ""


def test_collecting_ahead_while_the_critics_fit_gives_the_same_run(tmp_path, expert_path):
    """collect_ahead=true collects batch k+1 in a thread during batch k's critic fits; the
    policy has stepped before, so every batch, step and metric is the sequential run's."""
    rows = {}
    for ahead in (False, True):
        cfg = _compose("algo=cpo_bc", f"expert={expert_path}", *TINY, "validation.every=0", "logger=none",
                       "progress=false", f"total_frames={3 * FPB}", f"collect_ahead={str(ahead).lower()}")
        training.run(cfg, tmp_path / f"run_{ahead}")
        lines = (tmp_path / f"run_{ahead}" / "metrics.jsonl").read_text().splitlines()
        rows[ahead] = [json.loads(line) for line in lines]
    assert len(rows[True]) == 3 and all(r["time_collect"] > 0 for r in rows[True])
    assert _without_timings(rows[True]) == _without_timings(rows[False])
    policies = [read_policy_file(tmp_path / f"run_{a}" / "policy.pt")["actor"] for a in (False, True)]
    for k in policies[0]:
        assert torch.equal(policies[0][k], policies[1][k]), k
