# TRPO-Lagrangian+BC (experimental, not the paper's method): behaviour cloning, and the
# connectivity cost as a Lagrangian penalty whose multiplier follows the measured J_c
# (docs/RESULTS.md, Findings).
name: trpo_lag_bc
constrained: false
lambda_e: 1.0
lagrangian_lr: 0.01
