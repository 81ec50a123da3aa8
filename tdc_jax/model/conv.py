"""2D convolution (NHWC activations, HWIO kernels) whose weight gradient on the CPU is a sum of plain dots.

Why: XLA's CPU backend computes a convolution's weight gradient as a convolution with batch and features
swapped, and runs it at 2-16 GFLOP/s where the forward pass and the input gradient run at 50-85 (both on
the 2-core project machine). In the `paper` train step they took 39 of the 55 s that its convolutions
took, each timed alone (`experiments/bench_conv_grad.py`); the tap form takes them to 16 s. The same
gradient written per kernel tap,

    dW[i, j] = sum over (b, y, x) of  x_padded[b, s*y + d*i, s*x + d*j, :]^T  g[b, y, x, :],

is one (Cout, N) x (N, Cin) dot per tap (N = B*Ho*Wo) on a strided slice of the padded input, which XLA
runs through its matrix-multiply kernel; a scan over the taps keeps one slice in memory at a time. It
is 10-18x faster for 1x1 kernels (a single dot), 1.1-5.6x for 3x3 kernels with at least 8 input and
output channels, and slower for the narrowest layers (1-5 channels: the RGB input, the logits), where
the slices cost more than the dots: `TAP_MIN_FEATURES` draws that line. The input gradient stays XLA's
own (fast).

The mode: "auto" (default: the tap form on the CPU, in a single process, for the layers that gain),
"taps" (everywhere; for tests) or "xla" (XLA's own gradient everywhere, which also keeps forward-mode
differentiation: the tap form is a `jax.custom_vjp`, reverse-mode only). Set it with the environment variable
`TDC_JAX_CONV_WEIGHT_GRAD` or, for a block of code, `with weight_grad("xla"):`. Either is read when a
function is traced, so it applies to functions traced after it is set (a fresh `jax.jit`).
"""

from __future__ import annotations

import contextlib
import functools
import os
from collections.abc import Iterator, Sequence

import jax
import jax.numpy as jnp
from jax import lax

Padding = tuple[tuple[int, int], tuple[int, int]]

_DN = ("NHWC", "HWIO", "NHWC")
_MODES = ("auto", "taps", "xla")
# A kxk kernel with fewer input or output channels than this keeps XLA's weight gradient (measured faster).
TAP_MIN_FEATURES = 8


_override: list[str] = []  # the modes of the enclosing `weight_grad` blocks, innermost last


def weight_grad_mode() -> str:
    """The innermost `weight_grad` block's mode, else `TDC_JAX_CONV_WEIGHT_GRAD` ("auto" when unset); a
    ValueError names the variable if it is invalid."""
    if _override:
        return _override[-1]
    mode = os.environ.get("TDC_JAX_CONV_WEIGHT_GRAD", "auto").strip().lower() or "auto"
    if mode not in _MODES:
        raise ValueError(f"TDC_JAX_CONV_WEIGHT_GRAD={mode!r}: expected one of {_MODES}")
    return mode


@contextlib.contextmanager
def weight_grad(mode: str) -> Iterator[None]:
    """Functions traced inside this block use weight-gradient `mode` ("auto", "taps" or "xla")."""
    if mode not in _MODES:
        raise ValueError(f"weight_grad(mode={mode!r}): expected one of {_MODES}")
    _override.append(mode)
    try:
        yield
    finally:
        _override.pop()


def uses_tap_weight_grad(kernel_shape: Sequence[int], mode: str | None = None) -> bool:
    """Whether a conv with this HWIO kernel shape, traced now, gets the tap-form weight gradient."""
    mode = weight_grad_mode() if mode is None else mode
    if mode != "auto":
        return mode == "taps"
    kh, kw, cin, cout = kernel_shape
    # One process only: across processes the scan's per-tap all-reduces (the dot sums over the sharded
    # batch) reached gloo in different orders in the two processes ("collective mismatch", a crash).
    return (
        jax.default_backend() == "cpu"
        and jax.process_count() == 1
        and (kh * kw == 1 or min(cin, cout) >= TAP_MIN_FEATURES)
    )


def explicit_padding(
    padding: str | Sequence[tuple[int, int]],
    in_hw: Sequence[int],
    kernel_hw: Sequence[int],
    strides: Sequence[int],
    dilation: Sequence[int],
) -> Padding:
    """((lo, hi), (lo, hi)) for "SAME" / "VALID" or explicit pairs, as `lax.conv_general_dilated` pads."""
    if isinstance(padding, str):
        dilated = [d * (k - 1) + 1 for k, d in zip(kernel_hw, dilation, strict=True)]
        pads = lax.padtype_to_pads(in_hw, dilated, strides, padding)
    else:
        pads = padding
    (a, b), (c, d) = pads
    return (int(a), int(b)), (int(c), int(d))


def _xla_conv(x, kernel, strides, padding, dilation):
    return lax.conv_general_dilated(x, kernel, strides, padding, rhs_dilation=dilation, dimension_numbers=_DN)


def weight_grad_taps(
    x: jax.Array,
    g: jax.Array,
    kernel_shape: Sequence[int],
    strides: Sequence[int],
    padding: Padding,
    dilation: Sequence[int],
) -> jax.Array:
    """Gradient of sum(g * conv(x, W)) with respect to W (kh, kw, Cin, Cout), one dot per tap.

    x: (B, H, W, Cin); g: (B, Ho, Wo, Cout), the cotangent of the conv's output. Accumulates in float32
    and returns the dtype of x.
    """
    kh, kw, cin, cout = kernel_shape
    (sh, sw), (dh, dw) = strides, dilation
    b, ho, wo, _ = g.shape
    x_pad = jnp.pad(x, ((0, 0), padding[0], padding[1], (0, 0)))
    g_flat = g.reshape(-1, cout)
    span = (b, sh * (ho - 1) + 1, sw * (wo - 1) + 1, cin)

    def tap(_, t):
        start = (0, (t // kw) * dh, (t % kw) * dw, 0)
        x_tap = lax.dynamic_slice(x_pad, start, span)[:, ::sh, ::sw].reshape(-1, cin)
        # (Cout, N) x (N, Cin): this operand order ran fastest through XLA's CPU dot.
        return None, lax.dot_general(
            g_flat, x_tap, (((0,), (0,)), ((), ())), preferred_element_type=jnp.float32
        )

    # A scan, not an unrolled loop: one tap's slice is alive at a time (unrolled, XLA kept all kh*kw,
    # 4.5x the memory of its own gradient), and it ran faster.
    _, taps = lax.scan(tap, None, jnp.arange(kh * kw))
    return taps.reshape(kh, kw, cout, cin).swapaxes(-1, -2).astype(x.dtype)


@functools.partial(jax.custom_vjp, nondiff_argnums=(2, 3, 4))
def _conv_tap_grad(x, kernel, strides, padding, dilation):
    return _xla_conv(x, kernel, strides, padding, dilation)


def _conv_tap_grad_fwd(x, kernel, strides, padding, dilation):
    return _xla_conv(x, kernel, strides, padding, dilation), (x, kernel)


def _conv_tap_grad_bwd(strides, padding, dilation, residuals, g):
    x, kernel = residuals
    _, input_vjp = jax.vjp(lambda x_: _xla_conv(x_, kernel, strides, padding, dilation), x)
    (dx,) = input_vjp(g)
    # x and kernel share a dtype (the forward conv requires it), which weight_grad_taps returns.
    return dx, weight_grad_taps(x, g, kernel.shape, strides, padding, dilation)


_conv_tap_grad.defvjp(_conv_tap_grad_fwd, _conv_tap_grad_bwd)


def conv2d_nhwc(
    x: jax.Array,
    kernel: jax.Array,
    strides: int | Sequence[int] = 1,
    padding: str | Sequence[tuple[int, int]] = "SAME",
    dilation: int | Sequence[int] = 1,
) -> jax.Array:
    """`lax.conv_general_dilated` for x (B, H, W, Cin) and kernel (kh, kw, Cin, Cout), same values; on the
    CPU its weight gradient takes the tap form where that is faster (module docstring)."""
    strides = (strides, strides) if isinstance(strides, int) else tuple(strides)
    dilation = (dilation, dilation) if isinstance(dilation, int) else tuple(dilation)
    if x.ndim != 4 or kernel.ndim != 4 or x.shape[-1] != kernel.shape[2]:
        raise ValueError(
            f"conv2d_nhwc: x {x.shape} must be (B, H, W, Cin) and kernel {kernel.shape} (kh, kw, Cin, Cout)"
        )
    pads = explicit_padding(padding, x.shape[1:3], kernel.shape[:2], strides, dilation)
    if uses_tap_weight_grad(kernel.shape):
        return _conv_tap_grad(x, kernel, strides, pads, dilation)
    return _xla_conv(x, kernel, strides, pads, dilation)
