"""The paper's loss: L_all = sum_k eta_k (MSE(D_ini^k, gt) + MSE(D_ref^k, gt)).

Each MSE is a masked mean over the valid pixels 0 < gt < D, in full-resolution pixel
units, eta = (0.5, 0.7, 1.0) from coarsest to finest. Only the scales listed in
`refine_scales` have a refined term (all three by default, architecture.md 1.13).
"""

from __future__ import annotations

from typing import Sequence

import jax
import jax.numpy as jnp


def training_valid_mask(gt: jax.Array, max_disp: float, valid=None) -> jax.Array:
    """0 < gt < D (and finite, and the dataset's own mask when given)."""
    m = jnp.isfinite(gt) & (gt > 0) & (gt < max_disp)
    if valid is not None:
        m = m & valid.astype(bool)
    return m


def masked_mse(pred: jax.Array, gt: jax.Array, valid: jax.Array) -> jax.Array:
    """Mean of (pred - gt)^2 over valid pixels; 0 when there is none."""
    v = valid.astype(pred.dtype)
    diff = jnp.where(valid, pred - jnp.where(valid, gt, 0.0), 0.0)
    return jnp.sum(v * diff**2) / jnp.maximum(jnp.sum(v), 1.0)


def stereodiffuer_loss(
    disp_init: jax.Array,
    disp_ref: jax.Array,
    gt: jax.Array,
    valid: jax.Array,
    *,
    refine_scales: Sequence[int] = (0, 1, 2),
    weights: Sequence[float] = (0.5, 0.7, 1.0),
) -> tuple[jax.Array, dict]:
    """The weighted multi-scale MSE.

    Args:
      disp_init: [K, B, H, W] initial disparities (px), k = 0 coarsest.
      disp_ref: [len(refine_scales), B, H, W] refined disparities (px) of those scales.
      gt: [B, H, W] ground truth (px); valid: [B, H, W] bool (0 < gt < D already applied).
      refine_scales: which k each row of disp_ref belongs to.
      weights: eta_k.

    Returns:
      (loss, {"init_k": mse, "ref_k": mse, ...}).
    """
    K = disp_init.shape[0]
    if len(weights) != K:
        raise ValueError(f"{len(weights)} loss weights for {K} scales")
    if disp_ref.shape[0] != len(refine_scales):
        raise ValueError(f"disp_ref has {disp_ref.shape[0]} maps for scales {refine_scales}")
    terms = {}
    total = 0.0
    for k in range(K):
        terms[f"init_{k}"] = masked_mse(disp_init[k], gt, valid)
        total = total + weights[k] * terms[f"init_{k}"]
    for row, k in enumerate(refine_scales):
        terms[f"ref_{k}"] = masked_mse(disp_ref[row], gt, valid)
        total = total + weights[k] * terms[f"ref_{k}"]
    return total, terms
