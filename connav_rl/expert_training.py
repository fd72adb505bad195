"""SAC training of the single-robot expert pi_E (paper III-C): the library of ``python -m connav_rl.train_expert``.

`run` trains per a `connav_rl.schema.ExpertConfig`: `ConnavEnv` with ``n_robots=1``, a
`Collector`, a `TensorDictReplayBuffer`, `SACLoss` and `SoftUpdate`, one Adam over actor,
twin Q and log alpha; it writes the expert (`connav_rl.expert.save_expert`), its metadata
and the checkpoints into the run directory (listed with the command,
`connav_rl.train_expert`). `flatten_agents` turns a team batch into one transition per
robot; `episode_metrics` gives the metrics of the episodes that ended in a batch.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDict
from torchrl.collectors import Collector
from torchrl.data import Bounded, LazyTensorStorage, TensorDictReplayBuffer
from torchrl.objectives import SACLoss, SoftUpdate, ValueEstimators

from connav_env.config import EnvConfig
from connav_env.evaluation import evaluate
from connav_rl import runlog, schema
from connav_rl.envs import ConnavEnv
from connav_rl.expert import Expert, ExpertNet, make_expert_actor, make_qvalue, save_expert
from connav_rl.provenance import portable_command, portable_tree

VALIDATION_SEED0 = 200_000
"""First seed of the validation maps used for evaluations during training (not test maps)."""


def flatten_agents(batch: TensorDict) -> TensorDict:
    """One transition per robot: ``[B, T]`` collector data with ``agents`` ``[B, T, N]`` -> ``[B*T*N]``."""
    agents, nxt = batch.get("agents"), batch.get(("next", "agents"))
    flat = TensorDict(
        {("agents", "observation"): agents.get("observation"),
         ("agents", "action"): agents.get("action"),
         ("next", "agents", "observation"): nxt.get("observation"),
         ("next", "agents", "reward"): nxt.get("reward"),
         ("next", "agents", "done"): nxt.get("done"),
         ("next", "agents", "terminated"): nxt.get("terminated")},
        batch_size=agents.batch_size,
    )
    return flat.reshape(-1)


def episode_metrics(batch: TensorDict) -> dict:
    """Metrics of the episodes that ended in a collector batch (empty dict if none did)."""
    nxt = batch.get("next")
    done = nxt.get("done").squeeze(-1)
    if not done.any():
        return {}
    success = nxt.get("success").squeeze(-1)[done].float()
    collision = nxt.get("collision").squeeze(-1)[done].float()
    return {"train/episode_reward": nxt.get("episode_reward").squeeze(-1)[done].mean().item(),
            "train/success_rate": success.mean().item(),
            "train/collision_rate": collision.mean().item(),
            "train/episode_length": nxt.get("episode_length").squeeze(-1)[done].mean().item(),
            "train/episodes": float(done.sum().item())}


def _policy_fn(net: ExpertNet):
    expert = Expert(net)

    def act(obs: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return expert(torch.from_numpy(obs)).numpy()

    return act


def run(cfg: DictConfig, run_dir: str | Path) -> dict:
    """Train an expert per `cfg` (an `ExpertConfig`) in `run_dir`; returns the metadata."""
    schema.validate_expert(cfg)
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    runlog.setup_process(cfg.threads, cfg.seed)
    env_cfg = EnvConfig(n_robots=1, max_cycles=cfg.max_cycles)
    env = ConnavEnv(cfg.num_envs, seed=cfg.seed, n_robots=1, split=cfg.split,
                    max_cycles=cfg.max_cycles)
    net = ExpertNet(env_cfg)
    actor = make_expert_actor(env_cfg, net)
    # the single robot's action spec: the target entropy is -dim(a) = -2, not -(B * 2)
    single_action = Bounded(-env_cfg.max_speed, env_cfg.max_speed, shape=(2,))
    loss = SACLoss(actor, make_qvalue(env_cfg), num_qvalue_nets=2, loss_function="l2",
                   action_spec=single_action)
    loss.set_keys(reward=("agents", "reward"), done=("agents", "done"),
                  terminated=("agents", "terminated"))
    loss.make_value_estimator(ValueEstimators.TD0, gamma=cfg.gamma)
    target = SoftUpdate(loss, tau=cfg.tau)
    # one Adam over actor, twin Q and log alpha: each loss term reaches only its own part
    optim = {"all": torch.optim.Adam(loss.parameters(), lr=cfg.lr)}
    frames, updates, start_wall = 0, 0, 0.0
    ckpt_path = run_dir / "checkpoint.pt"
    resume = cfg.resume
    if resume:
        path = Path(resume)
        state = runlog.load_checkpoint(path / "checkpoint.pt" if path.is_dir() else path)
        loss.load_state_dict(state["loss"])
        for name, opt in optim.items():
            opt.load_state_dict(state["optim"][name])
        frames, updates, start_wall = state["frames"], state["updates"], state["wall_time"]
        runlog.set_rng_state(state["rng"])
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(cfg.buffer_size),
                                    batch_size=cfg.batch_size)
    warmup = max(cfg.init_random_frames - frames, 0)
    collector = Collector(env, actor, frames_per_batch=cfg.frames_per_batch,
                          total_frames=cfg.total_frames - frames, init_random_frames=warmup,
                          auto_register_policy_transforms=False)
    logger = runlog.make_logger(cfg.logger, run_dir, exp_name=f"expert_seed{cfg.seed}")
    progress = runlog.Progress(cfg.total_frames, frames, cfg.progress)
    t0 = time.perf_counter()
    next_eval = (frames // cfg.eval_every + 1) * cfg.eval_every
    for k, batch in enumerate(collector):
        frames += batch.numel()
        buffer.extend(flatten_agents(batch))
        metrics = episode_metrics(batch)
        if len(buffer) >= min(cfg.init_random_frames, cfg.batch_size * 4):
            for _ in range(cfg.updates_per_batch):
                out = loss(buffer.sample())
                total = out["loss_actor"] + out["loss_qvalue"] + out["loss_alpha"]
                for opt in optim.values():
                    opt.zero_grad()
                total.backward()
                for opt in optim.values():
                    opt.step()
                target.step()
                updates += 1
            metrics.update({"train/loss_qvalue": out["loss_qvalue"].item(),
                            "train/loss_actor": out["loss_actor"].item(),
                            "train/alpha": out["alpha"].item()})
        wall = start_wall + time.perf_counter() - t0
        metrics["train/frames_per_s"] = frames / max(wall, 1e-9)
        if frames >= next_eval:
            next_eval += cfg.eval_every
            val = evaluate(_policy_fn(net), n_robots=1, map_seed=VALIDATION_SEED0,
                           n_maps=cfg.eval_maps, max_cycles=cfg.max_cycles)
            metrics.update({f"val/{key}": val[key] for key in
                            ("success_rate", "collision_rate", "travel_time")})
        if k % cfg.logger.log_every == 0:
            runlog.log_metrics(logger, metrics, frames)
        progress.update(batch.numel(), {k2: v for k2, v in metrics.items()
                                        if "success" in k2 or "reward" in k2})
        if (k + 1) % cfg.checkpoint_every == 0:
            runlog.save_checkpoint(ckpt_path, {
                "loss": loss.state_dict(), "optim": {n: o.state_dict() for n, o in optim.items()},
                "frames": frames, "updates": updates, "wall_time": wall, "rng": runlog.rng_state()})
    collector.shutdown()
    progress.close()
    wall = start_wall + time.perf_counter() - t0
    test = evaluate(_policy_fn(net), n_robots=1, split="test", n_maps=100,
                    max_cycles=cfg.max_cycles)
    summary = {k: test[k] for k in ("success_rate", "collision_rate", "timeout_rate",
                                    "travel_time", "connectivity_rate")}
    runlog.log_metrics(logger, {f"test/{k}": v for k, v in summary.items()}, frames)
    runlog.finish_logger(logger)
    meta = {
        "command": portable_command("python -m connav_rl.train_expert", sys.argv[1:]),
        "config": portable_tree(OmegaConf.to_container(cfg, resolve=True)),
        "seed": cfg.seed, "frames": frames, "updates": updates, "wall_time_s": wall,
        "test_split_evaluation": summary,
    }
    save_expert(net, run_dir / "expert.pt", meta)
    runlog.save_checkpoint(ckpt_path, {
        "loss": loss.state_dict(), "optim": {n: o.state_dict() for n, o in optim.items()},
        "frames": frames, "updates": updates, "wall_time": wall, "rng": runlog.rng_state()})
    print(json.dumps({"run_dir": str(run_dir), **summary, "frames": frames,
                      "wall_time_s": round(wall, 1)}))
    return meta
