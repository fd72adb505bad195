"""The CPO loss module, its Algorithm 1 update and the trust-region math of connav_rl.

- `cpo`: `CPOLoss`, the TorchRL loss module of the paper (surrogate, BC term of Eqs. 9-10,
  cost surrogate of Eq. 8, critic losses of Eq. 11, advantages), and `CPOLossConfig`.
- `cpo_update`: `CPOUpdate`, the optimiser-like Algorithm 1 step on a `CPOLoss` (g and b,
  Fisher-vector products, the CPO step, the line search, the L-BFGS critic fits), and
  `CPOUpdateConfig`.
- `trust_region`: pure functions on flat parameter vectors (conjugate gradient, the
  double-backward Fisher-vector product, the CPO step with its `CPOCase` enum, the
  backtracking line search).
- `fisher`: the exact Gauss-Newton Fisher-vector products of Gaussian policies
  (forward-mode ``J v`` and one backward ``J^T u``, or per-layer factors).
"""

from __future__ import annotations

from connav_rl.objectives.cpo import CONNAV_KEYS, CPOLoss, CPOLossConfig, mean_kl
from connav_rl.objectives.cpo_update import FISHER_KINDS, CPOUpdate, CPOUpdateConfig
from connav_rl.objectives.fisher import (
    AnalyticGaussianFisher,
    LayerwiseGaussianFisher,
    UnsupportedPolicy,
)
from connav_rl.objectives.trust_region import (
    CPOCase,
    LineSearchResult,
    conjugate_gradient,
    cpo_step,
    fisher_vector_product,
    flat_grad,
    line_search,
)

__all__ = [
    "CONNAV_KEYS",
    "FISHER_KINDS",
    "AnalyticGaussianFisher",
    "CPOCase",
    "CPOLoss",
    "CPOLossConfig",
    "CPOUpdate",
    "CPOUpdateConfig",
    "LayerwiseGaussianFisher",
    "LineSearchResult",
    "UnsupportedPolicy",
    "conjugate_gradient",
    "cpo_step",
    "fisher_vector_product",
    "flat_grad",
    "line_search",
    "mean_kl",
]
