# TRPO+BC: behaviour cloning without the connectivity constraint.
name: trpo_bc
constrained: false
lambda_e: 1.0  # Table II: 0.1 (README, "Deviations from the paper")
