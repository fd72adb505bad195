# CPO+BC (the paper's approach): connectivity constraint and behaviour cloning.
name: cpo_bc
constrained: true
lambda_e: 0.1  # Table II
