"""Confidence-guided linear cross-attention `C' = phi_q(Q) (phi_k(K)^T V)` (NHWC).

Q comes from the confidence map, K and V from the saliency map S (architecture.md 1.8,
after efficient attention): Q = 1x1(ReLU(3x3(conf))), K = 1x1(S), V = 1x1(S), split into
heads. phi_q is a softmax over each query's channels (per position and head); phi_k a
softmax over the N positions (per key channel and head). The context phi_k(K)^T V is
[d_k, d_v] per head, so the cost is linear in N. The heads are concatenated, re-projected
with a 1x1 conv, added to S (`residual`, an inferred choice, flag) and projected to the
condition's channel count.
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp


class ConfidenceCrossAttention(nn.Module):
    key_dim: int = 32
    num_heads: int = 4
    out_channels: int = 32
    residual: bool = True
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, s, conf):
        """s [B, h, w, C], conf [B, h, w] -> C' [B, h, w, out_channels]."""
        B, h, w, C = s.shape
        if conf.shape != (B, h, w):
            raise ValueError(f"confidence {conf.shape} must be [B, h, w] = {(B, h, w)}")
        if self.key_dim % self.num_heads or C % self.num_heads:
            raise ValueError(f"key_dim {self.key_dim} and channels {C} must divide into "
                             f"{self.num_heads} heads")
        n, H = h * w, self.num_heads
        dt = self.dtype
        s = s.astype(dt)
        q = nn.relu(nn.Conv(self.key_dim, (3, 3), padding="SAME", dtype=dt, name="q0")(
            conf[..., None].astype(dt)))
        q = nn.Conv(self.key_dim, (1, 1), dtype=dt, name="q1")(q)
        k = nn.Conv(self.key_dim, (1, 1), dtype=dt, name="k")(s)
        v = nn.Conv(C, (1, 1), dtype=dt, name="v")(s)
        # Float32 island: phi_k is a softmax over the N positions and the context sums N
        # products (weights ~1/N); both are cheap next to the convolutions.
        q = q.astype(jnp.float32).reshape(B, n, H, self.key_dim // H)
        k = k.astype(jnp.float32).reshape(B, n, H, self.key_dim // H)
        v = v.astype(jnp.float32).reshape(B, n, H, C // H)
        phi_q = jax.nn.softmax(q, axis=-1)  # over each query row's features
        phi_k = jax.nn.softmax(k, axis=1)  # over positions, per key channel
        ctx = jnp.einsum("bnhk,bnhv->bhkv", phi_k, v)
        out = jnp.einsum("bnhk,bhkv->bnhv", phi_q, ctx).reshape(B, h, w, C).astype(dt)
        y = nn.Conv(C, (1, 1), dtype=dt, name="proj")(out)
        if self.residual:
            y = s + y
        return nn.Conv(self.out_channels, (1, 1), dtype=dt, name="out")(y)
