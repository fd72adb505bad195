"""Trust-region math against brute force: CG, the KL Fisher product, each CPO case, line search.

The truth for `cpo_step` is `scipy.optimize.minimize` (SLSQP) on the same small quadratic
problem with an explicit SPD matrix H (CG run to exactness); the infeasible and TRPO
steps are also checked against their closed forms. A deliberately wrong-signed variant
(the textbook dual fed with a reward gradient, a known pitfall) must fail the same
comparison, so the comparison can fail.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.optimize import minimize

from connav_rl.objectives.trust_region import (
    CPOCase,
    conjugate_gradient,
    cpo_step,
    cross_fitted_dual,
    fisher_vector_product,
    line_search,
)

N_PROBLEMS = 200
REL_TOL = 1e-4
pytestmark = pytest.mark.usefixtures("one_torch_thread")


# ---------------------------------------------------------------- problem generation



def _summed_kl_at_old(actor, tds):
    """Sum over batches of KL(pi_old || pi_theta) at theta_old, old side detached."""
    kl = 0.0
    for td in tds:
        dist = actor.get_dist(td.clone())
        with torch.no_grad():
            old = actor.get_dist(td.clone())
        kl = kl + torch.distributions.kl_divergence(old, dist).sum()
    return kl

def random_problem(rng: np.random.Generator):
    """An SPD H (eigenvalues in [0.3, 3]), g, b and delta, dims 2..6."""
    n = int(rng.integers(2, 7))
    q, _ = np.linalg.qr(rng.normal(size=(n, n)))
    h = q @ np.diag(rng.uniform(0.3, 3.0, n)) @ q.T
    h = 0.5 * (h + h.T)
    return h, rng.normal(size=n), rng.normal(size=n), float(rng.uniform(0.005, 0.1))


def c_for_case(case: CPOCase, h, b, delta, rng) -> float:
    """A constraint value c that puts the problem in ``case`` (margins keep SLSQP exact)."""
    boundary = math.sqrt(2.0 * delta * float(b @ np.linalg.solve(h, b)))  # sqrt(2 delta s)
    if case is CPOCase.ENTIRE_TRUST_REGION_FEASIBLE:
        return -rng.uniform(1.05, 3.0) * boundary
    if case is CPOCase.CONSTRAINT_CUTS_TRUST_REGION:
        return -rng.uniform(0.02, 0.98) * boundary
    if case is CPOCase.FEASIBLE_RECOVERY:
        return rng.uniform(0.02, 0.98) * boundary
    return rng.uniform(1.05, 3.0) * boundary


def solve(h, g, b, c, delta):
    """`cpo_step` with an exact (n-iteration) CG on the explicit H, in float64."""
    return solve_with(h, g, b, c, delta)


def solve_with(h, g, b, c, delta, **options):
    """`solve` with more `cpo_step` options."""
    ht = torch.tensor(h)
    x, case, info = cpo_step(
        torch.tensor(g), None if b is None else torch.tensor(b), c,
        lambda v: ht @ v, delta, cg_iters=2 * len(g), residual_tol=1e-30, **options,
    )
    return x.numpy(), case, info


def slsqp(objective_grad, h, delta, linear=None):
    """max objective_grad.x  s.t.  0.5 x.H.x <= delta  [and c + b.x <= 0], by SLSQP.

    Several starts; a result counts when it is feasible to 1e-9 (SLSQP's "positive
    directional derivative" exit at the optimum is accepted). Returns the best x or None.
    """
    n = len(objective_grad)
    cons = [{"type": "ineq", "fun": lambda x: delta - 0.5 * x @ h @ x, "jac": lambda x: -h @ x}]
    starts = [np.zeros(n), 0.01 * np.random.default_rng(n).normal(size=n)]
    if linear is not None:
        b, c = linear
        cons.append({"type": "ineq", "fun": lambda x: -(c + b @ x), "jac": lambda x: -b})
        hb = np.linalg.solve(h, b)
        radius = math.sqrt(2.0 * delta / float(b @ hb))
        starts += [-0.5 * radius * hb, -0.9 * radius * hb]
    best = None
    for x0 in starts:
        res = minimize(lambda x: -objective_grad @ x, x0, jac=lambda x: -objective_grad,
                       constraints=cons, method="SLSQP",
                       options={"ftol": 1e-14, "maxiter": 1000})
        x = res.x
        feasible = 0.5 * x @ h @ x <= delta * (1 + 1e-9)
        if linear is not None:
            feasible = feasible and linear[1] + linear[0] @ x <= 1e-9 * max(1.0, abs(linear[1]))
        if res.status in (0, 8) and feasible and (
            best is None or objective_grad @ x > objective_grad @ best
        ):
            best = x
    return best


def rel_err(x, ref) -> float:
    return float(np.linalg.norm(x - ref) / max(np.linalg.norm(ref), 1e-12))


# ---------------------------------------------------------------- conjugate gradient / FVP


def test_conjugate_gradient_solves_spd_system_exactly_in_n_iterations():
    rng = np.random.default_rng(0)
    h, g, _, _ = random_problem(rng)
    n = len(g)
    ht = torch.tensor(h)
    x = conjugate_gradient(lambda v: ht @ v, torch.tensor(g), iters=n, residual_tol=0.0)
    np.testing.assert_allclose(x.numpy(), np.linalg.solve(h, g), rtol=1e-8, atol=1e-10)
    # fewer iterations than dimensions is not exact, and one iteration is the Cauchy point
    x1 = conjugate_gradient(lambda v: ht @ v, torch.tensor(g), iters=1).numpy()
    np.testing.assert_allclose(x1, (g @ g) / (g @ h @ g) * g, rtol=1e-10)


def test_conjugate_gradient_stops_at_residual_tol_and_on_non_positive_curvature():
    h = torch.diag(torch.tensor([1.0, 2.0, 4.0], dtype=torch.float64))
    calls = []

    def fvp(v):
        calls.append(1)
        return h @ v

    b = torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64)  # an eigenvector: one step solves it
    x = conjugate_gradient(fvp, b, iters=10, residual_tol=1e-20)
    assert len(calls) == 1
    torch.testing.assert_close(x, b)
    neg = -torch.eye(2, dtype=torch.float64)
    x = conjugate_gradient(lambda v: neg @ v, torch.ones(2, dtype=torch.float64), iters=5)
    assert torch.equal(x, torch.zeros(2, dtype=torch.float64))  # no step along p.H.p <= 0


def test_fisher_vector_product_is_the_kl_hessian_at_the_old_parameters():
    torch.manual_seed(0)
    obs = torch.randn(64, 3, dtype=torch.float64)
    w_old = torch.randn(2, 3, dtype=torch.float64)
    log_std_old = torch.tensor([-0.3, 0.2], dtype=torch.float64)
    theta_old = torch.cat([w_old.reshape(-1), log_std_old])

    def mean_kl(theta):  # KL(old || new) of N(W o, exp(log_std)) averaged over obs
        w, ls = theta[:6].reshape(2, 3), theta[6:]
        old = torch.distributions.Normal(obs @ w_old.T, log_std_old.exp())
        new = torch.distributions.Normal(obs @ w.T, ls.exp())
        return torch.distributions.kl_divergence(old, new).sum(-1).mean()

    hessian = torch.autograd.functional.hessian(mean_kl, theta_old)
    theta = theta_old.clone().requires_grad_(True)
    fvp = fisher_vector_product(mean_kl(theta), [theta], damping=0.1)
    v = torch.randn(8, dtype=torch.float64)
    torch.testing.assert_close(fvp(v), hessian @ v + 0.1 * v)
    torch.testing.assert_close(fvp(v), fvp(v))  # reusable: the graph is kept
    # and that Hessian is the Gaussian Fisher: mean_i o_i o_i^T / sigma^2 blocks, 2 for log std
    fisher = torch.zeros(8, 8, dtype=torch.float64)
    for d in range(2):
        block = slice(3 * d, 3 * d + 3)
        fisher[block, block] = obs.T @ obs / len(obs) / log_std_old[d].exp() ** 2
        fisher[6 + d, 6 + d] = 2.0
    torch.testing.assert_close(hessian, fisher)


def test_block_conjugate_gradient_runs_each_row_exactly_as_alone():
    rng = np.random.default_rng(1)
    n = 12
    a = rng.normal(size=(n, n))
    h = torch.tensor(a @ a.T + 0.5 * np.eye(n))
    rhs = torch.tensor(rng.normal(size=(3, n)))
    rhs[1] = 0.0  # solved before the first product: must stop at once
    rhs[2] = torch.linalg.eigh(h).eigenvectors[:, 0]  # one product solves it
    block_calls = []

    def block_fvp(v):
        block_calls.append(v.shape[0])
        return v @ h

    for iters in (1, 4, 2 * n):
        block_calls.clear()
        x = conjugate_gradient(block_fvp, rhs, iters=iters, residual_tol=1e-20)
        ref = torch.stack([conjugate_gradient(lambda v: h @ v, b, iters=iters,
                                              residual_tol=1e-20) for b in rhs])
        torch.testing.assert_close(x, ref, rtol=1e-9, atol=1e-12)
        # one block product per iteration (the first row converges within n of them)
        assert len(block_calls) == iters if iters < n else len(block_calls) <= n + 1
        assert block_calls[0] == 2 and (iters < 2 or block_calls[1] == 1)  # finished rows drop
    # a row along negative curvature stops and keeps its iterate, the other row goes on
    hn = torch.diag(torch.tensor([1.0, -1.0, 2.0], dtype=torch.float64))
    rows = torch.tensor([[0.0, 1.0, 0.0], [1.0, 0.0, 1.0]], dtype=torch.float64)
    x = conjugate_gradient(lambda v: v @ hn, rows, iters=5)
    torch.testing.assert_close(x, torch.stack([conjugate_gradient(lambda v: hn @ v, b, iters=5)
                                               for b in rows]))
    assert torch.equal(x[0], torch.zeros(3, dtype=torch.float64))


def test_cpo_step_with_a_block_product_equals_the_two_separate_solves():
    rng = np.random.default_rng(2)
    for case in (CPOCase.CONSTRAINT_CUTS_TRUST_REGION, CPOCase.FEASIBLE_RECOVERY):
        h, g, b, delta = random_problem(rng)
        c = c_for_case(case, h, b, delta, rng)
        ht = torch.tensor(h)
        calls = []

        def block(v, calls=calls, ht=ht):
            calls.append(tuple(v.shape))
            return v @ ht  # H symmetric: rows of v times H

        block.batched = True
        args = (torch.tensor(g), torch.tensor(b), c)
        x_block, case_block, info_block = cpo_step(*args, block, delta, cg_iters=3, damping=0.1)
        x_ref, case_ref, info_ref = cpo_step(*args, lambda v, ht=ht: ht @ v, delta,
                                             cg_iters=3, damping=0.1)
        assert case_block is case_ref is case
        torch.testing.assert_close(x_block, x_ref)
        assert info_block["q"] == pytest.approx(info_ref["q"], rel=1e-12)
        assert info_block["s"] == pytest.approx(info_ref["s"], rel=1e-12)
        assert calls == [(2, len(g))] * 3  # both solves in one product per iteration


# ---------------------------------------------------------------- analytic Fisher products


def _normal_actor(mean_net: torch.nn.Module, act_dim: int, state_independent: bool = True,
                  init_log_std: float = -0.3):
    """A float64 ProbabilisticActor N(mean_net(obs), sigma) on the key ``observation``."""
    from tensordict.nn import (
        AddStateIndependentNormalScale,
        NormalParamExtractor,
        TensorDictModule,
    )
    from torchrl.modules import IndependentNormal, ProbabilisticActor

    head = (AddStateIndependentNormalScale(act_dim, init_value=init_log_std)
            if state_independent else NormalParamExtractor())
    module = TensorDictModule(torch.nn.Sequential(mean_net, head), in_keys=["observation"],
                              out_keys=["loc", "scale"])
    return ProbabilisticActor(module, in_keys=["loc", "scale"], out_keys=["action"],
                              distribution_class=IndependentNormal).double()


class _ConvMean(torch.nn.Module):
    """A tiny lidar-like mean net: padded, strided and dilated Conv1d, a Linear applied per
    position (several rows per sample), a Linear on [features, extra inputs], tanh."""

    def __init__(self, beams=9, extra=2, act=2, out_scale=1.0):
        super().__init__()
        self.beams = beams
        self.conv = torch.nn.Conv1d(1, 2, 3, stride=2, padding=1)
        self.conv2 = torch.nn.Conv1d(2, 2, 2, dilation=2)
        length = (beams + 2 - 3) // 2 + 1 - 2
        self.per_position = torch.nn.Linear(2, 2)
        self.fc = torch.nn.Linear(2 * length + extra, 4)
        self.out = torch.nn.Linear(4, act)
        self.out_scale = out_scale

    def forward(self, obs):
        lead = obs.shape[:-1]
        scan = obs[..., : self.beams].reshape(-1, 1, self.beams)
        h = torch.tanh(self.conv2(torch.tanh(self.conv(scan))))  # [S, 2, L]
        h = torch.tanh(self.per_position(h.transpose(1, 2)))  # rows: S * L
        h = torch.cat([h.flatten(1).reshape(*lead, -1), obs[..., self.beams:]], -1)
        return self.out_scale * self.out(torch.tanh(self.fc(h)))


def _obs_td(batch_shape, dim, seed=0):
    from tensordict import TensorDict

    gen = torch.Generator().manual_seed(seed)
    return TensorDict({"observation": torch.rand(*batch_shape, dim, generator=gen,
                                                 dtype=torch.float64)}, list(batch_shape))


def _explicit_kl_hessian(actor, tds, n_samples):
    """d^2/dtheta^2 of mean_i KL(pi_old || pi_theta) at theta_old, by torch.autograd.functional."""
    from torch.func import functional_call

    class DistOf(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.actor = actor

        def forward(self, td):
            dist = self.actor.get_dist(td.clone())
            return dist.base_dist.loc, dist.base_dist.scale

    wrapper = DistOf()
    names = [n for n, _ in wrapper.named_parameters()]
    shapes = [p.shape for _, p in wrapper.named_parameters()]
    theta_old = torch.cat([p.detach().reshape(-1) for p in wrapper.parameters()])
    with torch.no_grad():
        olds = [wrapper(td) for td in tds]

    def mean_kl(theta):
        params, offset = {}, 0
        for name, shape in zip(names, shapes):
            n = math.prod(shape)
            params[name] = theta[offset:offset + n].view(shape)
            offset += n
        total = 0.0
        for td, (loc_old, scale_old) in zip(tds, olds):
            loc, scale = functional_call(wrapper, params, (td,))
            kl = torch.distributions.kl_divergence(torch.distributions.Normal(loc_old, scale_old),
                                                   torch.distributions.Normal(loc, scale))
            total = total + kl.sum()
        return total / n_samples

    return torch.autograd.functional.hessian(mean_kl, theta_old)


def _fvps(actor, tds, counts):
    from connav_rl.objectives.fisher import AnalyticGaussianFisher, LayerwiseGaussianFisher

    params = list(actor.parameters())
    return (LayerwiseGaussianFisher(actor, actor.get_dist, params, tds, counts),
            AnalyticGaussianFisher(actor, actor.get_dist, params, tds, counts))


def _as_matrix(fvp, n):
    return torch.stack([fvp(e) for e in torch.eye(n, dtype=torch.float64)])


def test_analytic_fisher_products_are_the_explicit_kl_hessian_on_a_tiny_conv_net():
    torch.manual_seed(0)
    actor = _normal_actor(_ConvMean(), 2)
    with torch.no_grad():  # generic values (the default init has zero biases)
        for p in actor.parameters():
            p.add_(0.3 * torch.randn_like(p))
    tds = [_obs_td((3, 2), 11, seed=1), _obs_td((2, 2), 11, seed=2)]  # two uneven chunks
    counts = [6, 4]
    hessian = _explicit_kl_hessian(actor, tds, 10)
    n = hessian.shape[0]
    layerwise, analytic = _fvps(actor, tds, counts)
    torch.testing.assert_close(_as_matrix(layerwise, n), hessian, rtol=1e-9, atol=1e-12)
    torch.testing.assert_close(layerwise(torch.eye(n, dtype=torch.float64)), hessian,
                               rtol=1e-9, atol=1e-12)  # the block form, all at once
    torch.testing.assert_close(_as_matrix(analytic, n), hessian, rtol=1e-9, atol=1e-12)
    # the log-std block is 2 I with no cross terms (exp mapping), the mean block is PSD
    torch.testing.assert_close(hessian[-2:, -2:], 2.0 * torch.eye(2, dtype=torch.float64))
    assert float(hessian[-2:, :-2].abs().max()) < 1e-12
    assert float(torch.linalg.eigvalsh(hessian).min()) > -1e-10
    # and the double-backward product agrees (the general fallback)
    kl = _summed_kl_at_old(actor, tds)
    autograd = fisher_vector_product(kl / 10, list(actor.parameters()))
    torch.testing.assert_close(_as_matrix(autograd, n), hessian, rtol=1e-9, atol=1e-12)


def test_the_explicit_hessian_comparison_detects_a_wrong_fisher_weight():
    """The truth is strict enough to fail: 1 / sigma instead of 1 / sigma^2 is caught."""
    actor = _normal_actor(_ConvMean(), 2, init_log_std=-0.5)
    tds, counts = [_obs_td((4,), 11, seed=3)], [4]
    hessian = _explicit_kl_hessian(actor, tds, 4)
    layerwise, _ = _fvps(actor, tds, counts)
    layerwise.w = layerwise.w * math.exp(-0.5)  # 1 / sigma^2 -> 1 / sigma (sigma = e^-0.5)
    wrong = _as_matrix(layerwise, hessian.shape[0])
    assert not torch.allclose(wrong, hessian, rtol=1e-3, atol=1e-6)


def test_analytic_fisher_on_the_papers_policy_equals_the_double_backward_product():
    from connav_env.config import EnvConfig
    from connav_rl.models import make_actor

    torch.manual_seed(1)
    cfg = EnvConfig(n_robots=3)
    actor = make_actor(cfg).double()
    with torch.no_grad():
        for p in actor.parameters():
            p.add_(0.05 * torch.randn_like(p))
    from tensordict import TensorDict

    gen = torch.Generator().manual_seed(4)
    tds = [TensorDict({"agents": TensorDict({"observation": torch.rand(
        rows, 3, cfg.obs_dim, generator=gen, dtype=torch.float64)}, [rows, 3])}, [rows])
        for rows in (5, 3)]
    counts = [15, 9]
    layerwise, analytic = _fvps(actor, tds, counts)
    kl = _summed_kl_at_old(actor, tds)
    params = list(actor.parameters())
    autograd = fisher_vector_product(kl / 24, params)
    v = torch.randn(3, sum(p.numel() for p in params), dtype=torch.float64)
    ref = torch.stack([autograd(row) for row in v])
    torch.testing.assert_close(layerwise(v), ref, rtol=1e-9, atol=1e-12)
    torch.testing.assert_close(analytic(v), ref, rtol=1e-9, atol=1e-12)
    # log std (the last parameter): F v = 2 v there
    torch.testing.assert_close(layerwise(v)[:, -2:], 2.0 * v[:, -2:])


def test_state_dependent_scale_analytic_product_and_layerwise_refusal():
    from connav_rl.objectives.fisher import UnsupportedPolicy

    torch.manual_seed(2)
    net = torch.nn.Sequential(torch.nn.Linear(4, 6), torch.nn.Tanh(), torch.nn.Linear(6, 4))
    actor = _normal_actor(net, 2, state_independent=False)
    tds, counts = [_obs_td((7,), 4, seed=5)], [7]
    hessian = _explicit_kl_hessian(actor, tds, 7)
    from connav_rl.objectives.fisher import AnalyticGaussianFisher, LayerwiseGaussianFisher

    params = list(actor.parameters())
    analytic = AnalyticGaussianFisher(actor, actor.get_dist, params, tds, counts)
    torch.testing.assert_close(_as_matrix(analytic, hessian.shape[0]), hessian,
                               rtol=1e-9, atol=1e-12)
    with pytest.raises(UnsupportedPolicy, match="state-dependent"):
        LayerwiseGaussianFisher(actor, actor.get_dist, params, tds, counts)


def test_layerwise_fisher_refuses_structures_it_would_get_wrong():
    from connav_rl.objectives.fisher import LayerwiseGaussianFisher, UnsupportedPolicy, normal_of

    class Tied(torch.nn.Module):  # a weight also used outside its layer's forward
        def __init__(self):
            super().__init__()
            self.a = torch.nn.Linear(3, 3)
            self.b = torch.nn.Linear(3, 2)

        def forward(self, obs):
            h = torch.tanh(self.a(obs))
            return self.b(h @ self.a.weight)

    class Normed(torch.nn.Module):  # a parameter outside Linear / Conv1d
        def __init__(self):
            super().__init__()
            self.a = torch.nn.Linear(3, 3)
            self.norm = torch.nn.LayerNorm(3)
            self.b = torch.nn.Linear(3, 2)

        def forward(self, obs):
            return self.b(self.norm(self.a(obs)))

    for net, match in ((Tied(), r"J\^T u"), (Normed(), "outside Linear")):
        actor = _normal_actor(net, 2)
        td = _obs_td((5,), 3)
        with pytest.raises(UnsupportedPolicy, match=match):
            LayerwiseGaussianFisher(actor, actor.get_dist, list(actor.parameters()), [td], [5])
    tanh_normal = torch.distributions.TransformedDistribution(
        torch.distributions.Normal(torch.zeros(2), torch.ones(2)),
        [torch.distributions.TanhTransform()])
    assert normal_of(tanh_normal) is None


# ---------------------------------------------------------------- CG in sample space


def _tiny_layerwise(seed=0):
    """The tiny conv net's float64 actor (generic weights), its layerwise product, P."""
    from connav_rl.objectives.fisher import LayerwiseGaussianFisher

    torch.manual_seed(seed)
    actor = _normal_actor(_ConvMean(), 2)
    with torch.no_grad():
        for p in actor.parameters():
            p.add_(0.3 * torch.randn_like(p))
    tds = [_obs_td((3, 2), 11, seed=1), _obs_td((2, 2), 11, seed=2)]  # two uneven chunks
    params = list(actor.parameters())
    fvp = LayerwiseGaussianFisher(actor, actor.get_dist, params, tds, [6, 4])
    return actor, tds, fvp, sum(p.numel() for p in params)


def flat_grad_of(y, params):
    """dy/dparams as one flat vector (zeros for unused parameters)."""
    grads = torch.autograd.grad(y, params, retain_graph=True, allow_unused=True)
    return torch.cat([torch.zeros(p.numel(), dtype=p.dtype) if g is None else g.reshape(-1)
                      for p, g in zip(params, grads)])


def test_gram_is_the_jacobian_gram_of_the_linear_layers_by_autograd():
    """G = J_L J_L^T against J from autograd, one layer at a time and all together; the
    per-position layer has several rows per sample, the last layer's bias matters."""
    actor, tds, fvp, _ = _tiny_layerwise()
    params = list(actor.parameters())
    rows = []
    for td in tds:  # J of loc [S, A] w.r.t. every parameter, by autograd (sample-major rows)
        loc = actor.get_dist(td.clone()).base_dist.loc.reshape(-1, 2)
        for s in range(loc.shape[0]):
            for a in range(2):
                rows.append(flat_grad_of(loc[s, a], params))
    jac = torch.stack(rows)  # [S A, P]
    n_samples = jac.shape[0] // 2
    order = torch.arange(2 * n_samples).view(n_samples, 2).T.reshape(-1)  # action-major
    for layers in ([fvp.linear[0]], [fvp.linear[2]], fvp.linear):
        cols = torch.zeros(jac.shape[1], dtype=torch.bool)
        for lin in layers:
            for where in (lin.weight, lin.bias):
                cols[where] = True
        j_l = jac[order][:, cols]
        torch.testing.assert_close(fvp.gram(layers), j_l @ j_l.T, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("iters", [1, 3, 60])
def test_sample_space_solve_runs_the_parameter_space_cg(iters):
    """Same iterates as `conjugate_gradient` (float64): any subset of layers in sample space,
    a zero right-hand side that stops at once, and rows that stop on negative curvature."""
    _, _, fvp, n = _tiny_layerwise()
    gen = torch.Generator().manual_seed(3)
    rhs = torch.randn(3, n, generator=gen, dtype=torch.float64)
    rhs[1] = 0.0
    for damping in (0.1, -0.05):  # -0.05: H is indefinite, some rows stop on p.H.p <= 0
        ref = conjugate_gradient(lambda v, d=damping: fvp(v) + d * v, rhs, iters, 1e-20)
        for layers in (fvp.linear, fvp.linear[:1], fvp.linear[1:]):
            x = fvp.solve(rhs, iters, 1e-20, damping, layers=layers)
            torch.testing.assert_close(x, ref, rtol=1e-8, atol=1e-10)
        torch.testing.assert_close(fvp.solve(rhs[0], iters, 1e-20, damping, layers=fvp.linear),
                                   ref[0], rtol=1e-8, atol=1e-10)  # a single vector
        assert torch.equal(ref[1], torch.zeros(n, dtype=torch.float64))
    if iters == 60:  # converged: the solution of (F + dI) x = b
        ref_exact = torch.linalg.solve(_as_matrix(fvp, n) + 0.1 * torch.eye(n, dtype=torch.float64),
                                       rhs.T).T
        torch.testing.assert_close(fvp.solve(rhs, iters, 1e-20, 0.1, layers=fvp.linear), ref_exact,
                                   rtol=1e-7, atol=1e-9)


def _papers_layerwise(dtype, samples=120, seed=1):
    import copy

    from tensordict import TensorDict

    from connav_env.config import EnvConfig
    from connav_rl.models import make_actor
    from connav_rl.objectives.fisher import LayerwiseGaussianFisher

    torch.manual_seed(seed)
    cfg = EnvConfig(n_robots=3)
    actor = make_actor(cfg)
    with torch.no_grad():
        for p in actor.parameters():
            p.add_(0.05 * torch.randn_like(p))
    actor = copy.deepcopy(actor).to(dtype)
    gen = torch.Generator().manual_seed(4)
    obs = torch.rand(samples // 3, 3, cfg.obs_dim, generator=gen).to(dtype)
    td = TensorDict({"agents": TensorDict({"observation": obs}, [samples // 3, 3])},
                    [samples // 3])
    params = list(actor.parameters())
    return LayerwiseGaussianFisher(actor, actor.get_dist, params, [td], [samples]), params


def test_sample_space_cpo_step_on_the_papers_policy_equals_the_plain_one():
    """`cpo_step` through the product's `solve` against the same product without it: the
    same case and step (float64, the defaults' three lockstep solves); in float32 the two
    differ from the float64 step by the same rounding."""
    results = {}
    for dtype in (torch.float64, torch.float32):
        fvp, params = _papers_layerwise(dtype)
        n = sum(p.numel() for p in params)
        gen = torch.Generator().manual_seed(5)
        u = torch.randn(4, fvp.w.shape[0], 2, generator=gen, dtype=torch.float64).to(dtype)
        g, b1, b2, b = fvp._jt(u)  # gradients of the mean (in range(J^T))
        g = g + 1e-3 * torch.randn(n, generator=gen, dtype=torch.float64).to(dtype)
        assert id(fvp.linear[0]) in map(id, fvp.sample_space_layers(3, 4))  # 672 x 256: sample space

        def plain(v, fvp=fvp):  # the same product, no `solve` attribute: the parameter-space CG
            return fvp(v)

        plain.batched = True
        # 4 iterations: later ones amplify rounding on such random data (a 1e-12 change of
        # the right-hand side moves the 10th iterate by percents, in either space)
        kw = dict(cg_iters=4, damping=0.1, halves=((g, g), (b1, b2)))
        results[dtype] = [cpo_step(g, b, 0.5, f, 0.01, **kw) for f in (fvp, plain)]
    (x_s, case_s, info_s), (x_p, case_p, info_p) = results[torch.float64]
    assert case_s is case_p
    torch.testing.assert_close(x_s, x_p, rtol=1e-7, atol=1e-9)
    for key in ("q", "r", "s", "s_dual"):
        assert info_s[key] == pytest.approx(info_p[key], rel=1e-8)
    for x32, _, info32 in results[torch.float32]:
        err = float((x32.double() - x_p).norm() / x_p.norm())
        assert err < 1e-3, err
        assert info32["q"] == pytest.approx(info_p["q"], rel=1e-3)


def test_sample_space_layers_follow_the_cost_model():
    fvp, _ = _papers_layerwise(torch.float32, samples=1638)
    assert fvp.sample_space_layers(3, 1) == []  # one product: forming G never pays
    chosen = {id(lin) for lin in fvp.sample_space_layers(3, 10)}
    assert id(fvp.linear[0]) in chosen and id(fvp.linear[-1]) not in chosen  # 672 x 256 in, 64 x 2 out
    more = {id(lin) for lin in fvp.sample_space_layers(3, 30)}  # more iterations: at least those
    assert chosen <= more


# ---------------------------------------------------------------- cpo_step vs brute force


@pytest.mark.parametrize(
    "case",
    [CPOCase.ENTIRE_TRUST_REGION_FEASIBLE, CPOCase.CONSTRAINT_CUTS_TRUST_REGION,
     CPOCase.FEASIBLE_RECOVERY],
    ids=lambda c: c.name,
)
def test_cpo_step_matches_slsqp_in_each_feasible_case(case):
    rng = np.random.default_rng(1000 + int(case))
    n_active = n_reversed = 0
    for _ in range(N_PROBLEMS):
        h, g, b, delta = random_problem(rng)
        c = c_for_case(case, h, b, delta, rng)
        x, got_case, info = solve(h, g, b, c, delta)
        assert got_case is case
        ref = slsqp(g, h, delta, linear=(b, c))
        assert ref is not None, "brute force found no feasible optimum"
        assert rel_err(x, ref) <= REL_TOL, (rel_err(x, ref), info)
        n_active += info["nu"] > 0
        n_reversed += c < 0 and info["r"] < 0  # -r / c < 0: the interval [0, -r/c] is empty
        # the returned step is feasible for both constraints
        assert 0.5 * x @ h @ x <= delta * (1 + 1e-8)
        assert c + b @ x <= 1e-8 * max(1.0, abs(c))
    if case is CPOCase.CONSTRAINT_CUTS_TRUST_REGION:
        # both sub-cases of the dual are exercised: constraint active and not, and the
        # instances where a clamp to [0, r/c] would have reversed bounds
        assert 0.2 * N_PROBLEMS <= n_active <= 0.8 * N_PROBLEMS
        assert n_reversed >= 0.2 * N_PROBLEMS
    elif case is CPOCase.FEASIBLE_RECOVERY:
        assert n_active >= 0.5 * N_PROBLEMS
    else:
        assert n_active == 0


def test_infeasible_case_is_the_recovery_step_and_the_least_infeasible_point():
    rng = np.random.default_rng(7)
    for _ in range(N_PROBLEMS):
        h, g, b, delta = random_problem(rng)
        c = c_for_case(CPOCase.INFEASIBLE_RECOVERY, h, b, delta, rng)
        x, case, info = solve(h, g, b, c, delta)
        assert case is CPOCase.INFEASIBLE_RECOVERY
        hb = np.linalg.solve(h, b)
        s = b @ hb
        np.testing.assert_allclose(x, -math.sqrt(2 * delta / s) * hb, rtol=1e-9)
        ref = slsqp(-b, h, delta)  # min b.x over the trust region
        assert rel_err(x, ref) <= REL_TOL
        assert info["lam"] == 0.0 and info["nu"] == pytest.approx(math.sqrt(2 * delta / s))


@pytest.mark.parametrize("rho", [0.3, 0.7, 0.95])
def test_partial_recovery_is_the_optimum_of_the_relaxed_problem(rho):
    # infeasible problems: with rho < 1 the step must solve max g.x s.t. b.x <= -rho sqrt(2 delta s)
    rng = np.random.default_rng(int(100 * rho))
    n_active = 0
    for _ in range(N_PROBLEMS):
        h, g, b, delta = random_problem(rng)
        c = c_for_case(CPOCase.INFEASIBLE_RECOVERY, h, b, delta, rng)
        x, case, info = solve_with(h, g, b, c, delta, recovery_fraction=rho)
        assert case is CPOCase.PARTIAL_RECOVERY and not case.current_policy_feasible
        target = rho * math.sqrt(2 * delta * float(b @ np.linalg.solve(h, b)))
        ref = slsqp(g, h, delta, linear=(b, target))
        assert ref is not None, "brute force found no feasible optimum"
        assert rel_err(x, ref) <= REL_TOL, (rel_err(x, ref), info)
        assert 0.5 * x @ h @ x <= delta * (1 + 1e-8)
        assert b @ x <= -target * (1 - 1e-8)  # at least the share rho of the largest decrease
        assert info["predicted_cost_change"] == pytest.approx(float(b @ x))
        n_active += info["nu"] > 0
    assert n_active >= 0.5 * N_PROBLEMS  # mostly the cost share binds


def test_partial_recovery_by_hand_and_its_argument_checks():
    eye = torch.eye(2, dtype=torch.float64)
    g, b = torch.tensor([1.0, 1.0], dtype=torch.float64), torch.tensor([1.0, 0.0], dtype=torch.float64)
    # c = 2 > sqrt(2 delta s) = 1; rho = 0.6: max x1 + x2 s.t. x1 <= -0.6, |x| <= 1 -> (-0.6, 0.8)
    x, case, _ = cpo_step(g, b, 2.0, lambda v: eye @ v, 0.5, cg_iters=2, recovery_fraction=0.6)
    assert case is CPOCase.PARTIAL_RECOVERY
    torch.testing.assert_close(x, torch.tensor([-0.6, 0.8], dtype=torch.float64))
    # rho = 1 is the paper's recovery step, and a feasible problem ignores rho
    x, case, _ = cpo_step(g, b, 2.0, lambda v: eye @ v, 0.5, cg_iters=2, recovery_fraction=1.0)
    assert case is CPOCase.INFEASIBLE_RECOVERY
    torch.testing.assert_close(x, -b)
    x, case, _ = cpo_step(g, b, -0.5, lambda v: eye @ v, 0.5, cg_iters=2, recovery_fraction=0.6)
    assert case is CPOCase.CONSTRAINT_CUTS_TRUST_REGION
    torch.testing.assert_close(x, torch.tensor([0.5, math.sqrt(0.75)], dtype=torch.float64))
    for bad in (0.0, -0.5, 1.5, math.nan):
        with pytest.raises(ValueError, match="recovery_fraction"):
            cpo_step(g, b, 2.0, lambda v: eye @ v, 0.5, recovery_fraction=bad)
    # halves b +- (0, 3) (s~ < 0) with c = 0.3 < sqrt(2 delta s) = 1: the sample problem is
    # feasible, so the step is its feasible recovery, b.x = -0.3, not a partial step
    up = torch.tensor([0.0, 3.0], dtype=torch.float64)
    halves = ((g, g), (b + up, b - up))
    x, case, info = cpo_step(g, b, 0.3, lambda v: eye @ v, 0.5, cg_iters=2, halves=halves, recovery_fraction=0.7)
    assert case is CPOCase.FEASIBLE_RECOVERY and info["s_dual"] < 0
    assert float(b @ x) == pytest.approx(-0.3)


@pytest.mark.parametrize("case", list(CPOCase)[:4])
def test_hold_is_zero_exactly_where_the_recovery_step_is_taken_and_changes_nothing_else(case):
    # infeasible_step="hold" replaces only INFEASIBLE_RECOVERY, by x = 0; every other case
    # is bit for bit the paper's step, with and without cross-fitted halves
    rng = np.random.default_rng(2000 + int(case))
    n_held = n_hidden = 0
    for k in range(N_PROBLEMS):
        h, g, b, delta = random_problem(rng)
        c = c_for_case(case, h, b, delta, rng)
        options = {}
        if k % 2:  # halves whose noise may hide the cost direction (s~ <= 0) or not
            noise = rng.normal(size=len(b)) * rng.uniform(0.0, 2.0) * np.linalg.norm(b)
            options["halves"] = tuple((torch.tensor(u + v), torch.tensor(u - v))
                                      for u, v in ((g, 0.0 * g), (b, noise)))
        x_rec, case_rec, info_rec = solve_with(h, g, b, c, delta, **options)
        x_hold, case_hold, info_hold = solve_with(h, g, b, c, delta, infeasible_step="hold", **options)
        if case_rec is CPOCase.INFEASIBLE_RECOVERY:
            assert case_hold is CPOCase.HOLD and not case_hold.current_policy_feasible
            assert not x_hold.any()
            assert info_hold["predicted_kl"] == info_hold["predicted_cost_change"] == 0.0
            assert info_hold["s"] == info_rec["s"] and info_hold["s_dual"] == info_rec["s_dual"]
            n_held += 1
            n_hidden += info_rec["s_dual"] <= 0  # the branch of a cost direction the halves hide
        else:
            assert case_hold is case_rec
            np.testing.assert_array_equal(x_hold, x_rec)
            assert info_hold == info_rec
    if case is CPOCase.INFEASIBLE_RECOVERY:
        assert n_held == N_PROBLEMS and 0 < n_hidden < N_PROBLEMS
    elif case is CPOCase.FEASIBLE_RECOVERY:  # a violated constraint whose halves hide b
        assert n_held >= n_hidden > 0  # (the rest: c above the cross-fitted boundary)
    else:
        assert n_held == 0


def test_hold_by_hand_and_its_argument_checks():
    eye = torch.eye(2, dtype=torch.float64)
    g, b = torch.tensor([1.0, 1.0], dtype=torch.float64), torch.tensor([1.0, 0.0], dtype=torch.float64)
    # c = 2 > sqrt(2 delta s) = 1: the recovery step is -b, hold keeps the policy
    x, case, _ = cpo_step(g, b, 2.0, lambda v: eye @ v, 0.5, cg_iters=2)
    assert case is CPOCase.INFEASIBLE_RECOVERY
    torch.testing.assert_close(x, -b)
    x, case, _ = cpo_step(g, b, 2.0, lambda v: eye @ v, 0.5, cg_iters=2, infeasible_step="hold")
    assert case is CPOCase.HOLD and int(case) == 6
    torch.testing.assert_close(x, torch.zeros(2, dtype=torch.float64))
    # halves b +- (0, 3): s~ = 1 - 9 < 0 with c = 2 > 0, the sample recovery step; hold keeps it
    up = torch.tensor([0.0, 3.0], dtype=torch.float64)
    halves = ((g, g), (b + up, b - up))
    x, case, _ = cpo_step(g, b, 2.0, lambda v: eye @ v, 0.5, cg_iters=2, halves=halves)
    assert case is CPOCase.INFEASIBLE_RECOVERY and x.abs().sum() > 0
    x, case, _ = cpo_step(g, b, 2.0, lambda v: eye @ v, 0.5, cg_iters=2, halves=halves, infeasible_step="hold")
    assert case is CPOCase.HOLD and not x.any()
    with pytest.raises(ValueError, match="^infeasible_step must be one of recovery, hold, got 'stay'"):
        cpo_step(g, b, 2.0, lambda v: eye @ v, 0.5, infeasible_step="stay")
    # with rho < 1 the partial recovery step comes first: nothing to hold
    x, case, _ = cpo_step(g, b, 2.0, lambda v: eye @ v, 0.5, cg_iters=2, infeasible_step="hold",
                          recovery_fraction=0.6)
    assert case is CPOCase.PARTIAL_RECOVERY
    torch.testing.assert_close(x, torch.tensor([-0.6, 0.8], dtype=torch.float64))
    # ... but its fallback without a reward direction (g = 0) is the recovery step, held too,
    # whether the halves hide the cost direction or not
    zero = torch.zeros(2, dtype=torch.float64)
    for options in ({}, {"halves": ((zero, zero), (b + up, b - up))}):
        x, case, _ = cpo_step(zero, b, 2.0, lambda v: eye @ v, 0.5, cg_iters=2, recovery_fraction=0.6, **options)
        assert case is CPOCase.INFEASIBLE_RECOVERY and x.abs().sum() > 0
        x, case, _ = cpo_step(zero, b, 2.0, lambda v: eye @ v, 0.5, cg_iters=2, recovery_fraction=0.6,
                              infeasible_step="hold", **options)
        assert case is CPOCase.HOLD and not x.any()


def test_trpo_step_is_sqrt_2delta_over_q_times_hinv_g_and_the_trust_region_optimum():
    rng = np.random.default_rng(8)
    for _ in range(N_PROBLEMS):
        h, g, _, delta = random_problem(rng)
        x, case, info = solve(h, g, None, 0.0, delta)
        assert case is CPOCase.TRPO
        hg = np.linalg.solve(h, g)
        np.testing.assert_allclose(x, math.sqrt(2 * delta / (g @ hg)) * hg, rtol=1e-9)
        assert rel_err(x, slsqp(g, h, delta)) <= REL_TOL
        assert info["predicted_kl"] == pytest.approx(delta)


def test_hand_computed_cases():
    eye = torch.eye(2, dtype=torch.float64)

    def step(g, b, c, delta=0.5):
        return cpo_step(torch.tensor(g, dtype=torch.float64),
                        None if b is None else torch.tensor(b, dtype=torch.float64),
                        c, lambda v: eye @ v, delta, cg_iters=2)

    # max x1 + x2  s.t. x1 <= 0.5, |x| <= 1  ->  (0.5, sqrt(0.75)), constraint active
    x, case, info = step([1.0, 1.0], [1.0, 0.0], -0.5)
    assert case is CPOCase.CONSTRAINT_CUTS_TRUST_REGION
    torch.testing.assert_close(x, torch.tensor([0.5, math.sqrt(0.75)], dtype=torch.float64))
    assert info["lam"] == pytest.approx(math.sqrt(4 / 3))
    assert info["nu"] == pytest.approx(1 - 0.5 * math.sqrt(4 / 3))
    # g parallel to b (A = 0): the boundary point (0.5, 0)
    x, case, _ = step([1.0, 0.0], [1.0, 0.0], -0.5)
    torch.testing.assert_close(x, torch.tensor([0.5, 0.0], dtype=torch.float64))
    # cost gradient opposite to g (r < 0, c < 0): the constraint cannot bind, TRPO step
    x, case, info = step([1.0, 0.0], [-1.0, 0.0], -0.5)
    assert case is CPOCase.CONSTRAINT_CUTS_TRUST_REGION and info["nu"] == 0.0
    torch.testing.assert_close(x, torch.tensor([1.0, 0.0], dtype=torch.float64))
    # infeasible: c = 2 > sqrt(2 delta s) = 1 -> x = -b
    x, case, _ = step([1.0, 1.0], [1.0, 0.0], 2.0)
    assert case is CPOCase.INFEASIBLE_RECOVERY
    torch.testing.assert_close(x, torch.tensor([-1.0, 0.0], dtype=torch.float64))
    # whole region feasible: c = -2 -> TRPO step g / |g|
    x, case, _ = step([1.0, 1.0], [1.0, 0.0], -2.0)
    assert case is CPOCase.ENTIRE_TRUST_REGION_FEASIBLE
    torch.testing.assert_close(x, torch.tensor([1.0, 1.0], dtype=torch.float64) / math.sqrt(2))


def _textbook_step_with_reward_gradient(h, g, b, c, delta):
    """The known bug: Achiam's loss-gradient formulas (nu = (lam c - r)+ / s) fed a reward g."""
    hg, hb = np.linalg.solve(h, g), np.linalg.solve(h, b)
    q, r, s = g @ hg, g @ hb, b @ hb
    a_, b_ = q - r * r / s, 2 * delta - c * c / s
    la, lb = ((0.0, r / c), (r / c, np.inf)) if c < 0 else ((r / c, np.inf), (0.0, r / c))
    lam_a = min(max(math.sqrt(a_ / b_), la[0]), la[1]) if la[0] <= la[1] else None
    lam_b = min(max(math.sqrt(q / (2 * delta)), lb[0]), lb[1]) if lb[0] <= lb[1] else None
    fa = -0.5 * (a_ / lam_a + b_ * lam_a) - r * c / s if lam_a else -np.inf
    fb = -0.5 * (q / lam_b + 2 * delta * lam_b) if lam_b else -np.inf
    lam = lam_a if fa >= fb else lam_b
    nu = max(0.0, lam * c - r) / s
    return (hg - nu * hb) / lam


def test_the_brute_force_comparison_catches_the_reward_sign_bug():
    rng = np.random.default_rng(11)
    wrong = 0
    for _ in range(60):
        h, g, b, delta = random_problem(rng)
        c = c_for_case(CPOCase.CONSTRAINT_CUTS_TRUST_REGION, h, b, delta, rng)
        ref = slsqp(g, h, delta, linear=(b, c))
        x_bug = _textbook_step_with_reward_gradient(h, g, b, c, delta)
        wrong += rel_err(x_bug, ref) > REL_TOL
        assert rel_err(solve(h, g, b, c, delta)[0], ref) <= REL_TOL
    assert wrong >= 20  # the buggy dual is wrong on a large share of the instances


def test_damping_is_added_to_the_product_once():
    rng = np.random.default_rng(5)
    h, g, b, delta = random_problem(rng)
    ht = torch.tensor(h)
    n = len(g)
    args = (torch.tensor(g), torch.tensor(b), -0.01)
    x_damped, _, _ = cpo_step(*args, lambda v: ht @ v, delta, cg_iters=2 * n, damping=0.3)
    hd = ht + 0.3 * torch.eye(n, dtype=torch.float64)
    x_ref, _, _ = cpo_step(*args, lambda v: hd @ v, delta, cg_iters=2 * n)
    torch.testing.assert_close(x_damped, x_ref)


def test_degenerate_inputs_give_finite_steps():
    eye = torch.eye(3, dtype=torch.float64)
    zero = torch.zeros(3, dtype=torch.float64)
    b = torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64)
    fvp = lambda v: eye @ v  # noqa: E731
    x, case, info = cpo_step(zero, None, 0.0, fvp, 0.01)
    assert case is CPOCase.TRPO and torch.equal(x, zero) and info["degenerate"] == 1.0
    x, case, _ = cpo_step(zero, b, -0.05, fvp, 0.01)  # g = 0, feasible: stay
    assert torch.equal(x, zero)
    x, case, _ = cpo_step(zero, b, 0.05, fvp, 0.01)  # g = 0, recoverable: onto the boundary
    assert case is CPOCase.FEASIBLE_RECOVERY
    torch.testing.assert_close(x, -0.05 * b)
    x, case, _ = cpo_step(b, zero, 0.5, fvp, 0.01)  # b = 0 and infeasible: nothing to do
    assert case is CPOCase.INFEASIBLE_RECOVERY and torch.equal(x, zero)
    x, case, _ = cpo_step(b, zero, -0.5, fvp, 0.01)  # b = 0 and feasible: TRPO
    torch.testing.assert_close(x, math.sqrt(0.02) * b)
    with pytest.raises(ValueError):
        cpo_step(b, b, 0.0, fvp, 0.0)


# ---------------------------------------------------------------- line search


class _Quadratic:
    """A fake policy: flat params, surrogate g.x, cost surrogate b.x, KL 0.5 |x|^2."""

    def __init__(self, params: torch.Tensor, g, b):
        self.params = params
        self.g = torch.tensor(g, dtype=params.dtype)
        self.b = torch.tensor(b, dtype=params.dtype)
        self.calls = 0

    def set(self, flat: torch.Tensor) -> None:
        with torch.no_grad():
            self.params.copy_(flat)

    def evaluate(self):
        self.calls += 1
        x = self.params
        return float(self.g @ x), float(self.b @ x), float(0.5 * x @ x)


def test_line_search_accepts_the_first_step_satisfying_every_rule():
    step = torch.tensor([0.2, 0.1], dtype=torch.float64)  # KL 0.025, cost +0.1 at full step
    # KL 0.025 * 0.64^j <= 0.01 first at j = 3; cost 0.1 * 0.8^j <= 0.05 first at j = 4
    for c, j in ((-1.0, 3), (-0.05, 4)):
        p = torch.zeros(2, dtype=torch.float64)
        f = _Quadratic(p, [1.0, 0.0], [0.0, 1.0])
        old = p.clone()
        res = line_search(f.set, f.evaluate, old, step, max_kl=0.01, surrogate_old=0.0,
                          cost_surrogate_old=0.0, c=c)
        assert res.accepted and res.backtracks == j + 1 and f.calls == j + 1
        assert res.step_fraction == pytest.approx(0.8**j)
        torch.testing.assert_close(p, old + 0.8**j * step)
        assert res.kl <= 0.01


def test_line_search_cost_rule_is_c_plus_change_at_most_max_c_0():
    step = torch.tensor([0.0, 0.1], dtype=torch.float64)  # raises the cost surrogate by 0.1
    for c, accept in ((-0.2, True), (-0.05, False), (0.3, False)):
        p = torch.zeros(2, dtype=torch.float64)
        f = _Quadratic(p, [0.0, 1.0], [0.0, 1.0])
        res = line_search(f.set, f.evaluate, p.clone(), step, max_kl=1.0, surrogate_old=-1.0,
                          cost_surrogate_old=0.0, c=c, max_backtracks=1)
        assert res.accepted is accept, c
    # infeasible policy: any cost decrease is fine, no reward improvement demanded
    p = torch.zeros(2, dtype=torch.float64)
    f = _Quadratic(p, [1.0, 0.0], [0.0, 1.0])
    res = line_search(f.set, f.evaluate, p.clone(), -step, max_kl=1.0, surrogate_old=0.0,
                      require_improvement=False, cost_surrogate_old=0.0, c=0.3)
    assert res.accepted and res.step_fraction == 1.0


def test_line_search_restores_the_old_parameters_bit_for_bit_on_failure():
    torch.manual_seed(3)
    net = torch.nn.Sequential(torch.nn.Linear(5, 7), torch.nn.Tanh(), torch.nn.Linear(7, 2))
    params = list(net.parameters())
    with torch.no_grad():  # awkward values: -0.0, denormals, values that x + 0.0 * s changes
        params[0][0, 0] = -0.0
        params[0][0, 1] = 1e-40
        params[1][0] = 0.1 + 2e-9
    before = [p.detach().clone() for p in params]
    storages = [p.data_ptr() for p in params]
    old = torch.cat([p.detach().reshape(-1) for p in params])
    step = torch.randn_like(old).abs()  # positive: -0.0 + 0.0 * step would give +0.0

    def set_flat(flat):
        offset = 0
        with torch.no_grad():
            for p in params:
                p.copy_(flat[offset : offset + p.numel()].view_as(p))
                offset += p.numel()

    calls = []

    def evaluate():  # every step is too far
        calls.append(1)
        return 1.0, 0.0, 1.0

    res = line_search(set_flat, evaluate, old, step, max_kl=0.01, surrogate_old=0.0,
                      max_backtracks=5)
    assert not res.accepted and len(calls) == 5 and res.step_fraction == 0.0
    for p, q, ptr in zip(params, before, storages):
        assert torch.equal(p.detach().view(torch.int32), q.view(torch.int32))
        assert p.data_ptr() == ptr
    # a step that never improves the surrogate is rejected as well, NaNs too
    for values in ((-1.0, 0.0, 0.0), (math.nan, 0.0, 0.0), (1.0, 0.0, math.nan)):
        res = line_search(set_flat, lambda v=values: v, old, step, max_kl=0.01,
                          surrogate_old=0.0, max_backtracks=3)
        assert not res.accepted
    for p, q in zip(params, before):
        assert torch.equal(p.detach().view(torch.int32), q.view(torch.int32))
    with pytest.raises(ValueError):
        line_search(set_flat, evaluate, old, step, max_kl=0.01, surrogate_old=0.0, c=0.1)


# ---------------------------------------------------------------- cross-fitted dual


def test_cross_fitted_dual_by_hand():
    e = torch.eye(3, dtype=torch.float64)
    g1, g2 = torch.tensor([1.0, 2.0, 0.0], dtype=torch.float64), torch.tensor([3.0, 0.0, 1.0], dtype=torch.float64)
    b1, b2 = torch.tensor([0.0, 1.0, 1.0], dtype=torch.float64), torch.tensor([2.0, 0.0, -1.0], dtype=torch.float64)
    r, s = cross_fitted_dual(g1, g2, b2, e @ b1, e @ b2)  # H = I
    assert r == pytest.approx(0.5 * ((2 + 0 + 0) + (0 + 0 + 1)))  # (g1.b2 + g2.b1) / 2
    assert s == pytest.approx(0 + 0 - 1)  # b2.b1: negative, a noise-only cost gradient


def test_cross_fitted_dual_removes_the_same_sample_term_of_s_and_r():
    """Monte Carlo over independent noisy halves: the one-batch s and r carry the noise
    terms tr(H^-1 Cov), the cross-fitted ones are unbiased for the true s and r."""
    rng = np.random.default_rng(3)
    h, g, b, _ = random_problem(rng)
    n = len(g)
    hinv = np.linalg.inv(h)
    s_true, r_true = b @ hinv @ b, g @ hinv @ b
    sigma = 2.0  # noise of each half, large against |b|
    s_hat, s_cf, r_hat, r_cf = [], [], [], []
    for _ in range(4000):
        g1, g2 = g + sigma * rng.normal(size=n), g + sigma * rng.normal(size=n)
        # b's noise correlates with g's (the same samples), as on real batches
        b1 = b + 0.5 * (g1 - g) + sigma * rng.normal(size=n)
        b2 = b + 0.5 * (g2 - g) + sigma * rng.normal(size=n)
        gm, bm = 0.5 * (g1 + g2), 0.5 * (b1 + b2)
        s_hat.append(bm @ hinv @ bm)
        r_hat.append(gm @ hinv @ bm)
        r, s = cross_fitted_dual(*(torch.tensor(v) for v in (g1, g2, b2, hinv @ b1, hinv @ b2)))
        r_cf.append(r)
        s_cf.append(s)
    noise_s = 0.5 * (0.25 * sigma**2 + sigma**2) * np.trace(hinv)  # tr(H^-1 Cov(b_mean))
    assert np.mean(s_hat) == pytest.approx(s_true + noise_s, rel=0.05)
    assert np.mean(s_cf) == pytest.approx(s_true, abs=0.05 * noise_s)
    assert abs(np.mean(r_hat) - r_true) > 0.3 * 0.5 * 0.5 * sigma**2 * np.trace(hinv)
    assert np.mean(r_cf) == pytest.approx(r_true, abs=0.05 * noise_s)


def _solve_halves(h, g_halves, b_halves, c, delta, **options):
    ht = torch.tensor(h)
    g = torch.tensor(0.5 * (g_halves[0] + g_halves[1]))
    b = torch.tensor(0.5 * (b_halves[0] + b_halves[1]))
    halves = tuple(tuple(torch.tensor(v) for v in pair) for pair in (g_halves, b_halves))
    x, case, info = cpo_step(g, b, c, lambda v: ht @ v, delta, cg_iters=2 * len(g),
                             residual_tol=1e-30, halves=halves, **options)
    return x.numpy(), case, info


def test_identical_halves_give_the_plain_step_in_every_case():
    rng = np.random.default_rng(11)
    for case in CPOCase:
        if case is CPOCase.TRPO:
            continue
        partial = case is CPOCase.PARTIAL_RECOVERY
        options = ({"recovery_fraction": 0.7} if partial else
                   {"infeasible_step": "hold"} if case is CPOCase.HOLD else {})
        for _ in range(20):
            h, g, b, delta = random_problem(rng)
            infeasible = partial or case is CPOCase.HOLD
            c = c_for_case(CPOCase.INFEASIBLE_RECOVERY if infeasible else case, h, b, delta, rng)
            x, got, info = _solve_halves(h, (g, g), (b, b), c, delta, **options)
            x_ref, case_ref, _ = solve_with(h, g, b, c, delta, **options)
            assert got is case_ref is case
            np.testing.assert_allclose(x, x_ref, rtol=1e-9, atol=1e-12)
            assert info["s_dual"] == pytest.approx(info["s"]) and info["r_dual"] == pytest.approx(info["r"])


def test_cross_fitted_step_stays_in_the_trust_region_and_solves_the_debiased_dual():
    """The step solves the dual of (q, r~, s~): its coefficients on H^-1 g, H^-1 b are those
    of the plain dual of any problem with these scalars, shrunk into the sample trust region."""
    from connav_rl.objectives.trust_region import cpo_dual

    rng = np.random.default_rng(12)
    cases = set()
    for _ in range(200):
        h, g, b, delta = random_problem(rng)
        n = len(g)
        gh = (g + 0.3 * rng.normal(size=n), g + 0.3 * rng.normal(size=n))
        bh = (b + 1.5 * rng.normal(size=n), b + 1.5 * rng.normal(size=n))
        c = float(rng.normal()) * math.sqrt(2 * delta * float(b @ np.linalg.solve(h, b)))
        x, case, info = _solve_halves(h, gh, bh, c, delta)
        cases.add(case)
        assert 0.5 * x @ h @ x <= delta * (1 + 1e-9)
        gm, bm = 0.5 * (gh[0] + gh[1]), 0.5 * (bh[0] + bh[1])
        hg, hb = np.linalg.solve(h, gm), np.linalg.solve(h, bm)
        if case is CPOCase.INFEASIBLE_RECOVERY:  # along -H^-1 b, on the trust-region boundary
            np.testing.assert_allclose(x, -math.sqrt(2 * delta / (bm @ hb)) * hb, rtol=1e-8)
            assert c > 0
            continue
        a, e, case_dual, *_ = cpo_dual(info["q"], info["r_dual"], info["s_dual"], c, delta)
        assert case_dual is case
        kl = 0.5 * (a * a * info["q"] + 2 * a * e * info["r"] + e * e * info["s"])
        shrink = min(1.0, math.sqrt(delta / kl)) if kl > 0 else 1.0
        np.testing.assert_allclose(x, shrink * (a * hg + e * hb), rtol=1e-7, atol=1e-10)
    assert {CPOCase.INFEASIBLE_RECOVERY, CPOCase.FEASIBLE_RECOVERY,
            CPOCase.CONSTRAINT_CUTS_TRUST_REGION} <= cases


def test_violated_constraint_without_a_cross_fitted_cost_direction_recovers_along_b():
    h = np.eye(3)
    g = np.array([1.0, 0.0, 0.0])
    bh = (np.array([0.0, 1.0, 0.0]), np.array([0.0, -1.0, 0.5]))  # b1.b2 < 0: s~ < 0
    x, case, info = _solve_halves(h, (g, g), bh, 0.05, 0.01)
    assert case is CPOCase.INFEASIBLE_RECOVERY and info["s_dual"] < 0
    bm = 0.5 * (bh[0] + bh[1])
    np.testing.assert_allclose(x, -math.sqrt(2 * 0.01 / (bm @ bm)) * bm, rtol=1e-9)
    x, case, _ = _solve_halves(h, (g, g), bh, -0.05, 0.01)  # feasible: the TRPO step
    assert case is CPOCase.ENTIRE_TRUST_REGION_FEASIBLE
    np.testing.assert_allclose(x, math.sqrt(2 * 0.01) * g, rtol=1e-9)


def test_without_a_cross_fitted_cost_direction_the_partial_recovery_uses_the_sample_scalars():
    # s~ < 0: the partial step is the optimum of max g.x s.t. b.x <= -rho sqrt(2 delta s), sample b
    rng = np.random.default_rng(13)
    n_checked = 0
    for _ in range(N_PROBLEMS):
        h, g, b, delta = random_problem(rng)
        noise = 3.0 * rng.normal(size=len(b))
        bh = (b + noise, b - noise)  # the same mean b, halves that mostly disagree
        c = 5.0 * math.sqrt(2 * delta * float(b @ np.linalg.solve(h, b)))
        x, case, info = _solve_halves(h, (g, g), bh, c, delta, recovery_fraction=0.5)
        if not info["s_dual"] < 0:
            continue
        n_checked += 1
        assert case is CPOCase.PARTIAL_RECOVERY and info["degenerate"] == 1.0
        target = 0.5 * math.sqrt(2 * delta * float(b @ np.linalg.solve(h, b)))
        assert rel_err(x, slsqp(g, h, delta, linear=(b, target))) <= REL_TOL
    assert n_checked >= 0.3 * N_PROBLEMS


def test_partial_recovery_with_noisy_halves_lowers_the_sample_cost_model_or_is_not_taken():
    # the line search of an infeasible policy demands a lower cost surrogate: every partial
    # step must predict one in the sample model, and a sample-feasible problem is case 1
    from connav_rl.objectives.trust_region import cpo_dual

    rng = np.random.default_rng(14)
    cases = set()
    n_rescued = 0  # cross-fitted partial steps that would have raised the sample cost model
    for _ in range(3 * N_PROBLEMS):
        h, g, b, delta = random_problem(rng)
        gh = (g + 3.0 * rng.normal(size=len(g)), g + 3.0 * rng.normal(size=len(g)))
        bh = (b + 3.0 * rng.normal(size=len(b)), b + 3.0 * rng.normal(size=len(b)))
        boundary = math.sqrt(2 * delta * float(b @ np.linalg.solve(h, b)))
        c = float(rng.uniform(0.05, 4.0)) * boundary
        x, case, info = _solve_halves(h, gh, bh, c, delta, recovery_fraction=0.7)
        cases.add(case)
        if info["s_dual"] > 0:
            a, e, cross_case, *_ = cpo_dual(info["q"], info["r_dual"], info["s_dual"], c, delta, 0.7)
            n_rescued += cross_case is CPOCase.PARTIAL_RECOVERY and not a * info["r"] + e * info["s"] < 0
        assert 0.5 * x @ h @ x <= delta * (1 + 1e-9)
        if case is CPOCase.PARTIAL_RECOVERY:
            assert info["predicted_cost_change"] < 0
            bm = 0.5 * (bh[0] + bh[1])
            assert bm @ x == pytest.approx(info["predicted_cost_change"], rel=1e-6, abs=1e-12)
        if info["degenerate"] and info["s_dual"] <= 0:  # the sample scalars' problem, case by case
            assert case is cpo_dual(info["q"], info["r"], info["s"], c, delta, 0.7)[2]
    assert {CPOCase.PARTIAL_RECOVERY, CPOCase.FEASIBLE_RECOVERY} <= cases
    assert n_rescued >= 1


def test_cpo_dual_checks_the_recovery_fraction():
    from connav_rl.objectives.trust_region import cpo_dual

    for bad in (0.0, 1.5, True, "0.5"):
        with pytest.raises(ValueError, match="recovery_fraction must be in"):
            cpo_dual(1.0, 0.1, 1.0, 5.0, 0.01, bad)
    assert cpo_dual(1.0, 0.1, 1.0, 5.0, 0.01, np.float32(0.5))[2] is CPOCase.PARTIAL_RECOVERY
