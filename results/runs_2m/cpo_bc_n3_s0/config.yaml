n_robots: 3
seed: 0
total_frames: 2000000
num_envs: 16
expert: shipped
checkpoint_every: 10
resume: results/runs/cpo_bc_n3_s0
progress: 'False'
threads: 1
collect_ahead: true
algo:
  name: cpo_bc
  constrained: true
  lambda_e: 1.0
  frames_per_batch: 2048
  max_kl: 0.01
  cost_limit: 0.1
  gamma: 0.99
  gamma_c: 0.999
  critic_lr: 0.1
  critic_iters: 20
  damping: 0.1
  cg_iters: 10
  advantage: gae
  gae_lambda: 0.95
  cost_gae_lambda: null
  fvp_subsample: 5
  fisher: auto
  cost_units: step
  cost_terminal: continue
  debias_dual: true
  lagrangian_lr: 0.0
env:
  split: train
  max_cycles: 300
validation:
  every: 50000
  n_maps: 100
  map_seed: 200000
logger:
  backend: csv
  project: connav
  mode: offline
  log_every: 1
