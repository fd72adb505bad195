"""`CPOUpdate`: the policy and critic update of Algorithm 1 (paper, section III-E), optimiser-like.

`connav_rl.objectives.cpo.CPOLoss` defines the terms (advantages, the BC-augmented reward
surrogate of Eq. 10, the cost surrogate of Eq. 8, the critic losses of Eq. 11); this
module steps on them, as an optimiser steps on a loss:

1. advantages and Eq. (11) targets with the current critics (`CPOLoss.compute_advantages`);
2. ``g = grad L`` and ``b = grad C`` at theta_old, from one forward pass per row chunk
   (two backward passes on its graph), whose detached distribution parameters are also the
   old policy of the line search, so pi_old is never recomputed; with ``debias_dual`` also
   per half of the batch (disjoint env streams) for the cross-fitted dual;
3. the Fisher-vector product of the mean KL at theta_old: the exact Gauss-Newton form of
   the Gaussian KL Hessian (`connav_rl.objectives.fisher`: per-layer factors for the
   paper's Linear/Conv1d policy, forward-mode ``J v`` plus one backward for other Normal
   policies, double backward for any other distribution), on every ``fvp_subsample``-th
   team timestep (default 5) while g, b and the line search's KL use the whole batch, so
   ``KL <= max_kl`` holds exactly;
4. the CPO step (`connav_rl.objectives.trust_region.cpo_step`; TRPO when the loss is
   unconstrained), the backtracking line search (old parameters restored bit for bit when
   it fails);
5. the L-BFGS fits of V and V_c (Eq. 11), step size ``critic_lr`` (Table II: 0.1) as the
   first trial of a strong-Wolfe line search, on targets standardised by the critic's
   output normalisation (`connav_rl.models.ValueNet.renormalize`).

The actor passes run in chunks of about ``chunk_size`` samples whose sums are exact (the
batch is never approximated, only split; large CPU allocations are slow). Usage::

    loss = CPOLoss(actor, critic, cost_critic)
    update = CPOUpdate(loss)
    out = update.step(batch)            # or update.step(batch, fit_critics=False) ...
    update.fit_critics(batch)           # ... and the critic fits later (collect_ahead)
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import AddStateIndependentNormalScale, TensorDictModule
from tensordict.utils import NestedKey
from torch import distributions as D

from connav_rl.objectives.cpo import (
    CPOLoss,
    PreparedBatch,
    deterministic_action,
    entropy_of,
    expose_config,
    lagrangian_step,
    sum_kl,
)
from connav_rl.objectives.fisher import (
    AnalyticGaussianFisher,
    LayerwiseGaussianFisher,
    UnsupportedPolicy,
    normal_of,
)
from connav_rl.objectives.trust_region import (
    CPOCase,
    LineSearchResult,
    check_infeasible_step,
    check_recovery_fraction,
    cpo_step,
    fisher_vector_product,
    flat_grad,
    line_search,
)

FISHER_KINDS = ("auto", "layerwise", "analytic", "autograd")
"""Fisher-vector products `CPOUpdate` can use (see `CPOUpdateConfig.fisher`)."""


@dataclass
class CPOUpdateConfig:
    """Settings of the Algorithm 1 step: the trust region, its solver and the critic fits.

    Defaults are the training defaults (Table II of the paper where it gives a value).

    Attributes:
        max_kl: trust-region size eta (Table II: 0.01).
        damping: Fisher damping, added once (in `cpo_step`).
        cg_iters: conjugate-gradient iterations per solve.
        backtrack_coeff: line-search shrink factor.
        max_backtracks: line-search tries.
        fvp_subsample: build the Fisher-vector product on every k-th row (team timestep)
            only, an approximation of the Fisher alone (g, b and the line search's KL use
            the whole batch, so the trust region holds either way). 5 is the CPO reference
            code's ``subsample_factor=0.2`` and OpenAI baselines' TRPO ``[::5]``; 1 uses the
            whole batch (exact).
        fisher: ``"layerwise"`` (exact, from per-layer factors; Normal policies whose
            parameters sit in `nn.Linear` / `nn.Conv1d` layers plus a state-independent
            scale, such as `connav_rl.models.make_actor`), ``"analytic"`` (exact, ``J v`` by
            `torch.func.jvp` and one backward; any Normal policy), ``"autograd"`` (double
            backward through the KL; any distribution), or ``"auto"``: layerwise when the
            policy fits (checked once against autograd), else analytic for a policy with an
            `AddStateIndependentNormalScale`, else autograd.
        chunk_size: samples per actor pass (exact: gradients and sums are accumulated);
            None: one chunk.
        debias_dual: use the cross-fitted ``r`` and ``s`` of two halves of the batch in the
            CPO dual (`cpo_step`'s ``halves``). The halves are disjoint sets of env streams
            when the batch has more than one stream (``[*B, T]`` with ``prod(B) > 1``), else
            the two halves of the time axis.
        recovery_fraction: rho in (0, 1]: when no point of the trust region satisfies the
            constraint, ask for the share rho of the largest cost decrease and spend the
            rest of the region on the reward (`CPOCase.PARTIAL_RECOVERY`, experimental);
            1 is the paper's recovery step, which follows the cost alone.
        infeasible_step: ``"recovery"`` (the paper's recovery step where no point of the
            trust region is feasible) or ``"hold"`` (keep the policy there,
            `CPOCase.HOLD`; experimental, ``docs/DECISIONS.md`` section 25).
        critic_lr: L-BFGS step size (Table II: 0.1).
        critic_iters: L-BFGS ``max_iter`` per fit (`torch.optim.LBFGS`'s default, 20).
        critic_history: L-BFGS ``history_size``.
        critic_line_search: L-BFGS ``line_search_fn``: ``"strong_wolfe"`` (``critic_lr`` is
            the line search's first trial) or None (every step is exactly ``critic_lr``
            times the L-BFGS direction).
        critic_centre_inputs: before each fit, centre the input of every linear layer of a
            critic on its mean over the batch (`connav_rl.models.ValueNet.centre_inputs`,
            output-preserving; experimental, ``docs/DECISIONS.md`` section 27); off, the
            paper's plain MLP.
    """

    max_kl: float = 0.01
    damping: float = 0.1
    cg_iters: int = 10
    backtrack_coeff: float = 0.8
    max_backtracks: int = 10
    fvp_subsample: int = 5
    fisher: str = "auto"
    chunk_size: int | None = 1024
    debias_dual: bool = True
    recovery_fraction: float = 1.0
    infeasible_step: str = "recovery"
    critic_lr: float = 0.1
    critic_iters: int = 20
    critic_history: int = 10
    critic_line_search: str | None = "strong_wolfe"
    critic_centre_inputs: bool = False

    def validate(self, prefix: str = "") -> None:
        """Range checks.

        Args:
            prefix: put before each option's name in the message (e.g. ``"algo."``).

        Raises:
            ValueError: naming the first bad option.
        """
        if not (self.max_kl > 0 and math.isfinite(self.max_kl)):
            raise ValueError(f"{prefix}max_kl must be > 0 and finite, got {self.max_kl!r}")
        if not self.damping >= 0:
            raise ValueError(f"{prefix}damping must be >= 0, got {self.damping!r}")
        if not 0 < self.backtrack_coeff < 1:
            raise ValueError(f"{prefix}backtrack_coeff must be in (0, 1), got {self.backtrack_coeff!r}")
        if self.fisher not in FISHER_KINDS:
            raise ValueError(f"{prefix}fisher must be one of {', '.join(FISHER_KINDS)}, got {self.fisher!r}")
        for name in ("cg_iters", "fvp_subsample", "critic_iters", "critic_history", "max_backtracks"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{prefix}{name} must be >= 1, got {getattr(self, name)!r}")
        check_recovery_fraction(self.recovery_fraction, f"{prefix}recovery_fraction")
        check_infeasible_step(self.infeasible_step, prefix)
        if self.chunk_size is not None and int(self.chunk_size) < 1:
            raise ValueError(f"{prefix}chunk_size must be >= 1 or null, got {self.chunk_size!r}")
        if not (self.critic_lr > 0 and math.isfinite(self.critic_lr)):
            raise ValueError(f"{prefix}critic_lr must be > 0 and finite, got {self.critic_lr!r}")
        if self.critic_line_search not in ("strong_wolfe", None):
            raise ValueError(f"{prefix}critic_line_search must be strong_wolfe or null, "
                             f"got {self.critic_line_search!r}")
        if not isinstance(self.critic_centre_inputs, bool):
            raise ValueError(f"{prefix}critic_centre_inputs must be true or false, "
                             f"got {self.critic_centre_inputs!r}")


def explained_variance(mse: float, target: torch.Tensor) -> float:
    """``1 - mse / Var(target)``: the share of the targets' variance that a critic predicts.

    This is R^2, the coefficient of determination: unlike the ``1 - Var(target - V) /
    Var(target)`` of OpenAI baselines it counts a constant offset of V as error too.

    Args:
        mse: the critic's mean squared error on ``target`` (Eq. 11's loss).
        target: ``[*]`` its targets; the variance is the population one (mean over samples,
            like the loss).

    Returns:
        1 for a perfect critic, 0 for one no better than the targets' mean, negative for
        worse; 0 when the targets are constant and predicted exactly, -inf when they are
        constant and missed.
    """
    var = float(target.detach().double().var(unbiased=False)) if target.numel() > 1 else 0.0
    if var == 0.0:
        return 0.0 if mse == 0.0 else float("-inf")
    return 1.0 - mse / var


def flat_params(params: list[torch.Tensor]) -> torch.Tensor:
    """The parameters as one new flat vector ``[P]`` (a copy, detached)."""
    return torch.cat([p.detach().reshape(-1) for p in params])


def set_flat_params(params: list[torch.Tensor], flat: torch.Tensor) -> None:
    """Copy a flat vector ``[P]`` into ``params`` in place (bit-exact, keeps storages)."""
    offset = 0
    with torch.no_grad():
        for p in params:
            n = p.numel()
            p.copy_(flat[offset : offset + n].view_as(p))
            offset += n
    if offset != flat.numel():
        raise ValueError(f"flat vector has {flat.numel()} entries, parameters {offset}")


class CPOUpdate:
    """One Algorithm 1 update of a `CPOLoss` per call of `step` (CPO, or TRPO when unconstrained).

    Args:
        loss: the loss module (it holds the actor and both critics, which are stepped in place).
        config: the step's settings; None: `CPOUpdateConfig`'s defaults.
        **overrides: `CPOUpdateConfig` fields that replace ``config``'s.

    Raises:
        TypeError: an override that is not a `CPOUpdateConfig` field.
        ValueError: an out-of-range setting (named).

    Each setting is also a property that reads and writes ``config`` (``update.max_kl``; a
    write is validated).

    Attributes:
        config: the validated settings.
        last_fisher: the Fisher-vector product the last step used.
        phase_hook: None, or called with each phase's name (``time_*``) at its end.
    """

    def __init__(self, loss: CPOLoss, config: CPOUpdateConfig | None = None, **overrides: Any) -> None:
        config = dataclasses.replace(config or CPOUpdateConfig(), **overrides)
        config.validate()
        self.loss = loss
        self.config = config
        self.phase_hook: Callable[[str], None] | None = None
        self.last_fisher: str | None = None
        self._fisher_auto: str | None = None  # what "auto" resolved to for this actor
        self._layerwise_verified = False

    @classmethod
    def from_config(cls, loss: CPOLoss, cfg: Any) -> CPOUpdate:
        """A `CPOUpdate` from any object with the `CPOUpdateConfig` fields (e.g. the ``algo`` config)."""
        return cls(loss, CPOUpdateConfig(**{f.name: getattr(cfg, f.name)
                                            for f in dataclasses.fields(CPOUpdateConfig)}))

    # ---------------------------------------------------------------- internals

    def row_chunks(self, batch: PreparedBatch, stride: int = 1, split: int | None = None) -> list[slice]:
        """Row slices of about ``chunk_size`` samples (every ``stride``-th row only).

        With ``split``, no slice straddles row ``split`` (the boundary of the two halves).
        """
        n_rows = batch.td.shape[0]
        per_row = max(1, batch.n_samples // n_rows)
        chunk = self.config.chunk_size
        rows_per_chunk = max(1, chunk // per_row) if chunk else n_rows
        span = rows_per_chunk * stride
        ranges = [(0, n_rows)] if split is None else [(0, split), (split, n_rows)]
        return [slice(start, min(start + span, hi), stride)
                for lo, hi in ranges for start in range(lo, hi, span)]

    def fisher_kind(self, batch: PreparedBatch) -> str:
        """The Fisher product to try first: ``fisher``, or what ``"auto"`` picks for the actor.

        ``"auto"``: the layerwise product for a Normal policy (tried, with a fallback, in
        `fisher_product`), the double-backward one for any other distribution.
        """
        if self.config.fisher != "auto":
            return self.config.fisher
        if self._fisher_auto is None:
            with torch.no_grad():
                dist = self.loss.actor_network.get_dist(batch.td[:1].clone())
            self._fisher_auto = "layerwise" if normal_of(dist) is not None else "autograd"
        return self._fisher_auto

    def fisher_product(self, kind: str, batch: PreparedBatch, fvp_chunks: list[slice],
                       kl_terms: list[torch.Tensor] | None):
        """The (undamped) Fisher-vector product of the mean KL at theta_old on ``fvp_chunks``.

        ``"layerwise"`` / ``"analytic"``: the exact Gauss-Newton form of the Gaussian KL
        Hessian (`connav_rl.objectives.fisher`); ``"autograd"``: double backward through
        the KL graph (any distribution), reusing ``kl_terms`` when given. Under ``"auto"``
        a policy the layerwise form does not fit falls back to ``"analytic"`` when its
        scale is an `AddStateIndependentNormalScale`, else to ``"autograd"``, once.
        Sets `last_fisher`.
        """
        loss = self.loss
        params = loss.actor_params
        tds = [batch.td[rows] for rows in fvp_chunks]
        counts = [batch.adv[rows].numel() for rows in fvp_chunks]
        dist_fn = loss.actor_network.get_dist
        if kind == "layerwise":
            try:
                fvp = LayerwiseGaussianFisher(loss.actor_network, dist_fn, params, tds, counts,
                                              verify=not self._layerwise_verified)
            except UnsupportedPolicy:
                if self.config.fisher == "layerwise":
                    raise
                independent = any(isinstance(m, AddStateIndependentNormalScale)
                                  for m in loss.actor_network.modules())
                kind = self._fisher_auto = "analytic" if independent else "autograd"
            else:
                self._layerwise_verified = True
                self.last_fisher = kind
                return fvp
        self.last_fisher = kind
        if kind == "analytic":
            return AnalyticGaussianFisher(loss.actor_network, dist_fn, params, tds, counts)
        if kl_terms is None:
            kl_terms = []
            for td, rows in zip(tds, fvp_chunks, strict=True):
                dist, old = loss.dist_pair(td)
                kl_terms.append(sum_kl(old, dist, batch.adv[rows].shape, batch.action[rows]))
        return fisher_vector_product(torch.stack(kl_terms).sum() / sum(counts), params)

    def fit_critic(self, critic: TensorDictModule, key: NestedKey, target: torch.Tensor,
                   tensordict: TensorDictBase) -> tuple[float, float]:
        """Minimise Eq. (11) by L-BFGS (step size ``critic_lr``).

        Returns:
            The loss before and after the fit.
        """
        cfg = self.config
        params = [p for p in critic.parameters() if p.requires_grad]
        optim = torch.optim.LBFGS(params, lr=cfg.critic_lr, max_iter=cfg.critic_iters,
                                  history_size=cfg.critic_history,
                                  line_search_fn=cfg.critic_line_search)
        inputs = tensordict.select(*critic.in_keys, strict=True).copy()
        target = target.detach()
        # a critic with output normalisation (connav_rl.models.ValueNet) is fitted on
        # standardised targets: the same minimiser, a well-scaled problem for L-BFGS
        net = getattr(critic, "module", None)
        if cfg.critic_centre_inputs and hasattr(net, "centre_inputs"):
            net.centre_inputs(inputs.get(critic.in_keys[0]))
        scale = net.renormalize(target) if hasattr(net, "renormalize") else 1.0

        def closure() -> torch.Tensor:
            optim.zero_grad()
            loss = (critic(inputs).get(key) - target).pow(2).mean() / scale**2  # Eq. (11)
            loss.backward()
            return loss

        before = float(optim.step(closure).detach()) * scale**2  # the first closure's loss
        optim.zero_grad(set_to_none=True)
        with torch.no_grad():
            return before, float((critic(inputs).get(key) - target).pow(2).mean())

    def _critics(self) -> list[tuple[str, TensorDictModule, NestedKey, NestedKey]]:
        """(name, critic, value key, target key) of V and, with a cost critic, V_c."""
        loss, tk = self.loss, self.loss.tensor_keys
        critics = [("critic", loss.critic_network, tk.value, tk.value_target)]
        if loss.cost_critic_network is not None:
            critics.append(("cost_critic", loss.cost_critic_network, tk.cost_value, tk.cost_value_target))
        return critics

    def fit_critics(self, tensordict: TensorDictBase) -> dict[str, float]:
        """The L-BFGS fits of V and V_c (Eq. 11) on a batch whose targets `step` computed.

        `step` runs them itself unless called with ``fit_critics=False``; this is the same
        fit, for a caller that overlaps it with other work (the policy has already stepped,
        so the fits can run while the next batch is collected).

        Returns:
            ``loss_critic_fitted`` and, with a cost critic, ``loss_cost_critic_fitted``: the
            losses after the fits.
        """
        return {f"loss_{name}_fitted": self.fit_critic(critic, vkey, tensordict.get(tkey), tensordict)[1]
                for name, critic, vkey, tkey in self._critics()}

    # ------------------------------------------------------------------ the update

    def step(self, tensordict: TensorDictBase, *, episode_cost: float | None = None,
             fit_critics: bool = True) -> TensorDict:
        """One policy and critic update of Algorithm 1 on a batch (see the module docstring).

        Args:
            tensordict: ``[*B, T]`` on-policy batch; advantages/targets are (re)computed.
            episode_cost: J_c measured by the caller (in the units of the loss's
                ``cost_units``); None estimates it from the batch (`CPOLoss.cost_stats`).
            fit_critics: run the two L-BFGS fits.

        Returns:
            `CPOLoss.forward`'s terms at the old parameters (``loss_critic`` and
            ``loss_cost_critic`` before the fit), plus ``cpo_case`` (int, a `CPOCase`),
            ``lambda``, ``nu``, ``q``, ``r``, ``s``, ``r_dual``, ``s_dual`` (the values the
            dual used), ``kl`` (the measured mean KL after the step, 0 when rejected),
            ``step_accepted``, ``step_fraction``, ``backtracks`` (false, 0 and 0 for
            `CPOCase.HOLD`, which takes no step and no line search),
            ``surrogate_improvement``, ``cost_surrogate_change``, ``expected_improvement``,
            ``predicted_kl``, ``predicted_cost_change`` (``b.x`` of the step before the line
            search), ``action_speed`` and ``expert_speed`` (mean norms of the deterministic
            and the expert actions), ``bc_share`` (with ``bc_connected_horizon``: the share of
            samples J_BC counts), ``ev_critic`` / ``ev_cost_critic`` (`explained_variance`
            of the batch's targets by the critics before their fit, i.e. on data they were
            not fitted on), when fitted ``loss_critic_fitted`` /
            ``loss_cost_critic_fitted``, and the wall times in seconds of each phase:
            ``time_advantages``, ``time_gradients`` (g, b and the Fisher product's factors
            or graph), ``time_cpo_step`` (the CG solves), ``time_line_search``,
            ``time_critics``.
        """
        loss, cfg = self.loss, self.config
        clock = [time.perf_counter()]
        timings: dict[str, float] = {}

        def lap(name: str) -> None:
            clock.append(time.perf_counter())
            timings[name] = clock[-1] - clock[-2]
            if self.phase_hook is not None:
                self.phase_hook(name)

        loss.compute_advantages(tensordict)
        if loss.config.lagrangian_lr > 0:
            measured = loss.cost_stats(tensordict).episode_cost if episode_cost is None else episode_cost
            loss.lagrange_multiplier.fill_(lagrangian_step(float(loss.lagrange_multiplier), measured,
                                                           loss.config.cost_limit, loss.config.lagrangian_lr))
        batch = loss.prepare(tensordict)
        lap("time_advantages")
        has_cost = loss.cost_critic_network is not None
        if episode_cost is not None and has_cost:
            batch.stats.episode_cost = float(episode_cost)
        use_cost = loss.config.constrained and has_cost
        params = loss.actor_params
        old_params = flat_params(params)
        full_fvp = cfg.fvp_subsample == 1
        kind = self.fisher_kind(batch)
        reuse_kl = full_fvp and kind == "autograd"  # the KL graph of the g pass serves the FVP

        # g, b at theta_old from one forward pass per chunk (sums of exact chunk gradients),
        # with debias_dual also per half of the batch (rows [0, split) and [split, R))
        n_rows = batch.td.shape[0]
        split = batch.split if use_cost and cfg.debias_dual and 0 < batch.split < n_rows else None
        chunks = self.row_chunks(batch, split=split)
        g_half = torch.zeros(2, old_params.numel(), dtype=old_params.dtype)
        b_half = torch.zeros_like(g_half) if use_cost else None
        old_dists: list[D.Distribution] = []
        kl_terms: list[torch.Tensor] = []
        totals = {"objective": 0.0, "surrogate": 0.0, "bc": 0.0, "cost_surrogate": 0.0}
        entropy = speed = 0.0
        for rows in chunks:
            dist, old = loss.dist_pair(batch.td[rows])
            surr = loss.surrogates(dist, batch, rows)
            h = int(split is not None and rows.start >= split)
            g_half[h] += flat_grad(surr["objective"], params, retain_graph=use_cost or reuse_kl)
            if use_cost:
                b_half[h] += flat_grad(surr["cost_surrogate"], params, retain_graph=reuse_kl)
            if reuse_kl:
                kl_terms.append(sum_kl(old, dist, surr["log_prob"].shape, batch.action[rows]))
            old_dists.append(old)
            for key in totals:
                if key in surr:
                    totals[key] += float(surr[key].detach())
            with torch.no_grad():
                log_prob = surr["log_prob"].detach()
                entropy += float(entropy_of(old, log_prob)) * log_prob.numel()
                speed += float(deterministic_action(old).norm(dim=-1).sum())
        del dist, surr
        g = g_half.sum(0)
        b = b_half.sum(0) if use_cost else None
        halves = None
        if split is not None:  # each half's sum, rescaled by its share of the rows, estimates the whole
            scale = torch.tensor([n_rows / split, n_rows / (n_rows - split)]).unsqueeze(1)
            g_half, b_half = g_half * scale, b_half * scale
            halves = ((g_half[0], g_half[1]), (b_half[0], b_half[1]))
        # Fisher-vector product of the mean KL(pi_old || pi_theta) at theta_old, on every
        # k-th row (team timestep) only when fvp_subsample = k > 1
        fvp_chunks = chunks if full_fvp else self.row_chunks(batch, stride=cfg.fvp_subsample)
        fvp = self.fisher_product(kind, batch, fvp_chunks, kl_terms if reuse_kl else None)
        lap("time_gradients")

        c = (batch.stats.episode_cost - loss.config.cost_limit) if use_cost else 0.0
        step, case, info = cpo_step(g, b, c, fvp, cfg.max_kl, cg_iters=cfg.cg_iters,
                                    damping=cfg.damping, halves=halves,
                                    half_weight=1.0 if split is None else split / n_rows,
                                    recovery_fraction=cfg.recovery_fraction,
                                    infeasible_step=cfg.infeasible_step)
        del fvp, kl_terms  # free the graphs and factors before the line search
        lap("time_cpo_step")

        def evaluate() -> tuple[float, float, float]:
            objective = cost = kl = 0.0
            with torch.no_grad():
                for rows, old in zip(chunks, old_dists, strict=True):
                    new = loss.actor_network.get_dist(batch.td[rows])
                    s = loss.surrogates(new, batch, rows)
                    objective += float(s["objective"])
                    cost += float(s["cost_surrogate"]) if use_cost else 0.0
                    kl += float(sum_kl(old, new, s["log_prob"].shape, batch.action[rows]))
            return objective, cost if use_cost else math.nan, kl / batch.n_samples

        if case == CPOCase.HOLD:  # no step to search along: the policy is kept as it is
            result = LineSearchResult(False, 0.0, 0, 0.0, totals["objective"], totals["cost_surrogate"])
        else:
            result = line_search(
                lambda flat: set_flat_params(params, flat), evaluate, old_params, step,
                max_kl=cfg.max_kl, surrogate_old=totals["objective"],
                require_improvement=case.current_policy_feasible,
                cost_surrogate_old=totals["cost_surrogate"] if use_cost else None,
                c=c if use_cost else None,
                backtrack_coeff=cfg.backtrack_coeff, max_backtracks=cfg.max_backtracks)
        lap("time_line_search")

        out: dict[str, Any] = {
            "loss_objective": -totals["surrogate"],
            "loss_bc": loss.bc_weight() * totals["bc"],
            "bc_mse": totals["bc"],
            "entropy": entropy / batch.n_samples,
            "action_speed": speed / batch.n_samples,
        }
        if batch.expert is not None:
            out["expert_speed"] = float(batch.expert.norm(dim=-1).mean())
        if batch.bc_mask is not None:
            out["bc_share"] = float(batch.bc_mask.mean())  # samples J_BC counts
        if loss.config.lagrangian_lr > 0:
            out["lagrange_multiplier"] = float(loss.lagrange_multiplier)
        if has_cost:
            out["loss_cost"] = totals["cost_surrogate"]
            out["episode_cost"] = batch.stats.episode_cost
            out["constraint_violation"] = batch.stats.episode_cost - loss.config.cost_limit
        out.update({
            "kl": result.kl, "cpo_case": int(case), "lambda": info["lam"], "nu": info["nu"],
            "q": info["q"], "r": info["r"], "s": info["s"],
            "r_dual": info.get("r_dual", info["r"]), "s_dual": info.get("s_dual", info["s"]),
            "predicted_cost_change_dual": info.get("predicted_cost_change_dual", 0.0),
            "expected_improvement": info["expected_improvement"],
            "predicted_kl": info["predicted_kl"],
            "predicted_cost_change": info.get("predicted_cost_change", 0.0),
            "step_accepted": result.accepted,
            "step_fraction": result.step_fraction, "backtracks": result.backtracks,
            "surrogate_improvement": result.surrogate - totals["objective"],
        })
        if use_cost:
            out["cost_surrogate_change"] = result.cost_surrogate - totals["cost_surrogate"]
        for name, critic, vkey, tkey in self._critics():
            target = tensordict.get(tkey)
            if fit_critics:
                before, after = self.fit_critic(critic, vkey, target, tensordict)
                out[f"loss_{name}_fitted"] = after
            else:
                with torch.no_grad():
                    before = float(loss.critic_loss(critic, vkey, target, tensordict))
            out[f"loss_{name}"] = before
            out[f"ev_{name}"] = explained_variance(before, target)
        lap("time_critics")
        out.update(timings)
        return TensorDict({k: torch.tensor(v) for k, v in out.items()}, batch_size=[])


expose_config(CPOUpdate, CPOUpdateConfig)


__all__ = ["FISHER_KINDS", "CPOUpdate", "CPOUpdateConfig", "explained_variance", "flat_params",
           "set_flat_params"]
