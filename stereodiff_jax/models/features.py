"""Shared-weight feature extractor: GwcNet-gc's `feature_extraction` layout (NHWC).

stem: ConvBN 3x3 s2 +R, ConvBN 3x3 +R, ConvBN 3x3 +R            -> H/2
layer1..4: BasicBlocks (layer2 stride 2, layer4 dilation 2)     -> H/4
gwc feature g = Cat(l2, l3, l4); concat feature c = 1x1(ConvBN 3x3 +R (g)), no bias/BN.
"""

from __future__ import annotations

from typing import Any, Sequence

import flax.linen as nn
import jax.numpy as jnp

from stereodiff_jax.models.layers import BasicBlock, ConvBN2D, conv2d_fn, he_fan_out


class FeatureExtractor(nn.Module):
    """Returns (g [B, H/4, W/4, c2 + c3 + c4], c [B, H/4, W/4, concat], l4 [B, H/4, W/4, c4])."""

    stem_channels: int = 32
    channels: Sequence[int] = (32, 64, 128, 128)
    blocks: Sequence[int] = (3, 16, 3, 3)
    concat_channels: int = 12
    concat_hidden: int = 128
    norm: str = "batch"
    dtype: Any = jnp.float32
    remat: bool = False  # rematerialise the normalisations
    conv2d_impl: str = "auto"  # layers.conv2d_fn

    @nn.compact
    def __call__(self, x, train: bool):
        s = self.stem_channels
        n, dt, rm, ci = self.norm, self.dtype, self.remat, self.conv2d_impl
        x = x.astype(dt)
        x = ConvBN2D(s, 3, 2, norm=n, dtype=dt, remat=rm, conv2d_impl=ci, name="stem0")(x, train)
        x = ConvBN2D(s, 3, 1, norm=n, dtype=dt, remat=rm, conv2d_impl=ci, name="stem1")(x, train)
        x = ConvBN2D(s, 3, 1, norm=n, dtype=dt, remat=rm, conv2d_impl=ci, name="stem2")(x, train)
        outs = []
        strides = (1, 2, 1, 1)
        dilations = (1, 1, 1, 2)
        for li, (ch, nb, st, dil) in enumerate(zip(self.channels, self.blocks, strides, dilations)):
            for bi in range(nb):
                x = BasicBlock(ch, st if bi == 0 else 1, dil, n, dt, rm, ci,
                               name=f"layer{li + 1}_{bi}")(x, train)
            outs.append(x)
        l2, l3, l4 = outs[1], outs[2], outs[3]
        g = jnp.concatenate([l2, l3, l4], axis=-1)
        c = ConvBN2D(self.concat_hidden, 3, 1, norm=n, dtype=dt, remat=rm, conv2d_impl=ci,
                     name="concat0")(g, train)
        c = nn.Conv(self.concat_channels, (1, 1), use_bias=False, kernel_init=he_fan_out,
                    dtype=dt, conv_general_dilated=conv2d_fn(ci), name="concat1")(c)
        return g, c, l4
