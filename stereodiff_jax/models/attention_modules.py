"""The attention modules the paper compares SAP with (Table "attention mechanisms"), NHWC.

Each maps the same input F [B, h, w, C] (layer4 of the left image) to S [B, h, w, C], so
`model.attention` swaps one for another and nothing else in the network changes. Written
from each paper's equations:

SE (Hu et al. 2018, squeeze-and-excitation):
    z = mean_{h,w} F;  s = sigmoid(W2 relu(W1 z));  S = s * F
CBAM (Woo et al. 2018, channel then spatial attention):
    M_c = sigmoid(MLP(mean_{h,w} F) + MLP(max_{h,w} F))   (one shared MLP)
    F' = M_c * F;  M_s = sigmoid(conv7x7([mean_c F'; max_c F']));  S = M_s * F'
GC block (Cao et al. 2019, global context):
    a = softmax_n(W_k F);  c = sum_n a_n F_n;  S = F + W_v2 relu(LN(W_v1 c))
Non-local (Wang et al. 2018, embedded Gaussian):
    f = softmax_m(theta(F)_n . phi(F)_m);  y_n = sum_m f_nm g(F)_m;  S = F + W_z y
    (theta, phi, g: 1x1 convs to C / 2; W_z zero-initialised, so the block starts as the
    identity, as the paper's zero-initialised BN does)

The bottleneck ratio of SE, CBAM and GC is r = 16 (each paper's default), at least 4
channels. Softmaxes and the sums they weight are float32 islands, as in SAP.
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

REDUCTION = 16
ATTENTIONS = ("sap", "none", "se", "cbam", "gc", "nonlocal")


def _hidden(c: int) -> int:
    return max(c // REDUCTION, 4)


class SE(nn.Module):
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, f):
        C = f.shape[-1]
        z = jnp.mean(f.astype(jnp.float32), axis=(1, 2))
        s = nn.Dense(_hidden(C), dtype=self.dtype, name="fc1")(z)
        s = nn.sigmoid(nn.Dense(C, dtype=self.dtype, name="fc2")(nn.relu(s)).astype(jnp.float32))
        return (f * s[:, None, None, :]).astype(self.dtype)


class CBAM(nn.Module):
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, f):
        C = f.shape[-1]
        fc1 = nn.Dense(_hidden(C), dtype=self.dtype, name="fc1")
        fc2 = nn.Dense(C, dtype=self.dtype, name="fc2")
        mlp = lambda v: fc2(nn.relu(fc1(v))).astype(jnp.float32)  # noqa: E731
        f32 = f.astype(jnp.float32)
        mc = nn.sigmoid(mlp(jnp.mean(f32, axis=(1, 2))) + mlp(jnp.max(f32, axis=(1, 2))))
        f1 = f32 * mc[:, None, None, :]
        pooled = jnp.stack([jnp.mean(f1, axis=-1), jnp.max(f1, axis=-1)], axis=-1)
        ms = nn.sigmoid(nn.Conv(1, (7, 7), padding="SAME", dtype=self.dtype, name="spatial")(
            pooled.astype(self.dtype)).astype(jnp.float32))
        return (f1 * ms).astype(self.dtype)


class GCBlock(nn.Module):
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, f):
        B, h, w, C = f.shape
        logits = nn.Conv(1, (1, 1), dtype=self.dtype, name="key")(f).astype(jnp.float32)
        a = jax.nn.softmax(logits.reshape(B, h * w), axis=1)
        ctx = jnp.einsum("bnc,bn->bc", f.astype(jnp.float32).reshape(B, h * w, C), a)
        t = nn.Dense(_hidden(C), dtype=self.dtype, name="transform1")(ctx)
        t = nn.relu(nn.LayerNorm(name="ln")(t.astype(jnp.float32)))
        t = nn.Dense(C, dtype=self.dtype, name="transform2")(t)
        return (f + t[:, None, None, :].astype(f.dtype)).astype(self.dtype)


class NonLocal(nn.Module):
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, f):
        B, h, w, C = f.shape
        ci = max(C // 2, 1)
        conv = lambda name: nn.Conv(ci, (1, 1), dtype=self.dtype, name=name)  # noqa: E731
        theta = conv("theta")(f).astype(jnp.float32).reshape(B, h * w, ci)
        phi = conv("phi")(f).astype(jnp.float32).reshape(B, h * w, ci)
        g = conv("g")(f).astype(jnp.float32).reshape(B, h * w, ci)
        att = jax.nn.softmax(jnp.einsum("bnc,bmc->bnm", theta, phi), axis=-1)
        y = jnp.einsum("bnm,bmc->bnc", att, g).reshape(B, h, w, ci)
        z = nn.Conv(C, (1, 1), kernel_init=nn.initializers.zeros, dtype=self.dtype,
                    name="out")(y.astype(self.dtype))
        return (f + z).astype(self.dtype)


def make_attention(kind: str, dtype) -> nn.Module | None:
    """The module for `model.attention` other than "sap" (built by the model itself) and
    "none" (S = F); the model names it "attention" in the variable tree."""
    cls = {"se": SE, "cbam": CBAM, "gc": GCBlock, "nonlocal": NonLocal}.get(kind)
    if cls is None:
        raise ValueError(f"attention must be one of {ATTENTIONS}, got {kind!r}")
    return cls(dtype=dtype)
