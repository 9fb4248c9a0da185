"""Parameter-free disparity regression: softmax, soft-argmin, confidence, upsampling.

Costs are `[B, D, H, W]`. The probability is softmax of the cost itself (not of its
negative), as GwcNet and PSMNet do; the disparity is the expectation of the plane index in
that scale's pixel units; the confidence is the peak probability. Disparities are upsampled
bilinearly to full resolution and multiplied by the scale factor, so every map is in
full-resolution pixels (CFNet's convention; GwcNet instead upsamples the volume).
"""

from __future__ import annotations

from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np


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


def guided_upsample(disp: jax.Array, image: jax.Array, sigma_r: float, radius: int = 2,
                    sigma_s: float = 1.0, factor: Optional[int] = None) -> jax.Array:
    """Joint bilateral upsampling of [B, h, w] disparities (plane units) to the size of
    `image` [B, H, W, C] = [B, f h, f w, C], values scaled by f like `upsample_disparity`.

    Each full-resolution pixel p averages the low-resolution samples q within `radius`
    samples of its own block's sample (clamped at the borders), weighted by
    exp(-|p - q|^2 / 2 sigma_s^2) (distance in low-resolution samples, between p's position
    (x + 0.5) / f - 0.5 and q's centre) times exp(-|I(p) - I_q|^2 / 2 sigma_r^2), I_q the
    image averaged over q's f x f block. A depth step between two differently coloured
    surfaces stays a step (bilinear upsampling makes a ramp f px wide of it); inside a surface
    the samples agree and nothing changes. The weights do not depend on the disparities (no
    gradient flows into the image); a pixel whose colour matches none of its samples falls
    back to bilinear upsampling.

    With concrete shapes the samples are gathered by index arrays; with any symbolic
    dimension (`jax.export`, whose batch is always symbolic; give `factor`) the same weights
    are computed in the f x f block layout with static slices. The two agree to float32
    round-off (tested), not bit for bit, and the first is the one every measured run used,
    so it stays the default. (The index arrays would be constants of an exported program:
    113 MiB of them at 768 x 512.)
    """
    sizes = tuple(disp.shape) + tuple(image.shape[1:3])
    if all(isinstance(v, (int, np.integer)) for v in sizes):
        return _guided_indexed(disp, image, sigma_r, radius, sigma_s)
    if factor is None:
        raise ValueError("guided upsampling at symbolic sizes needs the factor")
    return _guided_blocks(disp, image, sigma_r, radius, sigma_s, int(factor))


def _guided_indexed(disp, image, sigma_r, radius, sigma_s):
    B, h, w = disp.shape
    H, W = image.shape[1:3]
    if H % h or W % w or H // h != W // w:
        raise ValueError(f"guided upsampling needs one integer factor from {h} x {w} to "
                         f"{H} x {W}")
    f = H // h
    img = jax.lax.stop_gradient(image.astype(jnp.float32))
    img_lo = img.reshape(B, h, f, w, f, -1).mean(axis=(2, 4))
    ys, xs = (np.arange(H) + 0.5) / f - 0.5, (np.arange(W) + 0.5) / f - 0.5
    yc, xc = np.floor(ys + 0.5).astype(np.int32), np.floor(xs + 0.5).astype(np.int32)
    fallback = 1e-6
    num = fallback * resize_map(disp, H, W)
    den = jnp.full((B, H, W), fallback, jnp.float32)
    for dy in range(-radius, radius + 1):
        qy = np.clip(yc + dy, 0, h - 1)
        for dx in range(-radius, radius + 1):
            qx = np.clip(xc + dx, 0, w - 1)
            spatial = np.exp(-((ys - qy)[:, None] ** 2 + (xs - qx)[None, :] ** 2)
                             / (2.0 * sigma_s ** 2)).astype(np.float32)
            rows = (slice(None), qy[:, None], qx[None, :])
            colour = jnp.sum((img - img_lo[rows]) ** 2, axis=-1)
            wgt = spatial[None] * jnp.exp(-colour / (2.0 * sigma_r ** 2))
            num = num + wgt * disp[rows]
            den = den + wgt
    return num / den * (W / w)


def _guided_blocks(disp, image, sigma_r, radius, sigma_s, factor):
    B, h, w = disp.shape
    f, r = factor, int(radius)
    img = jax.lax.stop_gradient(image.astype(jnp.float32)).reshape(B, h, f, w, f, -1)
    img_lo = img.mean(axis=(2, 4))  # [B, h, w, C]
    # The spatial weight of the sample e samples away from p's block (e already clamped to
    # the map), for p at sub-position a: exp(-((a + 0.5) / f - 0.5 - e)^2 ...), tabulated in
    # float64 for (e_y, a, e_x, b) and gathered per block row / column.
    sub = (np.arange(f) + 0.5) / f - 0.5
    e = np.arange(-r, r + 1)
    d2 = ((sub[None, :, None, None] - e[:, None, None, None]) ** 2
          + (sub[None, None, None, :] - e[None, None, :, None]) ** 2)
    table = jnp.asarray(np.exp(-d2 / (2.0 * sigma_s ** 2)).astype(np.float32))  # [2r+1, f, 2r+1, f]
    iy, ix = jnp.arange(h), jnp.arange(w)
    pad = ((0, 0), (r, r), (r, r))
    dpad = jnp.pad(disp, pad, mode="edge")
    ipad = jnp.pad(img_lo, pad + ((0, 0),), mode="edge")
    fallback = 1e-6
    num = fallback * resize_map(disp, h * f, w * f).reshape(B, h, f, w, f)
    den = jnp.full((B, h, f, w, f), fallback, jnp.float32)
    for dy in range(-r, r + 1):
        ey = jnp.clip(dy, -iy, h - 1 - iy) + r  # [h]: the clamped offset, as a table row
        for dx in range(-r, r + 1):
            ex = jnp.clip(dx, -ix, w - 1 - ix) + r
            spatial = table[ey[:, None, None, None], jnp.arange(f)[None, :, None, None],
                            ex[None, None, :, None], jnp.arange(f)[None, None, None, :]]
            iq = jax.lax.slice_in_dim(jax.lax.slice_in_dim(ipad, r + dy, r + dy + h, axis=1),
                                      r + dx, r + dx + w, axis=2)  # [B, h, w, C]
            dq = jax.lax.slice_in_dim(jax.lax.slice_in_dim(dpad, r + dy, r + dy + h, axis=1),
                                      r + dx, r + dx + w, axis=2)  # [B, h, w]
            colour = jnp.sum((img - iq[:, :, None, :, None, :]) ** 2, axis=-1)
            wgt = spatial[None] * jnp.exp(-colour / (2.0 * sigma_r ** 2))
            num = num + wgt * dq[:, :, None, :, None]
            den = den + wgt
    return (num / den).reshape(B, h * f, w * f) * f
