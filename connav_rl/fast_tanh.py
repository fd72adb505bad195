"""tanh for the networks: a vectorised rational approximation on CPU float32, else `torch.tanh`.

Every activation of the paper's networks is tanh (section III-D). On the 2-core CPUs this
project trains on, ATen's float32 ``tanh`` costs 3.4-4.4 ns per element (it is SLEEF's
1-ULP tanh), against 0.2 ns for a multiply (`python -m bench.bench_tanh`): with it, tanh and
its derivative took 20-22 % of an update's CPU time in torch's profiler, 5 % with the kernel
below (`python -m bench.bench_update --repeats 1 --profile [--aten-tanh] --json ''`,
2026-12-23). `tanh` here computes the same function as a rational polynomial in one
vectorised numba loop (0.9-1.0 ns per element through `tanh` in `bench/results_tanh.json`):
Eigen's ``generic_fast_tanh_float``, ``x p(x^2) / q(x^2)`` with p of degree 6 and q of
degree 3 on ``x`` clamped to ``[-c, c]``, ``c = 7.9053111``, where the float32 tanh rounds
to 1 (the kernel gives ``1 - 2^-22`` there). Its error against the float64 tanh is below
3e-7 (2.92e-7 at most in a one-off check of every float32 in [0, 8.5]; the function is odd
and constant beyond), ATen's about 3e-8: both far below the float32 rounding of the layers
around it. It keeps the properties the networks rely on: exactly odd, bounded by 1 in
absolute value, NaN in NaN out; it is monotone only up to drops of a few ULP (at most 6 on
every 16th float32 in [0, 9]). ``tests/rl/test_fast_tanh.py`` checks all of it on every
64th (16th) float32 in [0, 9] and on random bit patterns, with the gradients.

The derivative is ``1 - y^2`` of the computed ``y``, by ATen's own ``tanh_backward`` (itself
differentiable), so that a double backward
(`connav_rl.objectives.trust_region.fisher_vector_product`) and forward mode
(`torch.func.jvp`, the analytic Fisher product) work; under `torch.vmap` the elementwise op
is applied to the batched tensor as it is. Anything else (another dtype or device,
TorchScript, tracing, `torch.compile` and the ONNX exporter) gets `torch.tanh`, so an
exported policy holds plain tanh nodes.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import numba
import numpy as np
import torch
from torch import nn

CLAMP = np.float32(7.90531110763549805)
"""Beyond ``|x| = CLAMP`` the float32 tanh is +-1 to the last bit (Eigen)."""
_P = tuple(np.float32(c) for c in (4.89352455891786e-03, 6.37261928875436e-04, 1.48572235717979e-05,
                                   5.12229709037114e-08, -8.60467152213735e-11, 2.00018790482477e-13,
                                   -2.76076847742355e-16))
"""Numerator coefficients, of ``x^1, x^3, ..., x^13`` (Eigen's ``generic_fast_tanh_float``)."""
_Q = tuple(np.float32(c) for c in (4.89352518554385e-03, 2.26843463243900e-03, 1.18534705686654e-04,
                                   1.19825839466702e-06))
"""Denominator coefficients, of ``x^0, x^2, x^4, x^6``."""


@numba.njit(nogil=True, cache=True, error_model="numpy", fastmath={"contract"})
def _tanh_kernel(x: np.ndarray, out: np.ndarray) -> None:  # pragma: no cover - compiled
    """``out = tanh(x)`` elementwise by the rational approximation.

    Args:
        x: ``[n]`` float32, contiguous.
        out: ``[n]`` float32, written.
    """
    p0, p1, p2, p3, p4, p5, p6 = _P
    q0, q1, q2, q3 = _Q
    c = CLAMP
    for i in range(x.size):
        v = x[i]
        v = c if v > c else v  # NaN passes both comparisons unchanged
        v = -c if v < -c else v
        v2 = v * v
        p = ((((((p6 * v2 + p5) * v2 + p4) * v2 + p3) * v2 + p2) * v2 + p1) * v2 + p0) * v
        q = ((q3 * v2 + q2) * v2 + q1) * v2 + q0
        out[i] = p / q


def _fast_path(x: torch.Tensor) -> bool:
    """Whether ``x`` goes to the numba kernel (CPU float32, eager mode)."""
    return (x.device.type == "cpu" and x.dtype == torch.float32 and not torch.jit.is_scripting()
            and not torch.jit.is_tracing() and not torch.compiler.is_compiling()
            and not torch.onnx.is_in_onnx_export())


def _rational_tanh(x: torch.Tensor) -> torch.Tensor:
    """The kernel on a CPU float32 tensor of any shape (a new tensor, same shape)."""
    src = x.detach().contiguous()
    out = torch.empty_like(src)
    _tanh_kernel(src.view(-1).numpy(), out.view(-1).numpy())
    return out


class _Tanh(torch.autograd.Function):
    """tanh with the kernel forward and ATen's derivative ``1 - y^2``."""

    @staticmethod
    def forward(x: torch.Tensor) -> torch.Tensor:
        return _rational_tanh(x)

    @staticmethod
    def setup_context(ctx, inputs, output) -> None:
        ctx.save_for_backward(output)
        ctx.save_for_forward(output)

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> torch.Tensor:
        (y,) = ctx.saved_tensors
        return torch.ops.aten.tanh_backward(grad, y)  # grad * (1 - y^2), differentiable

    @staticmethod
    def jvp(ctx, x_t: torch.Tensor) -> torch.Tensor:
        (y,) = ctx.saved_tensors
        return torch.ops.aten.tanh_backward(x_t, y)

    @staticmethod
    def vmap(info, in_dims, x):
        return _Tanh.apply(x), in_dims[0]


def tanh(x: torch.Tensor) -> torch.Tensor:
    """The tanh of ``x`` (any shape): the rational kernel on CPU float32 in eager mode, else `torch.tanh`."""
    return _Tanh.apply(x) if _fast_path(x) else torch.tanh(x)


@contextlib.contextmanager
def aten_tanh() -> Iterator[None]:
    """Inside the block every `tanh` (and so every `Tanh`) is `torch.tanh`: ATen's, bit for bit.

    For comparisons with the kernel (`bench.bench_tanh`,
    ``experiments/diagnostics/fast_tanh_update.py``); not thread-safe.
    """
    global _fast_path
    fast = _fast_path
    _fast_path = _never
    try:
        yield
    finally:
        _fast_path = fast


def _never(x: torch.Tensor) -> bool:
    return False


class Tanh(nn.Module):
    """`nn.Tanh` computed by `tanh` (no parameters; a drop-in in ``nn.Sequential``)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return tanh(x)


__all__ = ["CLAMP", "Tanh", "aten_tanh", "tanh"]
