"""A fine stage at half resolution (ours, not the paper's; `model.fine_stage`).

The paper's finest cost volume is at H/4: on a smooth, weakly textured plane such as a road
the initial map's error varies from row to row by twice SGBM's, which matches at the stored
resolution (docs/kitti.md). This stage adds one step at H/2 on the finest initial map,
before the condition is built, so the refinement trains on (and is given) its output:

    d      the finest initial map at H/2, in H/2 pixels (bilinear from H/4, values x 2)
    c_o    cos(f_L(x), f_R(x - d - o)) for the offsets o = -r, -r + s, ..., r (H/2 px),
           f the extractor's layer1 features (H/2), f_R sampled linearly along the row
    r      a small dilated CNN on Cat(c_o, f_L), its last conv zero-initialised
    D'     D + 2 up(r): the finest initial map D (bilinear from H/4 to full resolution, as
           without the stage) plus the residual, itself bilinear from H/2 (values x 2);
           the guided cue gets the same residual

The residual is added at full resolution rather than to d, so that the stage with r = 0 is
exactly the map without it (bilinear H/4 -> H/2 -> H is not bilinear H/4 -> H). The
sampling positions are behind stop_gradient (RAFT's practice between updates): the map's
gradient reaches the H/4 volume through D' = D + 2 up(r)'s identity, as it did before the
stage. With the last conv at zero the stage starts as the identity, so weights trained
without it load unchanged (`train.init_fresh = ("fine",)`) and predict what they did.
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp


def fine_offsets(radius: float, step: float) -> jax.Array:
    """The correlation's offsets in H/2 px: -radius .. radius by step (2 radius / step + 1)."""
    n = int(round(radius / step))
    return jnp.arange(-n, n + 1, dtype=jnp.float32) * step


def sample_row(feat: jax.Array, x: jax.Array) -> tuple[jax.Array, jax.Array]:
    """feat [B, h, w, C] sampled at columns x [B, h, w] (same row), linearly.

    Returns (values [B, h, w, C], valid [B, h, w]): positions outside [0, w - 1] read zero
    and are marked invalid.
    """
    w = feat.shape[2]
    x0 = jnp.floor(x)
    a = (x - x0)[..., None]
    i0 = jnp.clip(x0, 0, w - 1).astype(jnp.int32)[..., None]
    i1 = jnp.clip(x0 + 1, 0, w - 1).astype(jnp.int32)[..., None]
    v = (1.0 - a) * jnp.take_along_axis(feat, i0, axis=2) + a * jnp.take_along_axis(feat, i1, axis=2)
    valid = (x >= 0) & (x <= w - 1)
    return v * valid[..., None], valid


def local_correlation(fl: jax.Array, fr: jax.Array, disp: jax.Array,
                      offsets: jax.Array) -> jax.Array:
    """Cosine similarity of fl [B, h, w, C] with fr sampled at x - disp - o, one channel
    per offset o: [B, h, w, len(offsets)] (zero where the sample falls outside the image)."""
    def unit(f):
        f = f.astype(jnp.float32)
        return f * jax.lax.rsqrt(jnp.sum(f * f, axis=-1, keepdims=True) + 1e-6)

    fl, fr = unit(fl), unit(fr)
    cols = jnp.arange(fl.shape[2], dtype=jnp.float32)[None, None, :]
    out = []
    for o in offsets:
        v, _ = sample_row(fr, cols - disp - o)
        out.append(jnp.sum(fl * v, axis=-1))
    return jnp.stack(out, axis=-1)


class FineStage(nn.Module):
    """(d [B, h, w] in H/2 px, fl, fr [B, h, w, C] layer1 features) -> r [B, h, w] (H/2 px)."""

    radius: float = 2.0
    step: float = 0.5
    channels: int = 32
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, d, fl, fr):
        corr = local_correlation(fl, fr, jax.lax.stop_gradient(d),
                                 fine_offsets(self.radius, self.step))
        x = jnp.concatenate([corr, fl.astype(jnp.float32)], axis=-1).astype(self.dtype)
        for i, dil in enumerate((1, 2, 4, 1)):
            x = nn.leaky_relu(nn.Conv(self.channels, (3, 3), padding="SAME",
                                      kernel_dilation=(dil, dil), dtype=self.dtype,
                                      name=f"conv{i}")(x), 0.1)
        r = nn.Conv(1, (3, 3), padding="SAME", kernel_init=nn.initializers.zeros,
                    dtype=jnp.float32, name="out")(x)[..., 0]
        return r
