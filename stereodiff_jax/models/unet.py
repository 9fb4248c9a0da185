"""Conditional diffusion U-Net predicting y0 (SR3 layout, architecture.md 1.11), NHWC.

Input Cat(y^[j] [1 ch], x [condition channels]); a sinusoidal embedding of the integer
schedule index j goes through an MLP and is added (per block, after the first conv) to
every ResBlock. Encoder levels keep every stem / ResBlock / downsample output as a skip;
each decoder level has res_blocks + 1 ResBlocks fed Cat(h, skip). One self-attention at the
bottleneck. The last conv is zero-initialised, so with the residual parameterisation the
refined map starts equal to the initial one.
"""

from __future__ import annotations

import math
from typing import Any, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from stereodiff_jax.models.layers import checkpoint_policy, conv2d_fn


def timestep_embedding(j: jax.Array, dim: int) -> jax.Array:
    """Sinusoidal embedding of integer indices j [N] -> [N, dim] (sin half, cos half)."""
    if dim % 2:
        raise ValueError(f"time embedding dim must be even, got {dim}")
    half = dim // 2
    freqs = jnp.exp(-math.log(10000.0) * jnp.arange(half, dtype=jnp.float32) / half)
    args = j.astype(jnp.float32)[:, None] * freqs[None, :]
    return jnp.concatenate([jnp.sin(args), jnp.cos(args)], axis=-1)


class ResBlock(nn.Module):
    channels: int
    groups: int
    dtype: Any = jnp.float32
    conv2d_impl: str = "auto"  # layers.conv2d_fn

    @nn.compact
    def __call__(self, x, emb):
        dt, cf = self.dtype, conv2d_fn(self.conv2d_impl)
        # GroupNorm computes its statistics in float32 whatever dt is (Flax's _compute_stats).
        h = nn.Conv(self.channels, (3, 3), padding="SAME", dtype=dt, conv_general_dilated=cf,
                    name="conv1")(
            nn.swish(nn.GroupNorm(self.groups, dtype=dt, name="norm1")(x)))
        h = h + nn.Dense(self.channels, dtype=dt, name="emb")(nn.swish(emb))[:, None, None, :]
        h = nn.Conv(self.channels, (3, 3), padding="SAME", dtype=dt, conv_general_dilated=cf,
                    name="conv2")(
            nn.swish(nn.GroupNorm(self.groups, dtype=dt, name="norm2")(h)))
        if x.shape[-1] != self.channels:
            x = nn.Conv(self.channels, (1, 1), dtype=dt, conv_general_dilated=cf, name="skip")(x)
        return x + h


class SelfAttention(nn.Module):
    """One-head softmax attention over all tokens, with a residual."""

    groups: int
    dtype: Any = jnp.float32
    conv2d_impl: str = "auto"

    @nn.compact
    def __call__(self, x):
        B, H, W, C = x.shape
        dt, cf = self.dtype, conv2d_fn(self.conv2d_impl)
        h = nn.GroupNorm(self.groups, dtype=dt, name="norm")(x)
        qkv = nn.Conv(3 * C, (1, 1), dtype=dt, conv_general_dilated=cf, name="qkv")(h)
        qkv = qkv.reshape(B, H * W, 3, C)
        q, k, v = qkv[:, :, 0], qkv[:, :, 1], qkv[:, :, 2]
        # Float32 island: the logits and their softmax over all tokens.
        logits = jnp.einsum("bqc,bkc->bqk", q, k, preferred_element_type=jnp.float32)
        att = jax.nn.softmax(logits / math.sqrt(C), axis=-1)
        out = jnp.einsum("bqk,bkc->bqc", att.astype(dt), v).reshape(B, H, W, C)
        return x + nn.Conv(C, (1, 1), dtype=dt, conv_general_dilated=cf, name="proj")(out)


class ConditionalUNet(nn.Module):
    """(y [N, h, w], j [N] int, cond [N, h, w, Cc]) -> U-Net output [N, h, w]."""

    base_channels: int = 32
    channel_mults: Sequence[int] = (1, 2, 4, 8)
    res_blocks: int = 2
    groups: int = 16
    time_dim: int = 32
    time_hidden: int = 128
    remat: bool = False
    dtype: Any = jnp.float32
    remat_policy: str = "nothing"
    conv2d_impl: str = "auto"  # layers.conv2d_fn: XLA's 2-D convs or oneDNN's

    @nn.compact
    def __call__(self, y, j, cond):
        N, h, w = y.shape
        levels = len(self.channel_mults)
        factor = 2 ** (levels - 1)
        if h % factor or w % factor:
            raise ValueError(f"U-Net input {h} x {w} must be divisible by {factor} "
                             f"(pad with geometry.pad_to_multiple)")
        if j.shape != (N,):
            raise ValueError(f"j must have shape ({N},), got {j.shape}")
        dt, cf = self.dtype, conv2d_fn(self.conv2d_impl)
        # The schedule index's embedding is computed in float32 (sin of j up to 999 needs the
        # digits), then the MLP runs in the compute dtype.
        emb = timestep_embedding(j, self.time_dim)
        emb = nn.Dense(self.time_hidden, dtype=dt, name="time0")(emb)
        emb = nn.Dense(self.time_hidden, dtype=dt, name="time1")(nn.swish(emb))
        block = (nn.remat(ResBlock, policy=checkpoint_policy(self.remat_policy))
                 if self.remat else ResBlock)

        x = jnp.concatenate([y[..., None].astype(dt), cond.astype(dt)], axis=-1)
        hcur = nn.Conv(self.base_channels, (3, 3), padding="SAME", dtype=dt,
                       conv_general_dilated=cf, name="stem")(x)
        skips = [hcur]
        for li, mult in enumerate(self.channel_mults):
            ch = self.base_channels * mult
            for bi in range(self.res_blocks):
                hcur = block(ch, self.groups, dt, self.conv2d_impl,
                             name=f"down{li}_{bi}")(hcur, emb)
                skips.append(hcur)
            if li != levels - 1:
                hcur = nn.Conv(hcur.shape[-1], (3, 3), strides=2, padding=((1, 1), (1, 1)),
                               dtype=dt, conv_general_dilated=cf, name=f"downsample{li}")(hcur)
                skips.append(hcur)
        ch = hcur.shape[-1]
        hcur = block(ch, self.groups, dt, self.conv2d_impl, name="mid0")(hcur, emb)
        hcur = SelfAttention(self.groups, dt, self.conv2d_impl, name="mid_attn")(hcur)
        hcur = block(ch, self.groups, dt, self.conv2d_impl, name="mid1")(hcur, emb)
        for li in reversed(range(levels)):
            ch = self.base_channels * self.channel_mults[li]
            for bi in range(self.res_blocks + 1):
                hcur = block(ch, self.groups, dt, self.conv2d_impl, name=f"up{li}_{bi}")(
                    jnp.concatenate([hcur, skips.pop()], axis=-1), emb)
            if li != 0:
                n_, hh, ww, cc = hcur.shape
                hcur = jax.image.resize(hcur, (n_, 2 * hh, 2 * ww, cc), method="nearest")
                hcur = nn.Conv(cc, (3, 3), padding="SAME", dtype=dt, conv_general_dilated=cf,
                               name=f"upsample{li}")(hcur)
        hcur = nn.swish(nn.GroupNorm(self.groups, dtype=dt, name="out_norm")(hcur))
        # Float32 island: the one-channel output is y0_hat, the sampler's float32 state.
        out = nn.Conv(1, (3, 3), padding="SAME", kernel_init=nn.initializers.zeros,
                      dtype=jnp.float32, conv_general_dilated=cf, name="out")(hcur)
        return out[..., 0]
