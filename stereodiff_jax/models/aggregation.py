"""Coarse-to-fine 3-D regularisation `C_i^A = Gamma_i{ up(C_{i-1}^A) (+) C_i }`.

Gamma_i follows GwcNet's dres0 / dres1 / hourglass / classifier with one hourglass per
scale (architecture.md 1.5). What passes between scales is the 32-channel hourglass output
(before the 1-channel head), upsampled trilinearly x2 in D, H and W.
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from stereodiff_jax.models.layers import Conv3D, ConvBN3D, Norm, checkpoint_policy


class Hourglass(nn.Module):
    """GwcNet hourglass: two stride-2 stages down, two transposed convs up, 1x1 redirects."""

    channels: int
    impl: str = "auto"
    norm: str = "batch"
    dtype: Any = jnp.float32
    remat: bool = False  # rematerialise the normalisations (the whole block: Gamma.remat)

    @nn.compact
    def __call__(self, x, train: bool):
        c = self.channels
        n, dt, im, rm = self.norm, self.dtype, self.impl, self.remat
        a = ConvBN3D(2 * c, 3, 2, impl=im, norm=n, dtype=dt, remat=rm, name="conv1")(x, train)
        b = ConvBN3D(2 * c, 3, 1, impl=im, norm=n, dtype=dt, remat=rm, name="conv2")(a, train)
        d = ConvBN3D(4 * c, 3, 2, impl=im, norm=n, dtype=dt, remat=rm, name="conv3")(b, train)
        e = ConvBN3D(4 * c, 3, 1, impl=im, norm=n, dtype=dt, remat=rm, name="conv4")(d, train)
        up1 = Conv3D(2 * c, 3, 2, transpose=True, impl=im, dtype=dt, name="conv5")(e)
        f = nn.relu(Norm(n, rm, name="conv5_norm")(up1, train)
                    + ConvBN3D(2 * c, 1, relu=False, impl=im, norm=n, dtype=dt, remat=rm,
                               name="redir2")(b, train))
        up2 = Conv3D(c, 3, 2, transpose=True, impl=im, dtype=dt, name="conv6")(f)
        return nn.relu(Norm(n, rm, name="conv6_norm")(up2, train)
                       + ConvBN3D(c, 1, relu=False, impl=im, norm=n, dtype=dt, remat=rm,
                                  name="redir1")(x, train))


class Gamma(nn.Module):
    """One scale's regulariser: volume [B, D, H, W, Cin] -> (C^A [B, D, H, W, c], cost [B, D, H, W])."""

    channels: int = 32
    impl: str = "auto"
    remat: bool = False
    norm: str = "batch"
    dtype: Any = jnp.float32
    remat_policy: str = "nothing"

    @nn.compact
    def __call__(self, vol, train: bool):
        c = self.channels
        n, dt, im, rm = self.norm, self.dtype, self.impl, self.remat
        x = ConvBN3D(c, impl=im, norm=n, dtype=dt, remat=rm, name="pre0_0")(vol, train)
        x = ConvBN3D(c, impl=im, norm=n, dtype=dt, remat=rm, name="pre0_1")(x, train)
        y = ConvBN3D(c, impl=im, norm=n, dtype=dt, remat=rm, name="pre1_0")(x, train)
        x = x + ConvBN3D(c, relu=False, impl=im, norm=n, dtype=dt, remat=rm,
                         name="pre1_1")(y, train)
        hg_cls = (nn.remat(Hourglass, static_argnums=(2,),
                           policy=checkpoint_policy(self.remat_policy))
                  if self.remat else Hourglass)
        feat = hg_cls(c, im, n, dt, rm, name="hourglass")(x, train)
        h = ConvBN3D(c, impl=im, norm=n, dtype=dt, remat=rm, name="head0")(feat, train)
        # Float32 island: the one-channel cost head (cheap: 1/c of a layer's FLOPs) feeds the
        # softmax / soft-argmin, where a logit error of 0.4 % (bfloat16) moves probabilities.
        cost = Conv3D(1, 3, impl=im, dtype=jnp.float32, name="head1")(h)[..., 0]
        return feat, cost


def upsample_volume(v: jax.Array) -> jax.Array:
    """Trilinear x2 in D, H and W of [B, D, H, W, C]."""
    B, D, H, W, C = v.shape
    return jax.image.resize(v, (B, 2 * D, 2 * H, 2 * W, C), method="trilinear")


def coarse_to_fine(gammas, volumes, train: bool):
    """Runs the Gamma chain over volumes ordered coarse to fine; returns the costs, same order."""
    prev = None
    costs = []
    for gamma, vol in zip(gammas, volumes):
        x = vol if prev is None else jnp.concatenate([upsample_volume(prev), vol], axis=-1)
        prev, cost = gamma(x, train)
        costs.append(cost)
    return costs
