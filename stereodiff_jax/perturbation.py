"""Structured degradations of a disparity map, for the diffusion's training input (issue 7).

The diffusion's training input y^[j] is the forward process applied to some map. With the
ground truth (the paper) the U-Net learns to read the target out of y at small j, and in the
sampler y holds its own estimate instead: 4 steps came out worse than 1. With the initial map
(`diffusion.train_noised = "initial"`) y holds nothing the condition does not (norm(D_ini) is
its last channel), so the U-Net learns to ignore y and the sampler's steps do nothing.

`perturb_disparity` gives a third choice: the ground truth degraded the way an estimate is
wrong, by a random amount per example, and independently of the condition. Then y carries
information the condition does not (it is close to the target) without ever being the target,
so the U-Net learns to *improve* the map it is given, which is what every reverse step asks of
it. The three degradations follow the initial map's errors: the ramp bilinear upsampling from
H/4 makes of every depth step (blend towards the map pooled x4 and upsampled back), depth
edges displaced sideways (a horizontal shift of the whole map by a whole number of pixels),
and smooth offsets (a Gaussian field on a coarse grid, upsampled bilinearly).

Measured in the frozen-stereo probe (benchmarks/diffusion_probe.py --modes perturbed) and not
adopted: the U-Net trusts such a y as it trusts the noised target, and its reverse chain adds
error (1 / 2 / 4 steps 1.403 / 1.442 / 1.555 px from an initial 1.522).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def ramp(d: jax.Array, pool: int = 4) -> jax.Array:
    """d [N, h, w] -> the map averaged over pool x pool blocks and upsampled back bilinearly
    (half-pixel centres): what upsampling from H/pool does to a depth step. h and w must be
    multiples of `pool`."""
    n, h, w = d.shape
    if h % pool or w % pool:
        raise ValueError(f"map {h} x {w} is not divisible by the ramp's pool factor {pool}")
    coarse = d.reshape(n, h // pool, pool, w // pool, pool).mean(axis=(2, 4))
    return jax.image.resize(coarse, (n, h, w), method="bilinear")


def shift_columns(d: jax.Array, shift: jax.Array) -> jax.Array:
    """d [N, h, w] with example n read at column x - shift[n] (integers; edge-replicated)."""
    w = d.shape[2]
    cols = jnp.clip(jnp.arange(w)[None, :] - shift[:, None], 0, w - 1)  # [N, w]
    return jnp.take_along_axis(d, cols[:, None, :], axis=2)


def smooth_field(key: jax.Array, shape: tuple, grid: int = 16) -> jax.Array:
    """A unit-variance Gaussian field on a grid every `grid` pixels, upsampled bilinearly to
    shape [N, h, w]."""
    n, h, w = shape
    z = jax.random.normal(key, (n, -(-h // grid) + 1, -(-w // grid) + 1))
    return jax.image.resize(z, shape, method="bilinear")


def perturb_disparity(key: jax.Array, d: jax.Array, *, ramp_max: float = 1.0,
                      shift_px: int = 2, offset_px: float = 2.0) -> jax.Array:
    """d [N, h, w] (px) -> a degraded copy, each example by its own random amounts:

        shift_s(d + u (ramp(d) - d)) + a field,

    u ~ U[0, ramp_max], s a whole number in [-shift_px, shift_px], the field a smooth
    Gaussian field times A ~ U[0, offset_px] px. With all three at 0 it returns d.
    """
    if not 0.0 <= ramp_max <= 1.0:
        raise ValueError(f"ramp_max must be in [0, 1], got {ramp_max}")
    if shift_px < 0 or offset_px < 0:
        raise ValueError(f"shift_px and offset_px must be >= 0, got {shift_px}, {offset_px}")
    n = d.shape[0]
    ku, ks, ka, kf = jax.random.split(key, 4)
    out = d
    if ramp_max > 0:
        u = jax.random.uniform(ku, (n, 1, 1), d.dtype) * ramp_max
        out = out + u * (ramp(d) - d)
    if shift_px > 0:
        out = shift_columns(out, jax.random.randint(ks, (n,), -shift_px, shift_px + 1))
    if offset_px > 0:
        amp = jax.random.uniform(ka, (n, 1, 1), d.dtype) * offset_px
        out = out + amp * smooth_field(kf, d.shape).astype(d.dtype)
    return out
