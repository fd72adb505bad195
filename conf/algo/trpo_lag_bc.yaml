# TRPO-Lagrangian+BC (a baseline beside the paper's three): behaviour cloning, and the
# connectivity cost as a Lagrangian penalty whose multiplier follows the measured J_c
# (per team step, like CPO's constraint): kappa <- max(0, kappa + lr (J_c - d)).
# The advantages and the BC term are both divided by 1 + kappa.
name: trpo_lag_bc
constrained: false
lambda_e: 0.1  # Table II
lagrangian_lr: 1.0  # per unit of J_c - d per step (J_c is a fraction in [0, 1])
