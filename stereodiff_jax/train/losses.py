"""The paper's loss: L_all = sum_k eta_k (MSE(D_ini^k, gt) + MSE(D_ref^k, gt)).

Each MSE is a masked mean over the valid pixels 0 < gt < D, in full-resolution pixel
units, eta = (0.5, 0.7, 1.0) from coarsest to finest. Only the scales listed in
`refine_scales` have a refined term (all three by default, architecture.md 1.13).
"""

from __future__ import annotations

from typing import Optional, Sequence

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
    return masked_loss(pred, gt, valid, "mse")


def masked_loss(pred: jax.Array, gt: jax.Array, valid: jax.Array, kind: str = "mse") -> jax.Array:
    """Mean over valid pixels of (e)^2 ("mse", the paper) or smooth L1 with beta = 1 px
    ("smooth_l1": 0.5 e^2 for |e| < 1, |e| - 0.5 beyond, as PSMNet / GwcNet train); 0 when
    no pixel is valid."""
    v = valid.astype(pred.dtype)
    diff = jnp.where(valid, pred - jnp.where(valid, gt, 0.0), 0.0)
    if kind == "mse":
        per = diff**2
    elif kind == "smooth_l1":
        a = jnp.abs(diff)
        per = jnp.where(a < 1.0, 0.5 * diff**2, a - 0.5)
    else:
        raise ValueError(f"loss must be 'mse' or 'smooth_l1', got {kind!r}")
    # The floor only matters when no pixel counts (the sum is then 0 as well).
    return jnp.sum(v * per) / jnp.maximum(jnp.sum(v), 1e-6)


def stereodiffuer_loss(
    disp_init: jax.Array,
    disp_ref: jax.Array,
    gt: jax.Array,
    valid: jax.Array,
    *,
    refine_scales: Sequence[int] = (0, 1, 2),
    weights: Sequence[float] = (0.5, 0.7, 1.0),
    init_loss: str = "mse",
    refine_loss: str = "mse",
    update_weights: Optional[Sequence[float]] = None,
    ref_gt: Optional[jax.Array] = None,
    ref_valid: Optional[jax.Array] = None,
) -> tuple[jax.Array, dict]:
    """The weighted multi-scale MSE.

    Args:
      disp_init: [K, B, H, W] initial disparities (px), k = 0 coarsest.
      disp_ref: [len(refine_scales), B, H, W] refined disparities (px) of those scales.
      gt: [B, H, W] ground truth (px); valid: [B, H, W] bool (0 < gt < D already applied).
      refine_scales: which k each row of disp_ref belongs to.
      weights: eta_k.
      init_loss, refine_loss: the per-pixel penalty of the initial / refined terms
        ("mse", the paper's, or "smooth_l1"; see `masked_loss`).
      update_weights: for refiners with several updates (ConvGRU): disp_ref is then
        [T, len(refine_scales), B, H, W] and each refined term is sum_t w_t loss(update t).
      ref_gt, ref_valid: what the refined terms are scored on when the refinement saw a
        window of the crop ([B, h, w]; `gt` / `valid` when None).

    Returns:
      (loss, {"init_k": mse, "ref_k": mse, ...}).
    """
    K = disp_init.shape[0]
    if len(weights) != K:
        raise ValueError(f"{len(weights)} loss weights for {K} scales")
    if update_weights is None:
        disp_ref = disp_ref[None]
        update_weights = (1.0,)
    if disp_ref.shape[0] != len(update_weights):
        raise ValueError(f"disp_ref has {disp_ref.shape[0]} updates for {len(update_weights)} "
                         f"update weights")
    if disp_ref.shape[1] != len(refine_scales):
        raise ValueError(f"disp_ref has {disp_ref.shape[1]} maps for scales {refine_scales}")
    terms = {}
    total = 0.0
    for k in range(K):
        terms[f"init_{k}"] = masked_loss(disp_init[k], gt, valid, init_loss)
        total = total + weights[k] * terms[f"init_{k}"]
    ref_gt = gt if ref_gt is None else ref_gt
    ref_valid = valid if ref_valid is None else ref_valid
    for row, k in enumerate(refine_scales):
        terms[f"ref_{k}"] = sum(
            float(u) * masked_loss(disp_ref[t, row], ref_gt, ref_valid, refine_loss)
            for t, u in enumerate(update_weights))
        total = total + weights[k] * terms[f"ref_{k}"]
    return total, terms
