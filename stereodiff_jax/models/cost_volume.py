"""Parameter-free cost-volume construction and the average-pooled feature pyramid.

Features are NHWC `[B, H, W, C]`; volumes are NDHWC `[B, D, H, W, C]` with plane d holding
the match between left column w and right column w - d. Where w < d there is no right
pixel and both volumes hold zeros (GwcNet's `build_gwc_volume` / `build_concat_volume`).

The D shifted views of the right feature come from one `vmap` over d of a dynamic slice of
the left-padded right feature, so there is no Python loop over disparities (and XLA sees one
gather instead of D slice ops).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax


def _shifted_right(fr: jax.Array, max_disp: int) -> jax.Array:
    """[B, H, W, C] -> [B, D, H, W, C] with out[:, d, :, w] = fr[:, :, w - d] (0 where w < d)."""
    B, H, W, C = fr.shape
    frp = jnp.pad(fr, ((0, 0), (0, 0), (max_disp - 1, 0), (0, 0)))
    ds = jnp.arange(max_disp)
    shifted = jax.vmap(lambda d: lax.dynamic_slice_in_dim(frp, max_disp - 1 - d, W, axis=2))(ds)
    return jnp.moveaxis(shifted, 0, 1)


def disparity_mask(max_disp: int, width: int, dtype=jnp.float32) -> jax.Array:
    """[D, 1, W, 1] with 1 where w >= d (a right pixel exists), else 0."""
    d = jnp.arange(max_disp)[:, None]
    w = jnp.arange(width)[None, :]
    return (w >= d).astype(dtype)[:, None, :, None]


def gwc_volume(fl: jax.Array, fr: jax.Array, max_disp: int, num_groups: int) -> jax.Array:
    """Group-wise correlation: mean over each group's channels of fl(h, w) * fr(h, w - d).

    Returns [B, D, H, W, G].
    """
    B, H, W, C = fl.shape
    if fr.shape != fl.shape:
        raise ValueError(f"left features {fl.shape} and right features {fr.shape} differ")
    if C % num_groups:
        raise ValueError(f"{C} feature channels do not split into {num_groups} groups")
    sr = _shifted_right(fr, max_disp)  # zero where w < d, so the product is zero there too
    prod = fl[:, None] * sr
    return prod.reshape(B, max_disp, H, W, num_groups, C // num_groups).mean(axis=-1)


def concat_volume(cl: jax.Array, cr: jax.Array, max_disp: int) -> jax.Array:
    """Concatenation volume [cl(h, w), cr(h, w - d)], zero where w < d. Returns [B, D, H, W, 2C]."""
    B, H, W, C = cl.shape
    if cr.shape != cl.shape:
        raise ValueError(f"left features {cl.shape} and right features {cr.shape} differ")
    mask = disparity_mask(max_disp, W, cl.dtype)
    left = jnp.broadcast_to(cl[:, None], (B, max_disp, H, W, C)) * mask
    right = _shifted_right(cr, max_disp)
    return jnp.concatenate([left, right], axis=-1)


def avg_pool(x: jax.Array, factor: int) -> jax.Array:
    """Non-overlapping average pooling (kernel = stride = factor) of [B, H, W, C]."""
    if factor == 1:
        return x
    B, H, W, C = x.shape
    if H % factor or W % factor:
        raise ValueError(f"feature size {H} x {W} is not divisible by the pool factor {factor}")
    return x.reshape(B, H // factor, factor, W // factor, factor, C).mean(axis=(2, 4))


def combined_volume(gl, gr, cl, cr, max_disp: int, num_groups: int) -> jax.Array:
    """`C_s = Cat(gwc(gl, gr), concat(cl, cr))`: [B, D, H, W, G + 2 Cc]."""
    return jnp.concatenate(
        [gwc_volume(gl, gr, max_disp, num_groups), concat_volume(cl, cr, max_disp)], axis=-1
    )
