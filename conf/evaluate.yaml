# Deterministic evaluation on unseen maps (paper IV-A; options: connav_rl/evaluate.py):
#   python -m connav_rl.evaluate checkpoint=<run dir | checkpoint.pt | policy.pt | shipped | expert | scripted>
#       [n_robots=4] [n_maps=100] [map_seed=S] [max_cycles=300] [out=eval.json] [gif=episode.gif gif_map=0]
# Writes nothing but `out` (and `gif`): no Hydra output directory, no log file.
defaults:
  - evaluate_schema
  - override hydra/job_logging: none
  - override hydra/hydra_logging: none
  - _self_

hydra:
  output_subdir: null
  run:
    dir: .
  sweep:
    dir: .
    subdir: .
  job:
    chdir: false
  help:
    app_name: connav_rl.evaluate
    template: |-
      python -m connav_rl.evaluate [option=value ...]: one deterministic episode per map, the paper's
      success rate, connectivity rate and travel time, written as JSON (docs: connav_rl/evaluate.py).

      checkpoint: a run directory, checkpoint.pt, policy.pt, shipped, expert or scripted
      n_robots: team size (default: the run's; 4 for shipped, expert, scripted)
      n_maps, map_seed: the maps map_seed .. map_seed+n_maps-1 (default: the test split)

      == Options and defaults ==
      $CONFIG
