"""Train the single-robot navigation expert pi_E with SAC (paper III-C): ``python -m connav_rl.train_expert``.

TorchRL all the way: `ConnavEnv` with ``n_robots=1`` on the ``random`` split (a fresh
map every episode), a `Collector`, a `TensorDictReplayBuffer`, `SACLoss` (twin Q,
automatic entropy tuning) and `SoftUpdate`. The run directory gets ``expert.pt`` (the
policy's state dict), ``expert.json`` (config, command, frames, wall time and the final
evaluation on the 100 unseen test maps; paths in it as `connav_rl.provenance` records
them), ``checkpoint.pt`` (for ``resume=<run dir>``) and the logs. Intermediate evaluations
use a validation range of maps (`connav_rl.expert_training.VALIDATION_SEED0`), never the
test maps. The options are the typed `connav_rl.schema.ExpertConfig` (``conf/expert.yaml``);
the training itself is `connav_rl.expert_training`.
"""

from __future__ import annotations

import hydra
from omegaconf import DictConfig

from connav_rl import cli, expert_training, schema

schema.register()


@hydra.main(version_base="1.3", config_path=schema.CONF_DIR, config_name="expert")
def main(cfg: DictConfig) -> None:
    """Hydra entry point (config errors become one line, see `connav_rl.cli.run_job`)."""
    cli.run_job(expert_training.run, cfg)


if __name__ == "__main__":
    cli.cli(main)
