"""Building blocks: 3-D convolutions in several equivalent forms, ConvBN layers, BasicBlock.

Layouts: images NHWC, volumes NDHWC (`[B, D, H, W, C]`, disparity on the first spatial
axis). Kernels are stored as `[kd, kh, kw, Cin, Cout]` whatever the implementation, so a
checkpoint runs with any `conv3d_impl`.

Why several forms (shared/reference/cpu-performance.md, measured on the project machine):
XLA:CPU runs its own 3-D convolution at ~36 GFLOP/s but sends 2-D convolutions to YNNPACK
(~100-140 GFLOP/s), runs `lax.conv_transpose` (an lhs-dilated conv) at 1-2 GFLOP/s, and
the input gradient of a stride-2 conv is again lhs-dilated. So with `impl="fast"`:

  3x3x3, stride 1   "dcat": pad D, stack the three depth taps on channels, fold D into the
                    batch and run ONE 3x3 2-D conv (3C -> C_out). With C_out <= 4 (the
                    cost heads) the forward is one matmul to all 27 taps and 27 shifted
                    sums, with the depth-stacked form's gradients (custom VJP).
  3x3x3, stride 2   the strided lax conv forward (fast), with a custom VJP that takes the
                    gradients of the equivalent space-to-depth form: a 2x2x2 stride-1 conv
                    over 8C channels, itself run as a depth-stacked 2-D conv.
  transposed, x2    "phase": one dense 2x2x2 stride-1 conv emitting the 8 output parities as
                    channels, then depth-to-space.

`impl="lax"` uses XLA's own convolutions (the reference forms; best on GPU); `impl="auto"`
(the default) picks "fast" on the CPU backend and "lax" elsewhere. The tests check
that the forms compute the same function and the same gradients.

Transposed convolution semantics are PyTorch's `ConvTranspose3d(k=3, stride=2, padding=1,
output_padding=1)`: out[2q] = w[1] x[q], out[2q+1] = w[0] x[q+1] + w[2] x[q] along each
axis (x[n] = 0), so every size doubles exactly.
"""

from __future__ import annotations

import functools
from typing import Any, Callable

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from stereodiff_jax.runtime import onednn

IMPLS = ("fast", "lax", "onednn")

# GwcNet's initialisation: normal with He variance computed on the fan-out.
he_fan_out = nn.initializers.variance_scaling(2.0, "fan_out", "normal")

_DN3 = ("NDHWC", "DHWIO", "NDHWC")
_DN2 = ("NHWC", "HWIO", "NHWC")


def resolve_impl(impl: str) -> str:
    """"auto" -> "onednn" on a single CPU device with the oneDNN extension available
    (`onednn.preferred`), else "fast" on the CPU backend (where it was measured faster than
    XLA's own), else "lax"."""
    if impl == "auto":
        if jax.default_backend() != "cpu":
            return "lax"
        return "onednn" if onednn.preferred() else "fast"
    if impl not in IMPLS:
        raise ValueError(f"conv3d_impl must be 'auto' or one of {IMPLS}, got {impl!r}")
    return impl


REMAT_POLICIES = ("nothing", "dots", "dots_no_batch")


def checkpoint_policy(name: str):
    """A `jax.checkpoint` policy by name: "nothing" (recompute everything inside a block,
    nn.remat's default), "dots" (keep matmul outputs), "dots_no_batch" (keep those without
    batch dimensions). Convolutions are not dots: for the 3-D stacks "dots" keeps little more
    than "nothing" (measured in benchmarks/model_cost.py's train_memory_settings)."""
    if name == "nothing":
        return None
    if name == "dots":
        return jax.checkpoint_policies.dots_saveable
    if name == "dots_no_batch":
        return jax.checkpoint_policies.dots_with_no_batch_dims_saveable
    raise ValueError(f"remat_policy must be one of {REMAT_POLICIES}, got {name!r}")


def _check_impl(impl: str) -> None:
    if impl not in IMPLS:
        raise ValueError(f"conv3d_impl must be one of {IMPLS}, got {impl!r}")
    if impl == "onednn":
        onednn.require()


CONV2D_IMPLS = ("auto", "xla", "onednn")


def conv2d_fn(impl: str):
    """The `conv_general_dilated` that Flax's nn.Conv gets for a 2-D conv implementation:
    None (XLA's own) for "xla", oneDNN's adapter for "onednn" (float32, undilated convs;
    others fall back to lax inside it); "auto" is "onednn" where `onednn.preferred()`."""
    if impl == "auto":
        impl = "onednn" if onednn.preferred() else "xla"
    if impl == "xla":
        return None
    if impl == "onednn":
        onednn.require()
        return onednn.conv_general_dilated
    raise ValueError(f"conv2d_impl must be one of {CONV2D_IMPLS}, got {impl!r}")


def _onednn_dtype_ok(x, k) -> bool:
    """oneDNN's form is float32 only: other compute dtypes take the "fast" form."""
    return x.dtype == jnp.float32 and k.dtype == jnp.float32


def _conv3d_depth_stacked(x: jax.Array, k: jax.Array, hw_padding) -> jax.Array:
    """Stride-1 3-D conv with VALID depth: stack the kd depth taps on channels, one 2-D conv.

    x: [B, D, H, W, C] (already padded in D as wanted); k: [kd, kh, kw, C, O].
    Returns [B, D - kd + 1, H', W', O].
    """
    B, D, H, W, C = x.shape
    kd, kh, kw, _, O = k.shape
    Do = D - kd + 1
    xc = jnp.concatenate([x[:, t : t + Do] for t in range(kd)], axis=-1) if kd > 1 else x
    k2 = jnp.transpose(k, (1, 2, 0, 3, 4)).reshape(kh, kw, kd * C, O)
    y = lax.conv_general_dilated(
        xc.reshape(B * Do, H, W, kd * C), k2, (1, 1), hw_padding, dimension_numbers=_DN2,
        precision=lax.Precision.HIGHEST,
    )
    return y.reshape(B, Do, y.shape[1], y.shape[2], O)


# Below this many output channels a conv is computed as one matmul to all k^3 taps followed
# by shifted sums: a 2-D conv with 1 output channel runs at 1-3.5 GFLOP/s on XLA:CPU.
SMALL_COUT = 4


def _conv3d_s1_taps_matmul(x, k):
    """SAME stride-1 conv as x @ K[C, taps * O] then a sum of shifted tap slices."""
    B, D, H, W, C = x.shape
    kd, kh, kw, _, O = k.shape
    z = jnp.einsum("bdhwc,ctuvo->bdhwtuvo", x, jnp.transpose(k, (3, 0, 1, 2, 4)),
                   precision=lax.Precision.HIGHEST)
    pd, ph, pw = kd // 2, kh // 2, kw // 2
    zp = jnp.pad(z, ((0, 0), (pd, pd), (ph, ph), (pw, pw)) + ((0, 0),) * 4)
    out = jnp.zeros((B, D, H, W, O), x.dtype)
    for a in range(kd):
        for b in range(kh):
            for c in range(kw):
                out = out + zp[:, a : a + D, b : b + H, c : c + W, a, b, c]
    return out


def _conv3d_s1_dcat(x, k):
    p = k.shape[0] // 2
    xp = jnp.pad(x, ((0, 0), (p, p), (0, 0), (0, 0), (0, 0)))
    return _conv3d_depth_stacked(xp, k, ((p, p), (p, p)))


def forward_with_gradients_of(forward: Callable, reference: Callable) -> Callable:
    """f(x, k) computed by `forward`, differentiated as `reference` (the same function).

    Used where one form of a conv has the fast forward and another the fast gradients on
    XLA:CPU. The reference's forward inside the VJP is unused and removed by XLA.
    """

    @jax.custom_vjp
    def f(x, k):
        return forward(x, k)

    def fwd(x, k):
        return forward(x, k), (x, k)

    def bwd(res, g):
        _, vjp = jax.vjp(reference, *res)
        return vjp(g)

    f.defvjp(fwd, bwd)
    return f


# The taps form's own backward scatters through 27 padded copies and is slow on XLA:CPU
# (measured 2.6 s vs 0.8 s for the finest head), so it takes the depth-stacked gradients.
_conv3d_s1_small_out = forward_with_gradients_of(_conv3d_s1_taps_matmul, _conv3d_s1_dcat)


def conv3d_s1(x: jax.Array, k: jax.Array, impl: str = "fast") -> jax.Array:
    """3x3x3 (or any odd cube) stride-1 conv with SAME zero padding. x [B,D,H,W,C]."""
    _check_impl(impl)
    p = k.shape[0] // 2
    if impl == "lax":
        return lax.conv_general_dilated(x, k, (1, 1, 1), [(p, p)] * 3, dimension_numbers=_DN3,
                                        precision=lax.Precision.HIGHEST)
    if impl == "onednn" and _onednn_dtype_ok(x, k):
        return onednn.conv(x, k, (1, 1, 1), (p, p, p))
    if k.shape[-1] <= SMALL_COUT:
        return _conv3d_s1_small_out(x, k)
    return _conv3d_s1_dcat(x, k)


# Per-axis selection tensors mapping a 3-tap kernel to its 2-tap phase/space-to-depth forms.
# Space-to-depth (stride-2 conv, padding 1): tap t of the pair, parity p -> kernel index 2t+p.
_S2D = np.zeros((2, 2, 3), np.float32)  # [t, p, k]
for _t in range(2):
    for _p in range(2):
        if 2 * _t + _p <= 2:
            _S2D[_t, _p, 2 * _t + _p] = 1.0
# Phase (transposed conv): output parity p, input tap t (x[q + t]) -> kernel index.
_PHASE = np.zeros((2, 2, 3), np.float32)  # [p, t, k]
_PHASE[0, 0, 1] = 1.0  # out[2q]   = w1 x[q]
_PHASE[1, 0, 2] = 1.0  # out[2q+1] = w2 x[q] + ...
_PHASE[1, 1, 0] = 1.0  #            ... + w0 x[q+1]


def _check_even(x, what):
    if any(s % 2 for s in x.shape[1:4]):
        raise ValueError(
            f"{what} needs even D, H, W, got volume shape {x.shape}: the input size must be a "
            f"multiple of 64 (pad with geometry.pad_to_multiple)"
        )


def _conv3d_s2_lax(x, k):
    return lax.conv_general_dilated(x, k, (2, 2, 2), [(1, 1)] * 3, dimension_numbers=_DN3,
                                    precision=lax.Precision.HIGHEST)


def _conv3d_s2_s2d(x, k):
    """Stride-2 3x3x3 conv (padding 1) as a 2x2x2 stride-1 conv on space-to-depth input."""
    B, D, H, W, C = x.shape
    O = k.shape[-1]
    xp = jnp.pad(x, ((0, 0), (1, 1), (1, 1), (1, 1), (0, 0)))
    Dz, Hz, Wz = (D + 2) // 2, (H + 2) // 2, (W + 2) // 2
    z = xp.reshape(B, Dz, 2, Hz, 2, Wz, 2, C).transpose(0, 1, 3, 5, 2, 4, 6, 7)
    z = z.reshape(B, Dz, Hz, Wz, 8 * C)
    s = jnp.asarray(_S2D, k.dtype)
    k2 = jnp.einsum("tpk,uql,vrm,klmco->tuvpqrco", s, s, s, k).reshape(2, 2, 2, 8 * C, O)
    return _conv3d_depth_stacked(z, k2, ((0, 0), (0, 0)))


# Strided lax forward (fast), gradients of the space-to-depth form (no lhs dilation).
_conv3d_s2_hybrid = forward_with_gradients_of(_conv3d_s2_lax, _conv3d_s2_s2d)


def conv3d_s2(x: jax.Array, k: jax.Array, impl: str = "fast") -> jax.Array:
    """3x3x3 stride-2 conv with padding 1 (every even size halves). x [B,D,H,W,C]."""
    _check_impl(impl)
    if k.shape[:3] != (3, 3, 3):
        raise ValueError(f"conv3d_s2 supports 3x3x3 kernels, got {k.shape[:3]}")
    _check_even(x, "a stride-2 3-D conv")
    if impl == "lax":
        return _conv3d_s2_lax(x, k)
    if impl == "onednn" and _onednn_dtype_ok(x, k):
        return onednn.conv(x, k, (2, 2, 2), (1, 1, 1))
    return _conv3d_s2_hybrid(x, k)


def _conv_transpose3d_lax(x, k):
    # lhs-dilated correlation with the spatially flipped kernel; pads (1, 2) give 2n outputs.
    return lax.conv_general_dilated(x, k[::-1, ::-1, ::-1], (1, 1, 1), [(1, 2)] * 3,
                                    lhs_dilation=(2, 2, 2), dimension_numbers=_DN3,
                                    precision=lax.Precision.HIGHEST)


def _conv_transpose3d_phase(x, k):
    B, D, H, W, C = x.shape
    O = k.shape[-1]
    xp = jnp.pad(x, ((0, 0), (0, 1), (0, 1), (0, 1), (0, 0)))
    s = jnp.asarray(_PHASE, k.dtype)
    kp = jnp.einsum("ptk,qul,rvm,klmio->tuvipqro", s, s, s, k).reshape(2, 2, 2, C, 8 * O)
    y = _conv3d_depth_stacked(xp, kp, ((0, 0), (0, 0)))  # [B, D, H, W, 8 O]
    y = y.reshape(B, D, H, W, 2, 2, 2, O).transpose(0, 1, 4, 2, 5, 3, 6, 7)
    return y.reshape(B, 2 * D, 2 * H, 2 * W, O)


def conv_transpose3d_s2(x: jax.Array, k: jax.Array, impl: str = "fast") -> jax.Array:
    """PyTorch-style ConvTranspose3d(k=3, stride=2, padding=1, output_padding=1). k [3,3,3,Cin,Cout]."""
    _check_impl(impl)
    if k.shape[:3] != (3, 3, 3):
        raise ValueError(f"conv_transpose3d_s2 supports 3x3x3 kernels, got {k.shape[:3]}")
    if impl == "lax":
        return _conv_transpose3d_lax(x, k)
    if impl == "onednn" and _onednn_dtype_ok(x, k):
        return onednn.conv_transpose_s2(x, k)
    return _conv_transpose3d_phase(x, k)


class Conv3D(nn.Module):
    """3-D convolution (kernel 1 or 3, stride 1 or 2) or x2 transposed convolution."""

    features: int
    kernel_size: int = 3
    strides: int = 1
    transpose: bool = False
    use_bias: bool = False
    impl: str = "auto"
    kernel_init: Callable = he_fan_out
    dtype: Any = jnp.float32  # compute dtype (the kernel is stored in float32)

    @nn.compact
    def __call__(self, x):
        impl = resolve_impl(self.impl)
        ks = self.kernel_size
        cin = x.shape[-1]
        kernel = self.param("kernel", self.kernel_init, (ks, ks, ks, cin, self.features))
        x, kernel = x.astype(self.dtype), kernel.astype(self.dtype)
        if self.transpose:
            if ks != 3 or self.strides != 2:
                raise ValueError("transposed Conv3D supports kernel 3, stride 2 only")
            y = conv_transpose3d_s2(x, kernel, impl)
        elif ks == 1:
            if self.strides != 1:
                raise ValueError("1x1x1 Conv3D supports stride 1 only")
            y = jnp.einsum("bdhwc,co->bdhwo", x, kernel[0, 0, 0], precision=lax.Precision.HIGHEST)
        elif self.strides == 1:
            y = conv3d_s1(x, kernel, impl)
        elif self.strides == 2:
            y = conv3d_s2(x, kernel, impl)
        else:
            raise ValueError(f"Conv3D strides must be 1 or 2, got {self.strides}")
        if self.use_bias:
            y = y + self.param("bias", nn.initializers.zeros, (self.features,)).astype(y.dtype)
        return y


NORMS = ("batch", "group")


def _row_fold(n: int) -> int:
    """The k that `sum_rows` folds into the columns: the largest power of two <= 64
    dividing n."""
    k = 1
    while k < 64 and n % (2 * k) == 0:
        k *= 2
    return k


def sum_rows(*xs: jax.Array) -> tuple:
    """Per-channel sums over every axis but the last, of arrays [B, ..., C] of one shape.

    Computed as a sum over the rows of a [B, R / k, k C] view and a fold of the k column
    blocks (`sum_rows_per_example`), then over the batch: XLA:CPU otherwise rewrites a
    reduction of millions of rows into reduce-window passes that ran at ~1 GB/s (40 ms per
    BatchNorm statistic of the finest volume, 1.9 s of a full-config training step). The
    batch axis stays its own axis, so a batch sharded over devices is reduced without
    resharding.
    """
    return tuple(s.sum(0) for s in sum_rows_per_example(*xs))


@functools.partial(jax.custom_vjp, nondiff_argnums=(3,))
def batch_norm_train(x, scale, bias, epsilon):
    """Batch-statistics BatchNorm of float32 x [B, ..., C] -> (y, mean, var).

    mean and var are the biased batch statistics (E[x^2] - E[x]^2, clipped at 0, as Flax's
    default); y = (x - mean) / sqrt(var + eps) * scale + bias. Hand-written VJP:
      d bias = sum g;  d scale = sum g x_hat;  dx = scale r / M (M g - d bias - x_hat d scale)
    (one pass for the two sums, one for dx), where autodiff of the statistics costs several
    passes over x. mean and var feed only the running averages, which are not differentiated:
    their cotangents are ignored.
    """
    return _bn_forward(x, scale, bias, epsilon)[0]


def _bn_forward(x, scale, bias, epsilon):
    n = x.size // x.shape[-1]
    s1, s2 = sum_rows(x, x * x)
    mean = s1 / n
    var = jnp.maximum(s2 / n - mean * mean, 0.0)
    r = lax.rsqrt(var + epsilon)
    y = (x - mean) * (r * scale) + bias
    return (y, mean, var), (x, mean, r, scale)


def _bn_fwd(x, scale, bias, epsilon):
    out, res = _bn_forward(x, scale, bias, epsilon)
    return out, res


def _bn_bwd(epsilon, res, cts):
    x, mean, r, scale = res
    g = cts[0]
    n = x.size // x.shape[-1]
    xhat = (x - mean) * r
    dbias, dscale = sum_rows(g, g * xhat)
    dx = (scale * r / n) * (n * g - dbias - xhat * dscale)
    return dx, dscale, dbias


batch_norm_train.defvjp(_bn_fwd, _bn_bwd)


class _BatchNormF32(nn.Module):
    """BatchNorm (PyTorch momentum 0.1) computed in float32, returned in x's dtype.

    The variables of Flax's nn.BatchNorm (params scale / bias, batch_stats mean / var), so
    checkpoints are interchangeable; training uses `batch_norm_train`.
    """

    use_running_average: bool
    momentum: float = 0.9
    epsilon: float = 1e-5

    @nn.compact
    def __call__(self, x):
        C = x.shape[-1]
        scale = self.param("scale", nn.initializers.ones, (C,), jnp.float32)
        bias = self.param("bias", nn.initializers.zeros, (C,), jnp.float32)
        ra_mean = self.variable("batch_stats", "mean", lambda: jnp.zeros((C,), jnp.float32))
        ra_var = self.variable("batch_stats", "var", lambda: jnp.ones((C,), jnp.float32))
        xf = x.astype(jnp.float32)
        if self.use_running_average:
            y = (xf - ra_mean.value) * (lax.rsqrt(ra_var.value + self.epsilon) * scale) + bias
        else:
            if _static_shape(x):
                y, mean, var = batch_norm_train(xf, scale, bias, self.epsilon)
            else:  # symbolic sizes (jax.export): the plain equations
                axes = tuple(range(x.ndim - 1))
                mean = jnp.mean(xf, axis=axes)
                var = jnp.maximum(jnp.mean(jnp.square(xf), axis=axes) - mean * mean, 0.0)
                y = (xf - mean) * (lax.rsqrt(var + self.epsilon) * scale) + bias
            if not self.is_initializing():
                m = self.momentum
                ra_mean.value = m * ra_mean.value + (1 - m) * mean
                ra_var.value = m * ra_var.value + (1 - m) * var
        return y.astype(x.dtype)


def sum_rows_per_example(*xs: jax.Array) -> tuple:
    """Per-example, per-channel sums over the middle axes of arrays [B, ..., C]: [B, C],
    as sums over the rows of a [B, R / k, k C] view and a fold of the k column blocks."""
    B, C = xs[0].shape[0], xs[0].shape[-1]  # B may be a symbolic (exported) batch size
    R = int(np.prod(xs[0].shape[1:-1]))
    k = _row_fold(R)
    return tuple(jnp.sum(x.reshape(B, R // k, k * C), axis=1).reshape(B, k, C).sum(1)
                 for x in xs)


def _per_group(s, groups):
    """[B, C] -> [B, C]: each channel's entry replaced by the sum over its group."""
    B, C = s.shape
    g = s.reshape(B, groups, C // groups).sum(-1, keepdims=True)
    return jnp.broadcast_to(g, (B, groups, C // groups)).reshape(B, C)


def _bcast(v, x):
    """[B, C] -> broadcastable against x [B, ..., C]."""
    return v.reshape((v.shape[0],) + (1,) * (x.ndim - 2) + (v.shape[1],))


@functools.partial(jax.custom_vjp, nondiff_argnums=(3, 4))
def group_norm(x, scale, bias, groups, epsilon):
    """GroupNorm of float32 x [B, ..., C] over (all middle axes, the channels of a group),
    two-pass variance: y = (x - mean) / sqrt(var + eps) * scale + bias.

    Hand-written VJP, with per-(example, channel) sums sg = sum g and sgx = sum g x_hat (one
    pass) and their group sums A, B' weighted by scale:
      d bias = sum_b sg;  d scale = sum_b sgx;  dx = r (g scale - (A + x_hat B') / n)
    where n counts the elements of a group.
    """
    return _gn_forward(x, scale, bias, groups, epsilon)[0]


def _group_size(x, groups) -> int:
    """Elements per (example, group): concrete even when the batch size is symbolic."""
    return int(np.prod(x.shape[1:-1])) * (x.shape[-1] // groups)


def _gn_forward(x, scale, bias, groups, epsilon):
    n = _group_size(x, groups)
    (s1,) = sum_rows_per_example(x)
    mean = _bcast(_per_group(s1, groups) / n, x)
    d = x - mean
    (s2,) = sum_rows_per_example(d * d)
    r = _bcast(lax.rsqrt(_per_group(s2, groups) / n + epsilon), x)
    y = d * r * scale + bias
    return y, (x, mean, r, scale)


def _gn_fwd(x, scale, bias, groups, epsilon):
    return _gn_forward(x, scale, bias, groups, epsilon)


def _gn_bwd(groups, epsilon, res, g):
    x, mean, r, scale = res
    n = _group_size(x, groups)
    xhat = (x - mean) * r
    sg, sgx = sum_rows_per_example(g, g * xhat)
    a = _bcast(_per_group(sg * scale, groups), x)
    b = _bcast(_per_group(sgx * scale, groups), x)
    dx = r * (g * scale - (a + xhat * b) / n)
    return dx, sgx.sum(0), sg.sum(0)


group_norm.defvjp(_gn_fwd, _gn_bwd)


class _GroupNormF32(nn.Module):
    """GroupNorm computed in float32 (two-pass variance: E[x^2] - E[x]^2 loses the digits a
    1-vs-2-device check needs), returned in x's dtype. The variables of Flax's nn.GroupNorm
    (params scale / bias); computed by `group_norm`."""

    num_groups: int
    epsilon: float = 1e-5

    @nn.compact
    def __call__(self, x):
        C = x.shape[-1]
        if C % self.num_groups:
            raise ValueError(f"{C} channels do not split into {self.num_groups} groups")
        scale = self.param("scale", nn.initializers.ones, (C,), jnp.float32)
        bias = self.param("bias", nn.initializers.zeros, (C,), jnp.float32)
        xf = x.astype(jnp.float32)
        if _static_shape(x, batch=False):
            y = group_norm(xf, scale, bias, self.num_groups, self.epsilon)
        else:  # symbolic H / W (jax.export of an any-size predict): the plain equations
            G = self.num_groups
            xr = xf.reshape(x.shape[0], -1, G, C // G)
            mean = jnp.mean(xr, axis=(1, 3), keepdims=True)
            var = jnp.mean(jnp.square(xr - mean), axis=(1, 3), keepdims=True)
            y = ((xr - mean) * lax.rsqrt(var + self.epsilon)).reshape(x.shape) * scale + bias
        return y.astype(x.dtype)


def _static_shape(x, batch: bool = True) -> bool:
    """Whether the dimensions (all, or all but the batch) are Python ints, not jax.export
    symbolic dimensions."""
    return all(isinstance(d, int) for d in x.shape[(0 if batch else 1):])


def group_count(channels: int) -> int:
    """GroupNorm groups for a width: up to 8, each group at least 4 channels wide."""
    for g in (8, 4, 2):
        if channels % g == 0 and channels // g >= 4:
            return g
    return 1


class Norm(nn.Module):
    """The stereo part's normalisation: "batch" (GwcNet's, the paper's default) or "group".

    GroupNorm is for tiny batches (the CPU recipe's batch 2): its statistics are the same in
    training and evaluation, where BatchNorm's running averages of a 16-value bottleneck
    are not. Parameters are named like BatchNorm's (scale, bias) under the same module name.
    """

    kind: str = "batch"
    # Recompute the normalisation in the backward pass: autodiff otherwise keeps its float32
    # temporaries (x - mean, its square), two to four times the bytes of a bfloat16 x.
    remat: bool = False

    @nn.compact
    def __call__(self, x, train: bool):
        # Float32 island: statistics, running averages and the normalisation itself are
        # float32 whatever x is (a bfloat16 mean of 10^4 values keeps ~3 digits); the
        # output returns to x's dtype.
        if self.kind == "batch":
            cls = nn.remat(_BatchNormF32) if self.remat else _BatchNormF32
            return cls(not train, name="bn")(x)
        if self.kind == "group":
            cls = nn.remat(_GroupNormF32) if self.remat else _GroupNormF32
            return cls(group_count(x.shape[-1]), name="gn")(x)
        raise ValueError(f"model.norm must be one of {NORMS}, got {self.kind!r}")


class ConvBN3D(nn.Module):
    """Conv3D without bias, BatchNorm, optional ReLU."""

    features: int
    kernel_size: int = 3
    strides: int = 1
    transpose: bool = False
    relu: bool = True
    impl: str = "auto"
    norm: str = "batch"
    dtype: Any = jnp.float32
    remat: bool = False  # rematerialise the normalisation (see Norm)

    @nn.compact
    def __call__(self, x, train: bool):
        x = Conv3D(self.features, self.kernel_size, self.strides, self.transpose, impl=self.impl,
                   dtype=self.dtype, name="conv")(x)
        x = Norm(self.norm, self.remat, name="norm")(x, train)
        return nn.relu(x) if self.relu else x


class ConvBN2D(nn.Module):
    """Conv2D without bias (He fan-out init), BatchNorm, optional ReLU."""

    features: int
    kernel_size: int = 3
    strides: int = 1
    dilation: int = 1
    relu: bool = True
    norm: str = "batch"
    dtype: Any = jnp.float32
    remat: bool = False  # rematerialise the normalisation (see Norm)
    conv2d_impl: str = "auto"  # conv2d_fn

    @nn.compact
    def __call__(self, x, train: bool):
        pad = self.dilation * (self.kernel_size // 2)
        x = nn.Conv(self.features, (self.kernel_size,) * 2, strides=self.strides,
                    padding=((pad, pad), (pad, pad)), kernel_dilation=self.dilation,
                    use_bias=False, kernel_init=he_fan_out, dtype=self.dtype,
                    conv_general_dilated=conv2d_fn(self.conv2d_impl), name="conv")(x)
        x = Norm(self.norm, self.remat, name="norm")(x, train)
        return nn.relu(x) if self.relu else x


class BasicBlock(nn.Module):
    """GwcNet's BasicBlock: ConvBN+ReLU, ConvBN, plus the (projected) input; no final ReLU."""

    features: int
    strides: int = 1
    dilation: int = 1
    norm: str = "batch"
    dtype: Any = jnp.float32
    remat: bool = False
    conv2d_impl: str = "auto"

    @nn.compact
    def __call__(self, x, train: bool):
        n, dt, rm = self.norm, self.dtype, self.remat
        y = ConvBN2D(self.features, 3, self.strides, self.dilation, relu=True, norm=n, dtype=dt,
                     remat=rm, conv2d_impl=self.conv2d_impl, name="conv1")(x, train)
        y = ConvBN2D(self.features, 3, 1, self.dilation, relu=False, norm=n, dtype=dt,
                     remat=rm, conv2d_impl=self.conv2d_impl, name="conv2")(y, train)
        if self.strides != 1 or x.shape[-1] != self.features:
            x = ConvBN2D(self.features, 1, self.strides, relu=False, norm=n, dtype=dt,
                         remat=rm, conv2d_impl=self.conv2d_impl, name="downsample")(x, train)
        return x + y

