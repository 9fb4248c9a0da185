"""Saliency Attention Perception (SAP), exactly as the paper's equations (NHWC).

With F [B, h, w, C] and N = h w, four parallel 1x1 convs give F_s1, F_s2, F_c1 ([B, h, w, C])
and F_c2 ([B, h, w, 1]).

SSB:  p = spatial mean of F_s1                          [B, C]   (R1(P_avg(F_s1)), 1 x C)
      A = softmax over the N positions of F_s2, per channel [B, N, C] (S(R2(F_s2)), C x HW)
      o_s[n] = sum_c p_c A[n, c]                          [B, N]   (1 x C times C x HW)
      O_s = o_s broadcast over channels                   [B, h, w, C] (xi_e)
CSB:  w = softmax over the N positions of F_c2            [B, N]
      o_c = sum_n F_c1[n, :] w[n]                         [B, C]   (C x HW times HW x 1)
      O_c = o_c broadcast over positions                  [B, h, w, C]
S = Conv3x3(O_s + O_c) + F.

`scale_by_n` multiplies o_s by N (not in the paper; architecture.md 1.7): without it o_s
is an average of magnitude sum_c p_c / N, which shrinks 3.75x from a 256 x 512 training
crop to a 384 x 1280 KITTI image. `use_ssb` / `use_csb` switch the blocks off for the
paper's Table 2 ablation.
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp


class SAP(nn.Module):
    channels: int
    scale_by_n: bool = True
    use_ssb: bool = True
    use_csb: bool = True
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, f):
        B, h, w, C = f.shape
        if C != self.channels:
            raise ValueError(f"SAP expects {self.channels} channels, got feature shape {f.shape}")
        n = h * w
        dt = self.dtype
        f = f.astype(dt)
        fused = jnp.zeros(f.shape, jnp.float32)
        # Float32 island: the softmaxes over the N positions and the sums they weight (each
        # weight is ~1/N, below bfloat16's resolution next to 1 for N in the thousands).
        if self.use_ssb:
            fs1 = nn.Conv(C, (1, 1), dtype=dt, name="s1")(f).astype(jnp.float32)
            fs2 = nn.Conv(C, (1, 1), dtype=dt, name="s2")(f).astype(jnp.float32)
            p = jnp.mean(fs1, axis=(1, 2))  # [B, C]
            a = jax.nn.softmax(fs2.reshape(B, n, C), axis=1)  # each channel sums to 1 over N
            o_s = jnp.einsum("bc,bnc->bn", p, a)
            if self.scale_by_n:
                o_s = o_s * n
            fused = fused + o_s.reshape(B, h, w, 1)
        if self.use_csb:
            fc1 = nn.Conv(C, (1, 1), dtype=dt, name="c1")(f).astype(jnp.float32)
            fc2 = nn.Conv(1, (1, 1), dtype=dt, name="c2")(f).astype(jnp.float32)
            wts = jax.nn.softmax(fc2.reshape(B, n), axis=1)
            o_c = jnp.einsum("bnc,bn->bc", fc1.reshape(B, n, C), wts)
            fused = fused + o_c[:, None, None, :]
        return nn.Conv(C, (3, 3), padding="SAME", dtype=dt, name="fuse")(fused.astype(dt)) + f
