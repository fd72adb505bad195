"""Fisher-vector products of the mean KL for Gaussian policies, without double backward.

At the old parameters the Hessian of the mean ``KL(pi_old || pi_theta)`` is the Fisher
information matrix (Schulman et al. 2015, appendix C), and for a Normal policy whose
distribution parameters per sample i are ``(mu_i, sigma_i)`` it is exactly

    F = (1 / S) sum_i J_i^T M_i J_i,      M_i = diag(1 / sigma_i^2 (mean),  2 / sigma_i^2 (scale)),

with ``J_i`` the Jacobian of ``(mu_i, sigma_i)`` w.r.t. theta and S the number of samples.
The chain rule's other term carries ``dKL / d(mu, sigma)``, which is zero at theta_old, and
the mean-scale cross term ``d^2 KL / dmu dsigma = 2 (mu - mu_old) / sigma^3`` is zero there
too (Martens 2020, "New insights and perspectives on the natural gradient method",
sections 9.2 and C). For a state-independent log std (``sigma = exp(log_std)``) the scale
block is ``2 I``: ``F v = mean_i J_i^T diag(1 / sigma^2) J_i v_mu + 2 v_logstd``. So
``F v`` needs one Jacobian-vector product ``J v`` (forward mode) and one vector-Jacobian
product ``J^T u`` (one backward), instead of the double backward of
`connav_rl.objectives.trust_region.fisher_vector_product` (which stays the general
fallback for any distribution).

Two implementations of the same exact product:

* `AnalyticGaussianFisher`: ``J v`` by `torch.func.jvp` over `torch.func.functional_call`,
  ``J^T u`` by `torch.autograd.grad` on the retained graph of one forward pass. Any
  network, any Normal (state-dependent scales too).
* `LayerwiseGaussianFisher`: for a mean network whose parameters all sit in `nn.Linear` and
  `nn.Conv1d` layers plus a state-independent scale (the paper's policy,
  `connav_rl.models.make_actor`). One forward pass records each layer's input ``x_l`` and
  A backward passes the Jacobian ``delta_l = dmu / dz_l`` of the A action components
  w.r.t. the layer's output ``z_l``. Then ``J_l v_l = delta_l . (V_l x_l + v_b)`` and
  ``J_l^T u = (sum_a u_a delta_l,a) x_l^T``: two matrix products per linear layer and no
  propagation through the network (the ``delta`` already hold it). For a convolution the
  per-sample Jacobian ``sum_p delta_l[:, p] x_l[p]^T`` (``A x C_out x C_in k`` numbers) is
  formed once, which turns its products into small matrix-vector products. It takes a
  ``[K, P]`` block of vectors at once (``batched = True``), so `cpo_step` runs its two CG
  solves in lockstep with one product per iteration. The factors are built once per
  update; a one-time check compares its ``J^T u`` with autograd's (weight tying, layers
  whose output is modified in place, samples that mix: anything the factor form would miss
  makes the check fail, and the caller falls back). Its `LayerwiseGaussianFisher.solve`
  runs the CG solves themselves with the large linear layers' part in sample space: every
  CG vector is ``alpha b + J^T y`` there, so with the Gram matrix ``J_L J_L^T`` (formed once
  from the same factors) an iteration costs one ``[S A, S A]`` product instead of two
  passes over those layers; `cpo_step` uses it.

Both return ``H v`` undamped: the damping is added once, by `cpo_step` (or `solve`).
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from tensordict import TensorDictBase
from torch import distributions as D
from torch import nn
from torch.func import functional_call, jvp

from connav_rl.objectives.trust_region import conjugate_gradient, flat_grad

DistFn = Callable[[TensorDictBase], D.Distribution]
"""``td -> pi_theta(. | td)``, run with the policy's current parameters."""


class UnsupportedPolicy(ValueError):
    """The policy does not have the structure an analytic Fisher product needs."""


def normal_of(dist: D.Distribution) -> D.Normal | None:
    """The `torch.distributions.Normal` a distribution is (possibly inside `Independent`), else None.

    TorchRL's ``IndependentNormal`` is an ``Independent(Normal)``; a transformed
    distribution (``TanhNormal``) is not a Normal and gives None.
    """
    while isinstance(dist, D.Independent):
        dist = dist.base_dist
    return dist if type(dist) is D.Normal else None


def _flat_normal(dist: D.Distribution, n_samples: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``(loc, scale)`` of a Normal policy as ``[S, A]`` (A = every dim after the samples)."""
    normal = normal_of(dist)
    if normal is None:
        raise UnsupportedPolicy(f"{type(dist).__name__} is not a Normal distribution")
    loc, scale = torch.broadcast_tensors(normal.loc, normal.scale)
    if loc.numel() % n_samples:
        raise UnsupportedPolicy(f"loc of shape {tuple(loc.shape)} is not split into "
                                f"{n_samples} samples")
    return loc.reshape(n_samples, -1), scale.reshape(n_samples, -1)


class _Offsets:
    """Where each parameter lives in the flat vector ``[P]`` (the order of ``params``)."""

    def __init__(self, params: Sequence[torch.Tensor]) -> None:
        self.slices: dict[int, slice] = {}
        offset = 0
        for p in params:
            self.slices[id(p)] = slice(offset, offset + p.numel())
            offset += p.numel()
        self.size = offset

    def get(self, p: torch.Tensor | None) -> slice | None:
        return None if p is None else self.slices.get(id(p))


class AnalyticGaussianFisher:
    """Exact ``F v`` for a Normal policy: ``J v`` by forward mode, ``J^T (M J v)`` by one backward.

    Args:
        module: the module that holds the parameters (the actor).
        dist_fn: ``td -> distribution`` with the module's parameters.
        params: the parameters, in the flat order of ``v``.
        tds: the sample chunks the Fisher is averaged over (e.g. every k-th timestep).
        sample_counts: the number of samples in each chunk (the KL is summed over the
            remaining, event, dims).

    Raises:
        UnsupportedPolicy: the distribution is not a Normal.
    """

    batched = False

    def __init__(self, module: nn.Module, dist_fn: DistFn, params: Sequence[torch.Tensor],
                 tds: Sequence[TensorDictBase], sample_counts: Sequence[int]) -> None:
        self.params = list(params)
        self.offsets = _Offsets(self.params)
        self._call = _DistParams(module, dist_fn)
        names = {id(p): name for name, p in self._call.named_parameters()}
        missing = [i for i, p in enumerate(self.params) if id(p) not in names]
        if missing:
            raise UnsupportedPolicy(f"parameters {missing} do not belong to the module")
        self.names = [names[id(p)] for p in self.params]
        self.n_samples = int(sum(sample_counts))
        self.chunks = []
        for td, count in zip(tds, sample_counts, strict=True):
            with torch.enable_grad():
                loc, scale = _flat_normal(dist_fn(td), count)
            var = scale.detach().pow(2)
            # M = diag(1 / sigma^2, 2 / sigma^2), with the 1 / S of the mean folded in
            self.chunks.append((td, count, loc, scale, 1.0 / (var * self.n_samples),
                                2.0 / (var * self.n_samples)))

    def __call__(self, v: torch.Tensor) -> torch.Tensor:
        """``F v`` for ``v`` ``[P]`` (or each row of ``[K, P]``)."""
        if v.ndim == 2:
            return torch.stack([self(row) for row in v])
        v = v.detach()
        primals = {name: p.detach() for name, p in zip(self.names, self.params, strict=True)}
        tangents = {name: v[self.offsets.slices[id(p)]].view_as(p)
                    for name, p in zip(self.names, self.params, strict=True)}
        out = torch.zeros_like(v)
        for td, count, loc, scale, w_loc, w_scale in self.chunks:
            with warnings.catch_warnings():
                # torch's first forward-mode call scripts its decompositions with the
                # deprecated torch.jit.script: an internal warning, nothing to act on here
                warnings.filterwarnings("ignore", message=r".*torch\.jit\.script.*",
                                        category=DeprecationWarning)
                _, (loc_t, scale_t) = jvp(
                    lambda prm, td=td: functional_call(self._call, prm, (td,)),
                    (primals,), (tangents,))
            cotangents = (w_loc * loc_t.reshape(count, -1), w_scale * scale_t.reshape(count, -1))
            grads = torch.autograd.grad((loc, scale), self.params, cotangents,
                                        retain_graph=True, allow_unused=True)
            for p, gr in zip(self.params, grads, strict=True):
                if gr is not None:
                    out[self.offsets.slices[id(p)]] += gr.reshape(-1)
        return out


class _DistParams(nn.Module):
    """``td -> (loc, scale)`` of ``dist_fn`` as a module that owns ``module`` (for functional_call)."""

    def __init__(self, module: nn.Module, dist_fn: DistFn) -> None:
        super().__init__()
        self.module = module
        self._dist_fn = dist_fn

    def forward(self, td: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        normal = normal_of(self._dist_fn(td.copy()))  # a shallow copy: td keeps its entries
        loc, scale = torch.broadcast_tensors(normal.loc, normal.scale)
        return loc, scale


# ---------------------------------------------------------------------- layerwise form


@dataclass
class _Linear:
    """Factors of one call of an `nn.Linear`: inputs ``x`` ``[R, in]``, ``delta`` ``[R, A, out]``."""

    weight: slice | None
    bias: slice | None
    x: torch.Tensor
    delta: torch.Tensor
    rows_per_sample: int


@dataclass
class _Materialised:
    """Per-sample Jacobian of one parameter, ``[S * A, numel]`` (rows: sample-major)."""

    where: slice
    jac: torch.Tensor


_SUPPORTED = (nn.Linear, nn.Conv1d)


def _conv_supported(conv: nn.Conv1d) -> bool:
    return (conv.groups == 1 and conv.padding_mode == "zeros"
            and not isinstance(conv.padding, str))


class LayerwiseGaussianFisher:
    """Exact ``F v`` for a Normal policy with a state-independent scale, from per-layer factors.

    See the module docstring. ``batched``: takes ``[K, P]`` (K vectors) as well as ``[P]``.

    Args:
        module: the actor; every parameter in ``params`` must be the weight or bias of an
            `nn.Linear` or `nn.Conv1d` (groups 1, numeric zero padding) inside it, or a
            parameter of the scale alone (e.g. `AddStateIndependentNormalScale`).
        dist_fn: ``td -> distribution`` (a Normal, possibly inside ``Independent``).
        params: the parameters, in the flat order of ``v``.
        tds: the sample chunks the Fisher is averaged over.
        sample_counts: samples in each chunk.
        verify: compare the factored ``J^T u`` with autograd's on a random ``u`` (first
            chunk); do it once per policy structure.
        rtol: tolerance of that check.

    Raises:
        UnsupportedPolicy: any structural condition fails (then use
            `AnalyticGaussianFisher` or the double-backward product).
    """

    batched = True

    def __init__(self, module: nn.Module, dist_fn: DistFn, params: Sequence[torch.Tensor],
                 tds: Sequence[TensorDictBase], sample_counts: Sequence[int], *,
                 verify: bool = True, rtol: float = 1e-3) -> None:
        self.params = list(params)
        self.offsets = _Offsets(self.params)
        self.n_samples = int(sum(sample_counts))
        layers = [m for m in module.modules() if isinstance(m, _SUPPORTED)
                  and any(self.offsets.get(p) is not None for p in (m.weight, m.bias))]
        for m in layers:
            if isinstance(m, nn.Conv1d) and not _conv_supported(m):
                raise UnsupportedPolicy(f"unsupported convolution {m}")
        layer_ids = {id(p) for m in layers for p in (m.weight, m.bias) if p is not None}
        self.layer_params = [p for p in self.params if id(p) in layer_ids]
        self.scale_params = [p for p in self.params if id(p) not in layer_ids]
        if any(p.numel() > 4096 for p in self.scale_params):
            raise UnsupportedPolicy("parameters outside Linear/Conv1d layers must be a "
                                    "small scale parameter")
        per_chunk = [self._chunk_factors(layers, dist_fn, td, count, verify and i == 0, rtol)
                     for i, (td, count) in enumerate(zip(tds, sample_counts, strict=True))]
        self._merge(per_chunk)

    # -------------------------------------------------------------- construction

    def _chunk_factors(self, layers, dist_fn, td, count, verify, rtol):
        calls: list[tuple[nn.Module, torch.Tensor, torch.Tensor]] = []

        def hook(mod, args, output):
            calls.append((mod, args[0] if args else None, output))

        handles = [m.register_forward_hook(hook) for m in layers]
        try:
            with torch.enable_grad():
                loc, scale = _flat_normal(dist_fn(td), count)
        finally:
            for h in handles:
                h.remove()
        n_act = loc.shape[1]
        outs = [z for _, _, z in calls]
        if any(x is None for _, x, _ in calls):
            raise UnsupportedPolicy("a layer was called with its input as a keyword")
        if any(not z.requires_grad for z in outs) or not loc.requires_grad:
            raise UnsupportedPolicy("a layer output or the mean is not differentiable")
        # The scale must not depend on the layers, the mean not on the scale parameters.
        if self.layer_params and scale.requires_grad and any(
                gr is not None for gr in torch.autograd.grad(
                    scale.sum(), self.layer_params, retain_graph=True, allow_unused=True)):
            raise UnsupportedPolicy("the scale depends on the state (state-dependent std)")
        if self.scale_params and any(gr is not None for gr in torch.autograd.grad(
                loc.sum(), self.scale_params, retain_graph=True, allow_unused=True)):
            raise UnsupportedPolicy("the mean depends on a parameter outside Linear/Conv1d")
        # delta_l[a] = d loc[:, a] / d z_l (rows of z_l belong to one sample each, checked below)
        deltas = [torch.autograd.grad(loc[:, a].sum(), outs, retain_graph=True,
                                      allow_unused=True) for a in range(n_act)] if outs else []
        factors = []
        for j, (mod, x, z) in enumerate(calls):
            per_act = [deltas[a][j] for a in range(n_act)]
            if all(d is None for d in per_act):  # this call does not reach the mean
                factors.append(None)
                continue
            per_act = [torch.zeros_like(z) if d is None else d for d in per_act]
            # [*lead, A, out] for a linear layer, [R, A, C_out, L_out] for a convolution
            delta = torch.stack(per_act, dim=-2 if isinstance(mod, nn.Linear) else 1)
            factors.append(self._layer_factor(mod, x.detach(), delta, count))
        scale_block = self._scale_block(scale)
        var = scale.detach().pow(2)
        chunk = {"modules": [mod for mod, _, _ in calls], "factors": factors,
                 "w": 1.0 / var, "scale_block": scale_block, "count": count}
        if verify:
            self._verify(chunk, loc, rtol)
        return chunk

    def _layer_factor(self, mod, x, delta, count):
        w_slice, b_slice = self.offsets.get(mod.weight), self.offsets.get(mod.bias)
        if isinstance(mod, nn.Linear):
            rows = x.reshape(-1, x.shape[-1])
            if rows.shape[0] % count:
                raise UnsupportedPolicy(f"{mod}: {rows.shape[0]} rows for {count} samples")
            d = delta.reshape(rows.shape[0], delta.shape[-2], delta.shape[-1])  # [R, A, out]
            return _Linear(w_slice, b_slice, rows.contiguous(), d.contiguous(),
                           rows.shape[0] // count)
        # Conv1d: per-sample Jacobians [S, A, C_out * C_in * k] and [S, A, C_out]
        if x.ndim != 3 or x.shape[0] % count:
            raise UnsupportedPolicy(f"{mod}: input of shape {tuple(x.shape)}")
        n_rows, (k,), (stride,), (dil,) = x.shape[0], mod.kernel_size, mod.stride, mod.dilation
        pad = mod.padding[0]
        xp = F.pad(x, (pad, pad)) if pad else x
        win = xp.unfold(2, dil * (k - 1) + 1, stride)[..., ::dil]  # [R, C_in, L_out, k]
        win = win.permute(0, 2, 1, 3).reshape(n_rows, win.shape[2], -1)  # [R, L_out, C_in k]
        n_act = delta.shape[1]
        d = delta.reshape(n_rows, n_act * delta.shape[2], delta.shape[3])  # [R, A C_out, L_out]
        per = self.rows_to_samples(torch.bmm(d, win), count)  # [S, A C_out, C_in k]
        out = []
        if w_slice is not None:
            out.append(_Materialised(w_slice, per.reshape(count * n_act, -1)))
        if b_slice is not None:
            bias = self.rows_to_samples(d.sum(-1), count)  # [S, A C_out]
            out.append(_Materialised(b_slice, bias.reshape(count * n_act, -1)))
        return out

    @staticmethod
    def rows_to_samples(t: torch.Tensor, count: int) -> torch.Tensor:
        """Sum consecutive rows that belong to one sample: ``[R, ...] -> [count, ...]``."""
        if t.shape[0] == count:
            return t
        return t.reshape(count, t.shape[0] // count, *t.shape[1:]).sum(1)

    def _scale_block(self, scale: torch.Tensor) -> torch.Tensor | None:
        """``d^2 / dp^2`` of the scale part of the KL summed over the chunk (explicit; p is small)."""
        if not self.scale_params:
            return None
        n = sum(p.numel() for p in self.scale_params)
        if not scale.requires_grad:
            return torch.zeros(n, n, dtype=scale.dtype)
        old = scale.detach()
        kl = (scale.log() - old.log() + old.pow(2) / (2.0 * scale.pow(2)) - 0.5).sum()
        flat = flat_grad(kl, self.scale_params, create_graph=True)
        rows = [flat_grad(flat[i], self.scale_params, retain_graph=True) if flat[i].requires_grad
                else torch.zeros(n, dtype=flat.dtype) for i in range(n)]
        return torch.stack(rows).detach()

    def _verify(self, chunk, loc, rtol):
        """The factored ``J^T u`` equals autograd's for a random ``u`` (structure check)."""
        gen = torch.Generator().manual_seed(0)
        u = torch.randn(loc.shape, generator=gen, dtype=loc.dtype)
        ref = flat_grad((loc * u).sum(), self.layer_params, retain_graph=True)
        mine = self._jt(u.unsqueeze(0), chunk["factors"])[0]
        mine = torch.cat([mine[self.offsets.slices[id(p)]] for p in self.layer_params])
        err = float((mine - ref).norm()) / max(float(ref.norm()), 1e-30)
        if not err <= rtol:
            raise UnsupportedPolicy(f"the layer factors do not reproduce J^T u (relative "
                                    f"error {err:.2e}): weights used outside their layer, "
                                    "in-place ops on layer outputs, or samples that mix")

    def _merge(self, chunks) -> None:
        """Concatenate the chunks' factors along the samples (one GEMM per product)."""
        first = chunks[0]
        if any(c["modules"] != first["modules"] for c in chunks):
            raise UnsupportedPolicy("the layers run differently on different chunks")
        self.linear: list[_Linear] = []
        self.materialised: list[_Materialised] = []
        for j, fac in enumerate(first["factors"]):
            if fac is None:
                continue
            if isinstance(fac, _Linear):
                self.linear.append(_Linear(
                    fac.weight, fac.bias, torch.cat([c["factors"][j].x for c in chunks]),
                    torch.cat([c["factors"][j].delta for c in chunks]), fac.rows_per_sample))
            else:
                for i, mat in enumerate(fac):
                    self.materialised.append(_Materialised(
                        mat.where, torch.cat([c["factors"][j][i].jac for c in chunks])))
        # M / S: the Fisher weights of the mean, with the mean over all samples folded in
        self.w = torch.cat([c["w"] for c in chunks]) / self.n_samples  # [S, A]
        self.scale_block = None
        if first["scale_block"] is not None:
            self.scale_block = sum(c["scale_block"] for c in chunks) / self.n_samples
            self.scale_slices = [self.offsets.slices[id(p)] for p in self.scale_params]

    # -------------------------------------------------------------- products

    def _jv(self, v: torch.Tensor, linear: Sequence[_Linear] | None = None,
            materialised: Sequence[_Materialised] | None = None) -> torch.Tensor:
        """``J v`` of the mean for ``v`` ``[K, P]``: ``[K, S, A]``.

        ``linear`` / ``materialised``: only these layers' part of J (default: all).
        """
        linear = self.linear if linear is None else linear
        materialised = self.materialised if materialised is None else materialised
        n_vec, (n_samples, n_act) = v.shape[0], self.w.shape
        out = torch.zeros(n_samples, n_vec, n_act, dtype=v.dtype)
        for lin in linear:
            n_out, n_in = lin.delta.shape[2], lin.x.shape[1]
            if lin.weight is not None:  # [R, in] @ [in, K out]
                y = lin.x @ v[:, lin.weight].reshape(n_vec * n_out, n_in).T
                if lin.bias is not None:
                    y += v[:, lin.bias].reshape(1, -1)
            else:
                y = v[:, lin.bias].reshape(1, -1).expand(lin.x.shape[0], -1).contiguous()
            s = torch.bmm(y.view(-1, n_vec, n_out), lin.delta.transpose(1, 2))  # [R, K, A]
            out += self.rows_to_samples(s, n_samples)
        for mat in materialised:  # [S A, p] @ [p, K]
            out += (mat.jac @ v[:, mat.where].T).view(n_samples, n_act, n_vec).transpose(1, 2)
        return out.permute(1, 0, 2)

    def _jt(self, u: torch.Tensor, factors=None, linear: Sequence[_Linear] | None = None,
            materialised: Sequence[_Materialised] | None = None) -> torch.Tensor:
        """``J^T u`` over the layer parameters for ``u`` ``[K, S, A]``: ``[K, P]``.

        ``factors``: one chunk's factors (for the structure check); ``linear`` /
        ``materialised``: only these layers' part (default: all); other entries stay 0.
        """
        n_vec = u.shape[0]
        out = torch.zeros(n_vec, self.offsets.size, dtype=u.dtype)
        if factors is not None:  # one chunk's factors (for the structure check)
            linear = [f for f in factors if isinstance(f, _Linear)]
            materialised = [m for f in factors if isinstance(f, list) for m in f]
        linear = self.linear if linear is None else linear
        materialised = self.materialised if materialised is None else materialised
        u_rows = u.permute(1, 0, 2)  # [S, K, A]
        for lin in linear:
            ur = u_rows
            if lin.rows_per_sample > 1:
                ur = u_rows.repeat_interleave(lin.rows_per_sample, dim=0)
            e = torch.bmm(ur, lin.delta)  # [R, K, A] @ [R, A, out] -> [R, K, out]
            if lin.weight is not None:
                out[:, lin.weight] += (e.reshape(e.shape[0], -1).T @ lin.x).view(n_vec, -1)
            if lin.bias is not None:
                out[:, lin.bias] += e.sum(0)
        flat_u = u.reshape(n_vec, -1)  # [K, S A] (sample-major, like the Jacobians' rows)
        for mat in materialised:
            out[:, mat.where] += flat_u @ mat.jac
        return out

    def _add_scale(self, out: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        """``out += (scale block) v`` on the scale parameters' entries, ``[K, P]``; returns out."""
        if self.scale_block is not None:
            vs = torch.cat([v[:, s] for s in self.scale_slices], dim=1)
            hs = vs @ self.scale_block  # symmetric
            offset = 0
            for s in self.scale_slices:
                n = s.stop - s.start
                out[:, s] += hs[:, offset:offset + n]
                offset += n
        return out

    def __call__(self, v: torch.Tensor) -> torch.Tensor:
        """``F v`` for ``v`` ``[P]`` or ``[K, P]`` (then ``[K, P]``), undamped."""
        single = v.ndim == 1
        v = v.detach().reshape(-1, self.offsets.size)
        out = self._add_scale(self._jt(self._jv(v) * self.w), v)
        return out[0] if single else out

    # -------------------------------------------------------------- solves

    def sample_space_layers(self, n_vec: int, iters: int) -> list[_Linear]:
        """The linear layers whose part of CG is cheaper in sample space (see `solve`).

        Multiply-adds of a layer with R rows, ``n_in`` inputs and ``n_out`` outputs (A
        action components, K right-hand sides): in parameter space ``2 R n_in n_out K``
        per product, so ``iters`` times that; in sample space its Gram matrix,
        ``R^2 n_in + (R A)^2 n_out``, plus one ``J v`` and one ``J^T u`` of the K vectors.
        A layer goes to sample space when that is less; all of them stay in parameter
        space when the sample-space iterations themselves (one ``[K, S A] x [S A, S A]``
        product each) would eat the saving.
        """
        n_samples, n_act = self.w.shape
        chosen, saving = [], 0.0
        for lin in self.linear:
            rows, n_in, n_out = lin.x.shape[0], lin.x.shape[1], lin.delta.shape[2]
            product = 2.0 * rows * n_in * n_out * n_vec
            gram = rows * rows * n_in + (rows * n_act) ** 2 * n_out + product
            if lin.weight is not None and gram < product * iters:
                chosen.append(lin)
                saving += product * iters - gram
        if saving <= float(n_samples * n_act) ** 2 * n_vec * iters:
            return []
        return chosen

    def gram(self, layers: Sequence[_Linear]) -> torch.Tensor:
        """``J_L J_L^T`` of the mean's Jacobian over the parameters of ``layers``: ``[A S, A S]``.

        Rows and columns are action-major ``(a, s)`` (block ``(a, a')`` is ``[S, S]``). Per
        layer, entry ``((a, s), (a', s'))`` is ``sum_{r in s, r' in s'} (delta_ra .
        delta_r'a') (x_r . x_r' + [bias])``: the Hadamard product of the deltas' and the
        inputs' Gram matrices, summed over the rows that belong to one sample. Block
        ``(a', a)`` is the transpose of ``(a, a')``, so only ``a <= a'`` is multiplied.
        """
        n_samples, n_act = self.w.shape
        out = torch.zeros(n_act, n_samples, n_act, n_samples, dtype=self.w.dtype)
        for lin in layers:
            rps = lin.rows_per_sample
            xx = None
            if lin.weight is not None:
                xx = lin.x @ lin.x.T  # [R, R]
                if lin.bias is not None:
                    xx += 1.0
            for a in range(n_act):
                for a2 in range(a, n_act):
                    blk = lin.delta[:, a] @ lin.delta[:, a2].T  # [R, R]
                    if xx is not None:
                        blk.mul_(xx)
                    if rps > 1:
                        blk = blk.view(n_samples, rps, n_samples, rps).sum((1, 3))
                    out[a, :, a2] += blk
                    if a2 != a:
                        out[a2, :, a] += blk.T
        return out.view(n_act * n_samples, n_act * n_samples)

    def solve(self, rhs: torch.Tensor, iters: int, residual_tol: float = 1e-10,
              damping: float = 0.0, layers: Sequence[_Linear] | None = None) -> torch.Tensor:
        """``(F + damping I)^-1 rhs`` by `conjugate_gradient`'s iteration, partly in sample space.

        Every CG vector of a system ``(F + dI) x = b`` with ``F = J^T W J`` (+ the scale
        block) lies in ``span{b} + range(J^T)``. On the parameters of the linear layers L
        a vector is kept as ``alpha b_L + J_L^T y`` (``alpha`` per system, ``y`` ``[A S]``);
        the rest (other layers, convolutions, the scale) stays in parameter space. With
        the Gram matrix ``G = J_L J_L^T`` (formed once, `gram`) and ``c = J_L b_L``,

            J v = J_rest v_rest + alpha c + G y,   u = W (J v),
            (F + dI) v = (J_rest^T u + scale v_rest + d v_rest;  alpha d,  u + d y),
            <v1, v2>_L = alpha1 alpha2 |b_L|^2 + alpha1 c.y2 + alpha2 c.y1 + y1.G y2,

        and each vector carries ``G y``, so an iteration needs one product with G. The
        iterates (step sizes, stopping rules, rows that stop early) are those of
        `conjugate_gradient` on the same product in exact arithmetic; in floating point
        they differ by rounding (``tests/rl/test_trust_region.py`` compares them).

        Args:
            rhs: ``[P]`` or ``[K, P]`` right-hand sides.
            iters: CG iterations (products with ``F``).
            residual_tol: stop a row when its squared residual norm is at most this.
            damping: d, added to ``F`` as ``F + d I``.
            layers: the linear layers to take to sample space; default
                `sample_space_layers` (none: the plain parameter-space CG).

        Returns:
            The solutions, shaped like ``rhs``.
        """
        single = rhs.ndim == 1
        b = rhs.detach().reshape(-1, self.offsets.size)
        n_vec = b.shape[0]
        layers = self.sample_space_layers(n_vec, iters) if layers is None else list(layers)
        if not layers:
            x = conjugate_gradient(lambda v: self(v) + damping * v, b, iters, residual_tol)
            return x[0] if single else x
        in_l = {id(lin) for lin in layers}
        rest = [lin for lin in self.linear if id(lin) not in in_l]
        mask = torch.zeros(self.offsets.size, dtype=torch.bool)
        for lin in layers:
            for where in (lin.weight, lin.bias):
                if where is not None:
                    mask[where] = True
        n_samples, n_act = self.w.shape

        def flat(t):  # [K, S, A] -> [K, A S] (action-major, like `gram`)
            return t.transpose(1, 2).reshape(t.shape[0], -1)

        def unflat(t):  # [K, A S] -> [K, S, A]
            return t.view(t.shape[0], n_act, n_samples).transpose(1, 2)

        b_l = b * mask
        gram = self.gram(layers)
        c = flat(self._jv(b_l, layers, []))  # [K, A S]
        nb = b_l.pow(2).sum(1)  # [K]
        w = flat(self.w.unsqueeze(0))  # [1, A S]

        def dot(v1, v2, rows):
            """``<v1, v2>`` per row; a vector is ``(v_rest [n, P], alpha [n], y, G y [n, A S])``."""
            p1, a1, y1, _ = v1
            p2, a2, y2, gy2 = v2
            cr = c[rows]
            return ((p1 * p2).sum(1) + a1 * a2 * nb[rows] + a1 * (cr * y2).sum(1)
                    + a2 * (cr * y1).sum(1) + (y1 * gy2).sum(1))

        def product(v, rows):
            """``(F + dI) v`` in the same representation, with one product with G."""
            p, a, y, gy = v
            u = (flat(self._jv(p, rest, self.materialised)) + a[:, None] * c[rows] + gy) * w
            hp = self._jt(unflat(u), linear=rest, materialised=self.materialised)
            hp = self._add_scale(hp, p) + damping * p
            return hp, damping * a, u + damping * y, u @ gram + damping * gy

        zeros_y = torch.zeros(n_vec, n_act * n_samples, dtype=b.dtype)
        x = [torch.zeros_like(b), torch.zeros(n_vec, dtype=b.dtype), zeros_y, zeros_y.clone()]
        r = [b - b_l, torch.ones(n_vec, dtype=b.dtype), zeros_y.clone(), zeros_y.clone()]
        p = [t.clone() for t in r]
        rdotr = dot(r, r, slice(None))
        running = torch.ones(n_vec, dtype=torch.bool)
        for _ in range(iters):
            running &= rdotr > residual_tol
            if not running.any():
                break
            rows = running.nonzero().flatten()
            p_run = [t[rows] for t in p]
            hp = product(p_run, rows)
            php = dot(p_run, hp, rows)
            ok = php > 0  # also catches NaN
            if not ok.all():  # no step along p.H.p <= 0: those rows keep their iterate
                running[rows[~ok]] = False
                rows, php = rows[ok], php[ok]
                p_run, hp = [t[ok] for t in p_run], [t[ok] for t in hp]
                if rows.numel() == 0:
                    break
            alpha = rdotr[rows] / php
            for xt, pt in zip(x, p_run, strict=True):
                xt[rows] += _scaled(alpha, pt)
            r_run = [rt[rows] - _scaled(alpha, ht) for rt, ht in zip(r, hp, strict=True)]
            new_rdotr = dot(r_run, r_run, rows)
            beta = new_rdotr / rdotr[rows]
            for rt, pt, rr, pr in zip(r, p, r_run, p_run, strict=True):
                rt[rows] = rr
                pt[rows] = rr + _scaled(beta, pr)
            rdotr[rows] = new_rdotr
        x_rest, a, y, _ = x
        out = x_rest + _scaled(a, b_l) + self._jt(unflat(y), linear=layers, materialised=[])
        return out[0] if single else out


def _scaled(a: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """Row i of ``t`` (``[n]`` or ``[n, m]``) times ``a[i]`` (``[n]``), in ``t``'s dtype."""
    a = a.to(t.dtype)
    return a * t if t.ndim == 1 else a[:, None] * t


__all__ = ["AnalyticGaussianFisher", "LayerwiseGaussianFisher", "UnsupportedPolicy", "normal_of"]
