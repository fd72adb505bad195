# TRPO+BC: behaviour cloning without the connectivity constraint.
name: trpo_bc
constrained: false
lambda_e: 0.1  # Table II
