# Training of the shared team policy (paper, Algorithm 1; Table II defaults but the deviations of the
# README, "Deviations from the paper": among them the lambda2 warm start and d = 0.02 per step):
#   python -m connav_rl.train algo=cpo_bc n_robots=4 [seed=0] [total_frames=2000000]
#   python -m connav_rl.train --multirun algo=cpo,trpo_bc,cpo_bc n_robots=3,4,5 seed=0,1,2
#   add hydra/launcher=joblib (local processes) or hydra/launcher=slurm (SLURM via submitit,
#   sized per job: conf/hydra/launcher/slurm.yaml; plain submitit_slurm works too)
#   resume a killed run: python -m connav_rl.train resume=<run dir> (it continues in that
#   directory with the run's options; total_frames, checkpoint_every, progress, threads,
#   logger.* and validation.every may be given anew, any other option must keep its value)
defaults:
  - train_schema
  - algo: cpo_bc
  - logger: wandb
  - _self_

hydra:
  run:
    # a resumed run continues in the checkpoint's own directory (connav_rl.schema.resume_run_dir)
    dir: ${connav_run_dir:${resume},runs/${algo.name}_n${n_robots}_s${seed}/${now:%Y-%m-%d_%H-%M-%S}}
  output_subdir: ${connav_hydra_subdir:${resume},${now:%Y-%m-%d_%H-%M-%S}}
  sweep:
    dir: multirun/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${algo.name}_n${n_robots}_s${seed}
  job:
    chdir: false
