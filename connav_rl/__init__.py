"""connav_rl: the TorchRL training stack that reproduces the paper (CPO + behaviour cloning).

It holds the TorchRL environment over `connav_env.VectorEnv` (`envs`), the policy, value
and cost-value networks of section III-D (`models`), the trust-region math and the CPO
loss module (`objectives`), the single-robot SAC expert (`expert`), the training, resume,
evaluation and export libraries (`training`, `resume`, `expert_training`, `policy_eval`,
`onnx_export`, with the config schema `schema`) and the command modules of
``python -m connav_rl.<command>`` (`train`, `train_expert`, `evaluate`, `export`, `plots`),
which hold only their command line. It needs the ``rl`` extra (torch, torchrl, tensordict,
hydra-core); the environment alone (`connav_env`) does not.

Importing this package only checks that the extra is installed (without importing it),
so that a missing dependency is reported in one line instead of a deep traceback.
"""

from __future__ import annotations

from importlib.util import find_spec

_RL_REQUIREMENTS: tuple[tuple[str, str], ...] = (
    ("torch", "torch"),
    ("torchrl", "torchrl"),
    ("tensordict", "tensordict"),
    ("hydra", "hydra-core"),
)
"""(import name, distribution name) of every package of the ``rl`` extra checked at import."""


def _missing_requirements() -> list[str]:
    """Distribution names of the ``rl`` requirements that cannot be found."""
    missing = []
    for module, distribution in _RL_REQUIREMENTS:
        try:
            found = find_spec(module) is not None
        except (ImportError, ValueError):  # a broken or half-removed install
            found = False
        if not found:
            missing.append(distribution)
    return missing


_missing = _missing_requirements()
if _missing:
    raise ImportError(
        f"connav_rl needs the 'rl' extra (missing: {', '.join(_missing)}); "
        'install it with: pip install "connav_env[rl]"'
    )
del _missing
