"""Parameter-free disparity regression: softmax, soft-argmin, confidence, upsampling.

Costs are `[B, D, H, W]`. The probability is softmax of the cost itself (not of its
negative), as GwcNet and PSMNet do; the disparity is the expectation of the plane index in
that scale's pixel units; the confidence is the peak probability. Disparities are upsampled
bilinearly to full resolution and multiplied by the scale factor, so every map is in
full-resolution pixels (CFNet's convention; GwcNet instead upsamples the volume).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def soft_argmin(cost: jax.Array) -> tuple[jax.Array, jax.Array]:
    """cost [B, D, H, W] -> (disparity [B, H, W] in plane units, confidence [B, H, W])."""
    prob = jax.nn.softmax(cost.astype(jnp.float32), axis=1)
    planes = jnp.arange(cost.shape[1], dtype=jnp.float32)[None, :, None, None]
    disp = jnp.sum(prob * planes, axis=1)
    return disp, jnp.max(prob, axis=1)


def resize_map(x: jax.Array, height: int, width: int, method: str = "bilinear") -> jax.Array:
    """Resizes [B, h, w] or [B, h, w, C] spatially (half-pixel centres)."""
    if x.shape[1] == height and x.shape[2] == width:
        return x
    shape = (x.shape[0], height, width) + tuple(x.shape[3:])
    return jax.image.resize(x, shape, method=method)


def upsample_disparity(disp: jax.Array, height: int, width: int) -> jax.Array:
    """Bilinear upsampling of [B, h, w] disparities with values scaled by width / w."""
    factor = width / disp.shape[2]
    return resize_map(disp, height, width) * factor


def normalize_disparity(d: jax.Array, max_disp: float) -> jax.Array:
    """Pixels -> the diffusion target space: 2 d / D - 1."""
    return 2.0 * d / max_disp - 1.0


def denormalize_disparity(y: jax.Array, max_disp: float) -> jax.Array:
    """The diffusion target space -> pixels: (y + 1) D / 2."""
    return (y + 1.0) * (max_disp / 2.0)
