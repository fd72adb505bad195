"""`connav_rl.fast_tanh` against the float64 tanh, its properties, gradients and fallbacks."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch.func import grad, jvp, vmap

from connav_rl.fast_tanh import Tanh, aten_tanh, tanh
from connav_rl.models import make_actor, make_critic

TOL = 3e-7
"""Largest error against the float64 tanh over every float32 (2.92e-7, measured once on all)."""


def every_kth_float(k: int = 64, top: float = 9.0) -> np.ndarray:
    """Every k-th float32 bit pattern in ``[0, top]``, ascending (``[n]``)."""
    hi = np.float32(top).view(np.int32)
    return np.arange(0, hi, k, dtype=np.int32).view(np.float32)


def test_it_matches_the_float64_tanh_on_every_64th_float32():
    x = torch.from_numpy(every_kth_float())
    err = (tanh(x).double() - torch.tanh(x.double())).abs().max()
    assert err <= TOL


def test_it_matches_on_random_bit_patterns_of_either_sign():
    g = torch.Generator().manual_seed(0)
    bits = torch.randint(-2**31, 2**31 - 1, (1_000_000,), generator=g, dtype=torch.int64)
    x = bits.to(torch.int32).view(torch.float32)
    x = x[torch.isfinite(x)]
    assert (tanh(x).double() - torch.tanh(x.double())).abs().max() <= TOL


def test_it_is_odd_bounded_and_monotone_up_to_a_few_ulp():
    x = torch.from_numpy(every_kth_float(k=16))
    y = tanh(x)
    assert torch.equal(tanh(-x), -y)
    assert y.abs().max() <= 1.0
    drops = (y[:-1] - y[1:]).clamp(min=0)
    ulp = torch.from_numpy(np.spacing(y[1:].numpy()))
    assert (drops <= 6 * ulp).all()  # measured: 6 at most


def test_special_values():
    x = torch.tensor([float("nan"), float("inf"), -float("inf"), 0.0, -0.0, 1e-30, 100.0])
    y = tanh(x)
    assert torch.isnan(y[0])
    assert y[1] == pytest.approx(1.0, abs=TOL) and y[2] == pytest.approx(-1.0, abs=TOL)
    assert y[3] == 0 and torch.signbit(y[4]) and y[5] == pytest.approx(1e-30, rel=1e-6)
    assert y[6] == y[1]  # constant beyond the clamp


def test_the_gradient_is_one_minus_tanh_squared():
    x = (torch.randn(1000, dtype=torch.float64) * 3).float().requires_grad_(True)
    (g,) = torch.autograd.grad(tanh(x).sum(), x)
    truth = 1 - torch.tanh(x.detach().double()) ** 2
    assert torch.allclose(g.double(), truth, atol=1e-6)
    assert tanh(x).grad_fn is not None and "Tanh" in type(tanh(x).grad_fn).__name__


@pytest.mark.filterwarnings("ignore:`torch.jit.script` is deprecated:DeprecationWarning")  # torch.func's own
def test_double_backward_forward_mode_and_vmap_agree_with_torch_tanh():
    x = torch.randn(64, requires_grad=True)
    (g1,) = torch.autograd.grad(tanh(x).pow(3).sum(), x, create_graph=True)
    (h1,) = torch.autograd.grad(g1.sum(), x)
    (g2,) = torch.autograd.grad(torch.tanh(x).pow(3).sum(), x, create_graph=True)
    (h2,) = torch.autograd.grad(g2.sum(), x)
    assert torch.allclose(h1, h2, atol=1e-5)
    v, t = torch.randn(64), torch.randn(64)
    assert torch.allclose(jvp(tanh, (v,), (t,))[1], jvp(torch.tanh, (v,), (t,))[1], atol=1e-6)
    m = torch.randn(5, 7)
    assert torch.allclose(vmap(tanh)(m), torch.tanh(m), atol=TOL)
    assert torch.allclose(grad(lambda z: tanh(z).sum())(v), 1 - torch.tanh(v) ** 2, atol=1e-6)


def test_other_dtypes_and_layouts():
    x = torch.randn(6, 8, dtype=torch.float64)
    assert torch.equal(tanh(x), torch.tanh(x))  # not float32: ATen's tanh, bit for bit
    nc = torch.randn(8, 6).t()  # not contiguous
    assert torch.allclose(tanh(nc), torch.tanh(nc), atol=TOL)
    assert tanh(torch.empty(0, 3)).shape == (0, 3)


def test_the_networks_compute_what_they_would_with_torch_tanh():
    from connav_env.config import EnvConfig

    cfg = EnvConfig(n_robots=3)
    torch.manual_seed(0)
    net, critic = make_actor(cfg).module[0].module[0], make_critic(cfg, "state_value").module
    assert any(isinstance(m, Tanh) for m in net.modules())
    obs = torch.rand(256, cfg.obs_dim) * 2
    fast = net(obs), critic(obs)
    with aten_tanh():  # every tanh is ATen's
        aten = net(obs), critic(obs)
        assert torch.equal(tanh(obs), torch.tanh(obs))
    assert not torch.equal(tanh(obs), torch.tanh(obs))  # and the kernel is back
    for a, b in zip(fast, aten, strict=True):
        assert not torch.equal(a, b)  # the kernel ran
        assert torch.allclose(a, b, atol=1e-5)


def test_an_exported_policy_holds_aten_tanh_nodes():
    from connav_env.config import EnvConfig

    cfg = EnvConfig(n_robots=3)
    net = make_actor(cfg).module[0].module[0]
    program = torch.export.export(net, (torch.rand(4, cfg.obs_dim),))  # what the ONNX exporter traces
    ops = [str(node.target) for node in program.graph.nodes if node.op == "call_function"]
    assert ops.count("aten.tanh.default") == 5  # two convolutions, the lidar FC, two trunk layers
    assert not [op for op in ops if "Tanh" in op]
