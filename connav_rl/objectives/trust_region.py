"""Pure trust-region math of TRPO and CPO on flat parameter vectors: CG, the CPO step, line search.

Everything here works on flat 1-D tensors ``[P]`` (P = number of policy parameters) and
on a Fisher-vector product ``fvp(v) -> H v``; nothing knows about networks, tensordicts or
environments, so each piece is unit-tested against brute force (``tests/rl/test_trust_region.py``).

Sign convention (the one that public code gets wrong, ``docs/ARCHITECTURE.md``, known pitfalls):
``g`` is the gradient of the *reward* surrogate, to be **maximised**; ``b`` is the gradient
of the cost surrogate and ``c = J_c - d`` the current constraint value. The step ``x``
solves the linear-quadratic problem of Achiam et al. (2017), section 6.1::

    max_x  g.x   s.t.   c + b.x <= 0,   0.5 x.H.x <= delta                        (LQCLP)

Its Lagrangian ``L = -g.x + nu (c + b.x) + lam (0.5 x.H.x - delta)`` gives
``x = (1 / lam) H^-1 (g - nu b)`` and, with ``q = g.H^-1.g``, ``r = g.H^-1.b`` and
``s = b.H^-1.b``, the dual
``max_{lam, nu >= 0} -(q - 2 nu r + nu^2 s) / (2 lam) + nu c - lam delta``, whose inner
maximum over nu is ``nu = (lam c + r)_+ / s``. Achiam et al. write the same formula as
``(lam c - r)_+ / s`` because their appendix (Theorem 2) *minimises* ``g.x``, i.e. their
g and r are ours with the opposite sign: feeding a reward gradient into the textbook
formula is exactly the bug the tests guard against.

When no point of the trust region satisfies the constraint, ``recovery_fraction`` rho < 1
(experimental, not in the paper) replaces the recovery step by the LQCLP solution with
``c`` lowered to ``rho sqrt(2 delta s)`` (`partial_recovery_target`), and
``infeasible_step="hold"`` (experimental, not in the paper) keeps the policy instead
(`CPOCase.HOLD`, ``x = 0``).

References: J. Achiam, D. Held, A. Tamar, P. Abbeel, "Constrained Policy Optimization",
ICML 2017 (section 6.1 and appendix 10.2, Theorem 2; feasibility recovery, section 6.2);
J. Schulman et al., "Trust Region Policy Optimization", ICML 2015 (appendix C);
the reference CPO implementation in OpenAI's safety-starter-agents (case numbering,
line-search acceptance rule).
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from enum import IntEnum

import torch

FVP = Callable[[torch.Tensor], torch.Tensor]
"""A (damped) Fisher-vector product: ``[P] -> [P]``, ``v -> H v``."""

_TINY = 1e-12
"""Below this, ``q``, ``s`` (which are ``x.H.x`` for the CG solutions) count as zero."""


class CPOCase(IntEnum):
    """Which case of the CPO dual a step took (Achiam et al. 2017, appendix 10.2).

    The integer values are those of the reference implementation's ``optim_case`` (OpenAI
    safety-starter-agents), so logs can be compared. ``delta`` is the trust-region size,
    ``s = b.H^-1.b`` and ``sqrt(2 delta s)`` is the largest decrease of ``b.x`` inside the
    trust region ``0.5 x.H.x <= delta``.
    """

    INFEASIBLE_RECOVERY = 0
    """``c > 0`` and ``c > sqrt(2 delta s)``: no point of the trust region satisfies the
    constraint; the step only decreases the cost, ``x = -sqrt(2 delta / s) H^-1 b``."""
    FEASIBLE_RECOVERY = 1
    """``c > 0`` (current policy infeasible) but the constraint boundary cuts the trust
    region: the dual solution, which reaches feasibility while improving reward."""
    CONSTRAINT_CUTS_TRUST_REGION = 2
    """``c <= 0`` (current policy feasible) and the constraint boundary cuts the trust
    region: the dual solution; the constraint may or may not be active."""
    ENTIRE_TRUST_REGION_FEASIBLE = 3
    """``c <= 0`` and ``-c >= sqrt(2 delta s)``: every point of the trust region is
    feasible, the step is the TRPO step ``sqrt(2 delta / q) H^-1 g``."""
    TRPO = 4
    """No constraint (``b is None``): the TRPO step ``sqrt(2 delta / q) H^-1 g``."""
    PARTIAL_RECOVERY = 5
    """Not in the reference: the situation of ``INFEASIBLE_RECOVERY`` with a recovery
    fraction ``rho < 1`` (`cpo_dual`): the step asks for ``b.x = -rho sqrt(2 delta s)``, the
    share ``rho`` of the largest cost decrease, and spends the rest of the trust region on
    the reward direction."""
    HOLD = 6
    """Not in the reference: the situation of ``INFEASIBLE_RECOVERY`` with
    ``infeasible_step="hold"`` (`cpo_step`): the step is ``x = 0``, the policy is kept."""

    @property
    def current_policy_feasible(self) -> bool:
        """Whether ``x = 0`` satisfies the constraint (then the line search demands improvement)."""
        return self in (
            CPOCase.CONSTRAINT_CUTS_TRUST_REGION,
            CPOCase.ENTIRE_TRUST_REGION_FEASIBLE,
            CPOCase.TRPO,
        )


def conjugate_gradient(
    fvp: FVP, b: torch.Tensor, iters: int = 10, residual_tol: float = 1e-10
) -> torch.Tensor:
    """Approximately solve ``H x = b`` by conjugate gradient, starting from ``x = 0``.

    Stops after ``iters`` products or when ``r.r <= residual_tol``; also stops (keeping the
    current iterate) if a search direction has ``p.H.p <= 0``, i.e. H is not positive
    definite along it. Every iterate satisfies ``x.H.x = b.x`` (the residual is orthogonal
    to the Krylov space that holds x), which `cpo_step` uses to get ``q``, ``r`` and ``s``
    without extra products.

    With ``b`` of shape ``[K, P]`` it solves the K systems ``H x_k = b_k`` in lockstep: each
    row runs exactly the iteration above (its own step sizes and stopping rule), and an
    iteration makes one call ``fvp(P_active)`` on the ``[K', P]`` block of the rows still
    running, so ``fvp`` must then accept blocks (see `fisher.LayerwiseGaussianFisher`).

    Args:
        fvp: ``v -> H v`` for a symmetric positive-definite H, ``[P] -> [P]`` (and
            ``[K, P] -> [K, P]`` when ``b`` is a block).
        b: right-hand side ``[P]``, or K of them ``[K, P]``.
        iters: maximum number of products with H (exact after P iterations in exact
            arithmetic).
        residual_tol: stop when the squared residual norm falls below this.

    Returns:
        The approximate solution ``H^-1 b``, shaped like ``b``.
    """
    if b.ndim == 2:
        return _conjugate_gradient_block(fvp, b, iters, residual_tol)
    x = torch.zeros_like(b)
    r = b.clone()  # residual b - H x with x = 0
    p = b.clone()
    rdotr = torch.dot(r, r)
    for _ in range(iters):
        if rdotr <= residual_tol:
            break
        hp = fvp(p)
        php = torch.dot(p, hp)
        if not php > 0:  # also catches NaN
            break
        alpha = rdotr / php
        x = x + alpha * p
        r = r - alpha * hp
        new_rdotr = torch.dot(r, r)
        p = r + (new_rdotr / rdotr) * p
        rdotr = new_rdotr
    return x


def _conjugate_gradient_block(
    fvp: FVP, b: torch.Tensor, iters: int, residual_tol: float
) -> torch.Tensor:
    """`conjugate_gradient` on the rows of ``b`` ``[K, P]`` at once (same iteration per row)."""
    x = torch.zeros_like(b)
    r = b.clone()
    p = b.clone()
    rdotr = (r * r).sum(1)
    running = torch.ones(b.shape[0], dtype=torch.bool)
    for _ in range(iters):
        running &= rdotr > residual_tol
        if not running.any():
            break
        # a slice (views, no copies) while every row runs, the running rows' indices after
        rows = slice(None) if running.all() else running.nonzero().flatten()
        p_run = p[rows]
        hp = fvp(p_run).reshape(p_run.shape)
        php = (p_run * hp).sum(1)
        ok = php > 0  # also catches NaN
        if not ok.all():  # no step along p.H.p <= 0: those rows keep their iterate
            idx = torch.arange(b.shape[0])[rows]
            running[idx[~ok]] = False
            rows, p_run, hp, php = idx[ok], p_run[ok], hp[ok], php[ok]
            if rows.numel() == 0:
                break
        alpha = (rdotr[rows] / php).unsqueeze(1)
        x[rows] += alpha * p_run
        r_run = r[rows] - alpha * hp
        r[rows] = r_run
        new_rdotr = (r_run * r_run).sum(1)
        p[rows] = r_run + (new_rdotr / rdotr[rows]).unsqueeze(1) * p_run
        rdotr[rows] = new_rdotr
    return x


def flat_grad(
    output: torch.Tensor,
    params: Sequence[torch.Tensor],
    *,
    retain_graph: bool | None = None,
    create_graph: bool = False,
) -> torch.Tensor:
    """Gradient of a scalar w.r.t. ``params`` as one flat vector (zeros for unused params).

    Args:
        output: scalar tensor.
        params: the parameters, in the order of the flat vector.
        retain_graph: passed to `torch.autograd.grad`.
        create_graph: passed to `torch.autograd.grad`.

    Returns:
        ``[P]`` the concatenated gradients.
    """
    grads = torch.autograd.grad(
        output, params, retain_graph=retain_graph, create_graph=create_graph, allow_unused=True
    )
    return torch.cat(
        [
            (torch.zeros_like(p) if gr is None else gr).reshape(-1)
            for gr, p in zip(grads, params, strict=True)
        ]
    )


def fisher_vector_product(
    kl: torch.Tensor, params: Sequence[torch.Tensor], damping: float = 0.0
) -> FVP:
    """Build ``v -> (H + damping I) v`` with H the Hessian of the mean KL (Pearlmutter's trick).

    ``kl`` must be the mean ``KL(pi_old || pi_theta)`` with ``pi_old`` detached and
    evaluated *at the old parameters* (where KL = 0 and its gradient vanishes, so its
    Hessian equals the Fisher information matrix; Schulman et al. 2015, appendix C).
    The KL gradient is built once with ``create_graph=True``; each product is then one
    extra backward pass through that graph.

    Args:
        kl: scalar mean KL, differentiable in ``params``.
        params: policy parameters (the flat order of ``v``).
        damping: Tikhonov damping added to H (keeps CG well posed).

    Returns:
        The product function ``[P] -> [P]``; it keeps the graph alive between calls.
    """
    grad_kl = flat_grad(kl, params, create_graph=True)

    def fvp(v: torch.Tensor) -> torch.Tensor:
        hv = flat_grad(torch.dot(grad_kl, v.detach()), params, retain_graph=True)
        return hv + damping * v if damping else hv

    return fvp


def _lambda_interval(c: float, r: float, side: str) -> tuple[float, float] | None:
    """The lambdas >= 0 where ``nu = 0`` (side "zero": lam c + r <= 0) or ``nu > 0`` ("pos").

    Returns a closed interval ``(lo, hi)`` with ``lo <= hi`` (hi may be inf), or None when
    empty. Built case by case so that no bound is ever reversed (a known pitfall: a
    ``clamp(x, 0, r / c)`` with ``r / c < 0`` silently returns the wrong bound).
    """
    inf = math.inf
    if c == 0.0:
        nu_positive = r > 0.0
        if side == "pos":
            return (0.0, inf) if nu_positive else None
        return None if nu_positive else (0.0, inf)
    t = -r / c  # the lambda where lam c + r changes sign
    if c < 0.0:  # lam c + r > 0  <=>  lam < t
        if side == "pos":
            return (0.0, t) if t > 0.0 else None
        return (max(t, 0.0), inf)
    # c > 0: lam c + r > 0  <=>  lam > t
    if side == "pos":
        return (max(t, 0.0), inf)
    return (0.0, t) if t > 0.0 else None


def _project(x: float, interval: tuple[float, float]) -> float:
    """Project ``x`` onto a closed interval ``(lo, hi)`` with ``lo <= hi``."""
    lo, hi = interval
    return min(max(x, lo), hi)


def cpo_step(
    g: torch.Tensor,
    b: torch.Tensor | None,
    c: float | torch.Tensor,
    fvp: FVP,
    max_kl: float,
    cg_iters: int = 10,
    damping: float = 0.0,
    residual_tol: float = 1e-10,
    halves: tuple[tuple[torch.Tensor, torch.Tensor], tuple[torch.Tensor, torch.Tensor]] | None = None,
    half_weight: float = 0.5,
    recovery_fraction: float = 1.0,
    infeasible_step: str = "recovery",
) -> tuple[torch.Tensor, CPOCase, dict[str, float]]:
    """The CPO (or TRPO) parameter step from the dual of the linear-quadratic problem.

    Solves ``max_x g.x  s.t.  c + b.x <= 0,  0.5 x.H.x <= max_kl`` (Achiam et al. 2017,
    section 6.1) through its one-constraint dual (appendix 10.2, Theorem 2, rewritten for
    a reward gradient ``g``, see the module docstring), or returns the recovery step
    ``-sqrt(2 delta / s) H^-1 b`` when no point of the trust region is feasible (section
    6.2). With ``b=None`` it is the TRPO step ``sqrt(2 delta / q) H^-1 g`` (Schulman et al.
    2015, appendix C). ``H^-1 g`` and ``H^-1 b`` come from `conjugate_gradient`.

    Args:
        g: ``[P]`` gradient of the reward surrogate (to maximise).
        b: ``[P]`` gradient of the cost surrogate, or None for TRPO.
        c: ``J_c - d``, in the units of the cost surrogate (ignored when ``b`` is None).
        fvp: ``v -> H v`` at the old parameters. If it has a true attribute ``batched``
            (it maps ``[K, P]`` blocks too), the two CG solves run in lockstep with one
            block product per iteration; the iterates are those of two separate solves.
            If it has a method ``solve(rhs [K, P], iters, residual_tol, damping)``, the
            solves are that method's (it must run `conjugate_gradient`'s iteration, as
            `fisher.LayerwiseGaussianFisher.solve` does in sample space).
        max_kl: trust-region size delta (the bound on the quadratic KL model).
        cg_iters: CG iterations for each of ``H^-1 g`` and ``H^-1 b``.
        damping: added to ``fvp`` as ``fvp(v) + damping v``; leave 0 when ``fvp`` is
            already damped (damping is meant to be added once).
        residual_tol: CG stopping tolerance.
        halves: ``((g_1, g_2), (b_1, b_2))``, estimates of g and b from two independent
            halves of the batch, each scaled to the whole batch (so ``g = w g_1 + (1 - w) g_2``
            with ``w = half_weight``, likewise b). Given, ``H^-1 b`` is taken as
            ``w H^-1 b_1 + (1 - w) H^-1 b_2`` (three CG solves instead of four), and the
            dual's ``r`` and ``s`` are the cross-fitted
            ``r~ = (g_1.H^-1.b_2 + g_2.H^-1.b_1) / 2`` and ``s~ = b_1.H^-1.b_2``, which
            carry no same-sample noise term (`cross_fitted_dual`), and the step is then
            shrunk, if needed, into the trust region of the sample quadratic form.
            Needs ``b``.
        half_weight: w, the first half's share of the batch (0.5 for equal halves).
        recovery_fraction: rho in (0, 1]; when no point of the trust region is feasible and
            ``rho < 1``, the step is `cpo_dual`'s partial recovery
            (`CPOCase.PARTIAL_RECOVERY`) instead of the pure recovery step. 1: the paper's
            recovery step.
        infeasible_step: ``"recovery"`` (the paper) or ``"hold"``: where the step would be
            the recovery step (`CPOCase.INFEASIBLE_RECOVERY`), return ``x = 0`` instead
            (`CPOCase.HOLD`, experimental). With ``recovery_fraction < 1`` the partial
            recovery takes that step's place first, so only its fallbacks are held.

    Returns:
        ``(x, case, info)``: the step ``[P]`` (to *add* to the old parameters), the
        `CPOCase`, and floats ``lam`` and ``nu`` (the dual solution; in
        `CPOCase.INFEASIBLE_RECOVERY` ``lam = 0`` and ``nu = sqrt(2 delta / s)`` is the
        step length along ``-H^-1 b``; in `CPOCase.HOLD` both are 0), ``q``, ``r``, ``s``,
        ``c``, the model predictions ``expected_improvement = g.x``, ``predicted_cost_change = b.x``,
        ``predicted_kl = 0.5 x.H.x`` (from the CG identities, no extra product) and
        ``degenerate`` (1.0 when ``q`` or ``s`` was numerically zero or non-finite and a
        fallback step was returned; see below).

    Degenerate inputs are handled as in `cpo_dual`; with ``halves``, a violated constraint
    whose cross-fitted ``s~`` is not positive (no cost direction survives the cross-fit)
    takes the recovery step along the sample ``-H^-1 b`` (with ``recovery_fraction < 1``:
    `cpo_dual` of the sample ``q``, ``r``, ``s``; with ``infeasible_step="hold"``: x = 0),
    flagged ``degenerate``; so does a cross-fitted partial step that would not lower the
    sample cost model ``b.x``.

    Raises:
        ValueError: ``max_kl`` is not a positive finite number, shapes disagree, or
            ``infeasible_step`` is not one of `INFEASIBLE_STEPS`.
    """
    check_infeasible_step(infeasible_step)
    if not (isinstance(max_kl, (int, float)) and math.isfinite(max_kl) and max_kl > 0):
        raise ValueError(f"max_kl must be a positive finite number, got {max_kl!r}")
    if g.ndim != 1 or (b is not None and b.shape != g.shape):
        raise ValueError(
            f"g and b must be flat vectors of one shape, got {tuple(g.shape)} and "
            f"{None if b is None else tuple(b.shape)}"
        )
    if halves is not None and b is None:
        raise ValueError("halves needs the cost gradient b")
    check_recovery_fraction(recovery_fraction)
    delta = float(max_kl)
    hv = (lambda v: fvp(v) + damping * v) if damping else fvp
    c_val = 0.0 if b is None else float(c)
    rhs = [g] if b is None else [g, b]
    if halves is not None:  # H^-1 b_1, H^-1 b_2 for the cross-fitted dual, and H^-1 b from them
        rhs = [g, halves[1][0], halves[1][1]]
    solve = getattr(fvp, "solve", None)
    if solve is not None:  # the product's own CG (the same iterates; `fisher.LayerwiseGaussianFisher`)
        sols = list(solve(torch.stack(rhs), cg_iters, residual_tol, damping))
    elif len(rhs) > 1 and getattr(fvp, "batched", False):
        # all solves in lockstep, one block product per CG iteration (same iterates)
        sols = list(conjugate_gradient(hv, torch.stack(rhs), cg_iters, residual_tol))
    else:
        sols = [conjugate_gradient(hv, v, cg_iters, residual_tol) for v in rhs]
    hinv_g = sols[0]
    hinv_b = sols[1] if b is not None else None
    if halves is not None:
        hinv_b = half_weight * sols[1] + (1.0 - half_weight) * sols[2]
    q = float(torch.dot(g, hinv_g))  # q = g.H^-1.g = x_g.H.x_g (CG identity)
    r = s = 0.0
    if b is not None:
        r = float(torch.dot(g, hinv_b))  # r = g.H^-1.b
        s = float(torch.dot(b, hinv_b))  # s = b.H^-1.b = x_b.H.x_b (CG identity)
    r_dual, s_dual = r, s
    if halves is not None:
        (g1, g2), _ = halves
        r_dual, s_dual = cross_fitted_dual(g1, g2, halves[1][1], sols[1], sols[2])

    def result(a: float, e: float, case: CPOCase, lam: float, nu: float, degenerate: bool):
        # x = a H^-1 g + e H^-1 b, so g.x, b.x and x.H.x follow from q, r, s.
        kl = 0.5 * (a * a * q + 2.0 * a * e * r + e * e * s)
        if halves is not None and kl > delta:  # the cross-fitted dual's step, in the region
            shrink = math.sqrt(delta / kl)
            a, e, kl = a * shrink, e * shrink, delta
        x = a * hinv_g if a else torch.zeros_like(g)
        if e:
            x = x + e * hinv_b
        info = {"lam": lam, "nu": nu, "q": q, "r": r, "s": s, "c": c_val,
                "r_dual": r_dual, "s_dual": s_dual,
                "expected_improvement": a * q + e * r,
                "predicted_cost_change": a * r + e * s,
                "predicted_cost_change_dual": a * r_dual + e * s_dual,
                "predicted_kl": kl, "degenerate": float(degenerate)}
        return x, case, info

    if b is None:
        return result(*_trpo_coefficients(q, delta, CPOCase.TRPO))

    def sample_dual() -> tuple[float, float, CPOCase, float, float, bool]:
        """The dual of the one-batch scalars (the fallbacks below), flagged degenerate."""
        return (*cpo_dual(q, r, s, c_val, delta, recovery_fraction)[:5], True)

    if halves is not None and c_val > 0.0 and math.isfinite(s) and s > _TINY and not s_dual > _TINY:
        # no cost direction detectable across the halves: recover along the sample -H^-1 b,
        # or with rho < 1 solve the problem of the sample scalars (partial recovery if infeasible)
        if recovery_fraction < 1.0:
            a, e, case, lam, nu, degenerate = sample_dual()
        else:
            nu = math.sqrt(2.0 * delta / s)
            a, e, case, lam, degenerate = 0.0, -nu, CPOCase.INFEASIBLE_RECOVERY, 0.0, True
    else:
        a, e, case, lam, nu, degenerate = cpo_dual(q, r_dual, s_dual, c_val, delta, recovery_fraction)
        if halves is not None and case == CPOCase.PARTIAL_RECOVERY and not a * r + e * s < 0.0:
            # the cross-fitted partial step would not lower the sample cost model, which the line
            # search requires of an infeasible policy: take the sample scalars' partial step
            a, e, case, lam, nu, degenerate = sample_dual()
    if case == CPOCase.INFEASIBLE_RECOVERY and infeasible_step == "hold":
        return result(0.0, 0.0, CPOCase.HOLD, 0.0, 0.0, degenerate)
    if case == CPOCase.INFEASIBLE_RECOVERY and e:
        e = -math.sqrt(2.0 * delta / s)  # the recovery step fills the trust region exactly
    return result(a, e, case, lam, nu, degenerate)


def cross_fitted_dual(g1: torch.Tensor, g2: torch.Tensor, b2: torch.Tensor,
                      hinv_b1: torch.Tensor, hinv_b2: torch.Tensor) -> tuple[float, float]:
    """``r`` and ``s`` of the CPO dual without their same-sample noise terms.

    With ``g_k = g + e_k`` and ``b_k = b + f_k`` the estimates of two independent halves of
    a batch (each scaled to the whole batch), ``b_k.H^-1.b_k`` estimates
    ``s + tr(H^-1 Cov f_k)``: one batch's noise inflates it (measured in
    ``docs/DECISIONS.md``, section 3). Products across the halves have no such term:
    ``E[b_1.H^-1.b_2] = s`` and ``E[g_1.H^-1.b_2] = r`` (independence, H fixed).

    Args:
        g1: ``[P]`` the reward-surrogate gradient of the first half.
        g2: ``[P]`` the reward-surrogate gradient of the second half.
        b2: ``[P]`` the cost-surrogate gradient of the second half.
        hinv_b1: ``[P]`` the CG solution ``H^-1 b_1``.
        hinv_b2: ``[P]`` the CG solution ``H^-1 b_2``.

    Returns:
        ``(r~, s~)`` with ``r~ = (g_1.H^-1.b_2 + g_2.H^-1.b_1) / 2`` and
        ``s~ = b_2.H^-1.b_1`` (may be negative when the cost gradient is all noise).
    """
    r = 0.5 * (float(torch.dot(g1, hinv_b2)) + float(torch.dot(g2, hinv_b1)))
    s = float(torch.dot(b2, hinv_b1))
    return r, s


def _trpo_coefficients(q: float, delta: float, case: CPOCase, degenerate: bool = False):
    """``(a, e, case, lam, nu, degenerate)`` of the TRPO step ``a H^-1 g``."""
    if not (math.isfinite(q) and q > _TINY):  # no reward direction: stay
        return 0.0, 0.0, case, 0.0, 0.0, True
    lam = math.sqrt(q / (2.0 * delta))  # TRPO: x = sqrt(2 delta / q) H^-1 g = H^-1 g / lam
    return 1.0 / lam, 0.0, case, lam, 0.0, degenerate


INFEASIBLE_STEPS = ("recovery", "hold")
"""What `cpo_step` does where no point of the trust region is feasible (``infeasible_step``)."""


def check_infeasible_step(infeasible_step: str, prefix: str = "") -> None:
    """Check ``infeasible_step`` (one of `INFEASIBLE_STEPS`).

    Args:
        infeasible_step: the option's value.
        prefix: put before the option's name in the message (e.g. ``"algo."``).

    Raises:
        ValueError: naming ``infeasible_step``.
    """
    if infeasible_step not in INFEASIBLE_STEPS:
        raise ValueError(f"{prefix}infeasible_step must be one of {', '.join(INFEASIBLE_STEPS)}, "
                         f"got {infeasible_step!r}")


def check_recovery_fraction(recovery_fraction: float, name: str = "recovery_fraction") -> None:
    """Check the partial recovery share rho.

    Args:
        recovery_fraction: rho, a real number (not a bool).
        name: how the message names it (e.g. ``"algo.recovery_fraction"``).

    Raises:
        ValueError: naming ``name``, unless ``0 < recovery_fraction <= 1``.
    """
    real = isinstance(recovery_fraction, numbers.Real) and not isinstance(recovery_fraction, bool)
    if not (real and 0.0 < recovery_fraction <= 1.0):
        raise ValueError(f"{name} must be in (0, 1], got {recovery_fraction!r}")


def partial_recovery_target(s: float, delta: float, recovery_fraction: float) -> float:
    """The relaxed violation ``c' = rho sqrt(2 delta s)`` of the partial recovery step.

    ``sqrt(2 delta s)`` is the largest decrease of ``b.x`` inside the trust region; asking
    for ``c' + b.x <= 0`` instead of ``c + b.x <= 0`` (infeasible) demands the share rho of
    it and leaves ``0.5 x.H.x = (1 - rho^2) delta`` of the region to the reward direction
    orthogonal to ``H^-1 b`` (not in the paper; ``rho = 1`` is its recovery step).

    Args:
        s: ``b.H^-1.b > 0``.
        delta: trust-region size.
        recovery_fraction: rho in (0, 1].

    Returns:
        ``c' > 0``.
    """
    return recovery_fraction * math.sqrt(2.0 * delta * s)


def cpo_dual(q: float, r: float, s: float, c: float, delta: float,
             recovery_fraction: float = 1.0) -> tuple[float, float, CPOCase, float, float, bool]:
    """The dual solution of the CPO problem from its scalars (Achiam et al. 2017, appendix 10.2).

    The step is ``x = a H^-1 g + e H^-1 b``; everything the dual needs is
    ``q = g.H^-1.g``, ``r = g.H^-1.b``, ``s = b.H^-1.b``, ``c = J_c - d`` and delta.

    When no point of the trust region is feasible (``c > sqrt(2 delta s)``) the step is the
    paper's recovery step, or with ``recovery_fraction`` rho < 1 (and a reward direction,
    ``q > 0``) the dual solution of the relaxed problem whose violation is
    `partial_recovery_target` (`CPOCase.PARTIAL_RECOVERY`; ``lam`` and ``nu`` are then those
    of the relaxed problem).

    Args:
        q: ``g.H^-1.g``.
        r: ``g.H^-1.b``.
        s: ``b.H^-1.b``.
        c: ``J_c - d``.
        delta: trust-region size.
        recovery_fraction: rho in (0, 1] (see above).

    Raises:
        ValueError: ``recovery_fraction`` is not in (0, 1].

    Degenerate inputs, never a division by zero: ``q <= 1e-12`` (no reward direction)
    gives ``x = 0`` when the policy is feasible and the smallest step onto the constraint
    boundary, ``-(c / s) H^-1 b``, when not; ``s <= 1e-12`` (no cost direction) is
    treated as an always-feasible constraint when ``c <= 0`` (TRPO step) and as
    infeasible with ``x = 0`` when ``c > 0``.

    Returns:
        ``(a, e, case, lam, nu, degenerate)``.
    """
    check_recovery_fraction(recovery_fraction)
    q_ok = math.isfinite(q) and q > _TINY
    if not (math.isfinite(s) and math.isfinite(r) and math.isfinite(q)):
        case = CPOCase.INFEASIBLE_RECOVERY if c > 0 else CPOCase.ENTIRE_TRUST_REGION_FEASIBLE
        return 0.0, 0.0, case, 0.0, 0.0, True
    if s <= _TINY:  # no cost direction: no step can move the constraint
        if c > 0.0:
            return 0.0, 0.0, CPOCase.INFEASIBLE_RECOVERY, 0.0, 0.0, True
        return _trpo_coefficients(q, delta, CPOCase.ENTIRE_TRUST_REGION_FEASIBLE, True)

    a_coef = max(q - r * r / s, 0.0)  # A = q - r^2/s >= 0 (Cauchy-Schwarz in the H^-1 metric)
    b_coef = 2.0 * delta - c * c / s  # B = 2 delta - c^2/s > 0: boundary cuts the region

    if c > 0.0 and b_coef <= 0.0 and recovery_fraction < 1.0 and q_ok:
        # Partial recovery: the feasible-recovery solution of c' = rho sqrt(2 delta s) < c.
        a, e, case, lam, nu, degenerate = cpo_dual(q, r, s, partial_recovery_target(s, delta, recovery_fraction),
                                                   delta)
        if case != CPOCase.INFEASIBLE_RECOVERY:  # rho so near 1 that c' rounds onto the region's edge
            case = CPOCase.PARTIAL_RECOVERY
        return a, e, case, lam, nu, degenerate
    if c > 0.0 and b_coef <= 0.0:
        # Infeasible recovery (Achiam et al. 2017, sec. 6.2): x = -sqrt(2 delta / s) H^-1 b.
        nu = math.sqrt(2.0 * delta / s)
        return 0.0, -nu, CPOCase.INFEASIBLE_RECOVERY, 0.0, nu, False
    if c <= 0.0 and b_coef <= 0.0:
        # Whole trust region feasible: nu = 0, lam = sqrt(q / (2 delta)), the TRPO step.
        return _trpo_coefficients(q, delta, CPOCase.ENTIRE_TRUST_REGION_FEASIBLE)

    case = CPOCase.FEASIBLE_RECOVERY if c > 0.0 else CPOCase.CONSTRAINT_CUTS_TRUST_REGION
    if not q_ok:
        # g = 0: any feasible point is optimal; x = 0 if feasible, else the shortest
        # step onto the boundary c + b.x = 0 (the lam -> 0 limit of the dual step).
        if c <= 0.0:
            return 0.0, 0.0, case, 0.0, 0.0, True
        return 0.0, -c / s, case, 0.0, c / s, True

    # Dual over lam (appendix 10.2, Thm. 2, with r -> -r for a reward gradient):
    #   nu = 0 region:  D_0(lam) = -(q / lam + 2 delta lam) / 2,      argmax sqrt(q / (2 delta))
    #   nu > 0 region:  D_+(lam) = -(A / lam + B lam) / 2 + r c / s,  argmax sqrt(A / B)
    # Each piece is concave, so its maximum over its interval is the projected argmax.
    candidates: list[tuple[float, float]] = []  # (dual value, lam)
    zero_region = _lambda_interval(c, r, "zero")
    pos_region = _lambda_interval(c, r, "pos")
    if zero_region is not None:
        lam0 = max(_project(math.sqrt(q / (2.0 * delta)), zero_region), _TINY)
        candidates.append((-0.5 * (q / lam0 + 2.0 * delta * lam0), lam0))
    if pos_region is not None:
        lam_pos = max(_project(math.sqrt(a_coef / b_coef), pos_region), _TINY)
        candidates.append((-0.5 * (a_coef / lam_pos + b_coef * lam_pos) + r * c / s, lam_pos))
    lam = max(candidates)[1]
    nu = max(0.0, (lam * c + r) / s)  # nu* = (lam* c + r)_+ / s  (reward-gradient form)
    # x* = (1 / lam*) H^-1 (g - nu* b)  (Achiam et al. 2017, sec. 6.1, primal from dual).
    # With nu > 0 this is (1/lam) (H^-1 g - (r/s) H^-1 b) - (c/s) H^-1 b, whose first term
    # vanishes when g is parallel to b (A = 0, lam -> 0): taken as 0 there to stay finite.
    if nu > 0.0 and a_coef <= _TINY * q:
        return 0.0, -c / s, case, lam, nu, False
    return 1.0 / lam, -nu / lam, case, lam, nu, False


@dataclass(frozen=True)
class LineSearchResult:
    """Outcome of `line_search`.

    Attributes:
        accepted: whether a step was accepted (else the old parameters are restored).
        step_fraction: the accepted fraction of the full step (0.0 when rejected).
        backtracks: how many step sizes were tried.
        kl: mean KL at the final parameters (0.0 when rejected).
        surrogate: reward surrogate at the final parameters.
        cost_surrogate: cost surrogate at the final parameters (nan without a constraint).
    """

    accepted: bool
    step_fraction: float
    backtracks: int
    kl: float
    surrogate: float
    cost_surrogate: float


def line_search(
    set_params: Callable[[torch.Tensor], None],
    evaluate: Callable[[], tuple[float, float, float]],
    old_params: torch.Tensor,
    step: torch.Tensor,
    *,
    max_kl: float,
    surrogate_old: float,
    require_improvement: bool = True,
    cost_surrogate_old: float | None = None,
    c: float | None = None,
    backtrack_coeff: float = 0.8,
    max_backtracks: int = 10,
) -> LineSearchResult:
    """Backtracking line search along ``step`` with the CPO acceptance rule.

    Tries ``old_params + backtrack_coeff**j * step`` for ``j = 0 .. max_backtracks - 1``
    and accepts the first one where (the rule of the reference CPO implementation):

    * the measured mean KL is ``<= max_kl`` (no tolerance: the accepted KL never exceeds
      eta; it is measured, not taken from the quadratic model);
    * if ``require_improvement`` (the current policy is feasible, see
      `CPOCase.current_policy_feasible`): the reward surrogate strictly improves;
    * if a constraint is given (``c`` and ``cost_surrogate_old``): the cost surrogate's
      change ``D`` satisfies ``D <= max(-c, 0)``, i.e. ``c + D <= max(c, 0)``: a feasible
      policy stays (to first order) feasible and an infeasible one does not get worse.

    Non-finite evaluations are rejected. When no step is accepted, ``set_params`` is called
    with ``old_params`` itself, so the parameters are restored bit for bit.

    Args:
        set_params: writes a flat ``[P]`` vector into the policy parameters.
        evaluate: ``() -> (surrogate, cost_surrogate, kl)`` at the current parameters
            (``cost_surrogate`` is ignored without a constraint).
        old_params: ``[P]`` the parameters before the update (not modified).
        step: ``[P]`` the full step (e.g. from `cpo_step`).
        max_kl: eta, the bound on the measured mean KL.
        surrogate_old: reward surrogate at ``old_params``.
        require_improvement: demand a strict surrogate improvement.
        cost_surrogate_old: cost surrogate at ``old_params``, or None for no constraint.
        c: ``J_c - d``, or None for no constraint.
        backtrack_coeff: shrink factor in (0, 1).
        max_backtracks: number of step sizes tried.

    Returns:
        A `LineSearchResult`; the policy holds the accepted (or the old) parameters.

    Raises:
        ValueError: ``backtrack_coeff`` not in (0, 1), ``max_backtracks < 1``, or only one
            of ``c`` and ``cost_surrogate_old`` given.
    """
    if not 0.0 < backtrack_coeff < 1.0:
        raise ValueError(f"backtrack_coeff must be in (0, 1), got {backtrack_coeff!r}")
    if max_backtracks < 1:
        raise ValueError(f"max_backtracks must be >= 1, got {max_backtracks!r}")
    if (c is None) != (cost_surrogate_old is None):
        raise ValueError("give both c and cost_surrogate_old, or neither")
    constrained = c is not None
    cost_budget = max(-float(c), 0.0) if constrained else math.inf  # D <= max(-c, 0)
    for j in range(max_backtracks):
        frac = backtrack_coeff**j
        set_params(old_params + frac * step)
        surr, cost_surr, kl = (float(v) for v in evaluate())
        ok = math.isfinite(kl) and math.isfinite(surr) and kl <= max_kl
        if ok and require_improvement:
            ok = surr > surrogate_old
        if ok and constrained:
            ok = math.isfinite(cost_surr) and cost_surr - cost_surrogate_old <= cost_budget
        if ok:
            return LineSearchResult(True, frac, j + 1, kl, surr,
                                    cost_surr if constrained else math.nan)
    set_params(old_params)
    return LineSearchResult(False, 0.0, max_backtracks, 0.0, surrogate_old,
                            cost_surrogate_old if constrained else math.nan)
