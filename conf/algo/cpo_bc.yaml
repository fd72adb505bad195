# CPO+BC (the paper's approach): connectivity constraint and behaviour cloning.
name: cpo_bc
constrained: true
lambda_e: 1.0  # Table II: 0.1 (README, "Deviations from the paper")
