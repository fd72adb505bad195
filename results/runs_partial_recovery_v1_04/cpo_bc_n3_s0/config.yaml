n_robots: 3
seed: 0
total_frames: 400000
num_envs: 16
expert: shipped
checkpoint_every: 10
resume: null
progress: 'False'
threads: 1
collect_ahead: true
algo:
  max_kl: 0.01
  damping: 0.1
  cg_iters: 10
  backtrack_coeff: 0.8
  max_backtracks: 10
  fvp_subsample: 5
  fisher: auto
  chunk_size: 1024
  debias_dual: true
  recovery_fraction: 0.4
  critic_lr: 0.1
  critic_iters: 20
  critic_history: 10
  critic_line_search: strong_wolfe
  lambda_e: 1.0
  constrained: true
  cost_limit: 0.1
  gamma: 0.99
  gamma_c: 0.95
  advantage: gae
  gae_lambda: 0.95
  cost_gae_lambda: null
  normalize_advantage: true
  center_cost_advantage: true
  cost_units: step
  cost_terminal: absorbing
  lagrangian_lr: 0.0
  name: cpo_bc
  frames_per_batch: 2048
  bc_pretrain:
    rounds: 4
    frames: 16384
    epochs: 5
    lr: 0.001
    minibatch: 1024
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
