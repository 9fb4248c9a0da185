"""Disparity error metrics under the benchmarks' exact rules, as masked (sum, count) pairs.

Definitions (all over a given boolean mask of valid pixels, |e| = |pred - gt| in pixels):

    epe        mean |e|                           (KITTI Avg-Noc/Avg-All, Middlebury avgerr)
    bad_Tpx    fraction with |e| > T, strict, T in {0.5, 1, 2, 3, 4, 5}
               (KITTI 2012 Out-Noc/Out-All at 2..5 px, Middlebury bad-2.0, ETH3D bad-1.0)
    d1         KITTI 2015 outlier rate: |e| > 3 px AND |e| / |gt| > 0.05, both strict
               (devkit `disparityErrorsOutlier`; a > 3 px-only rate is bad_3px, not D1)

Every metric is a ratio of two sums, and the functions here return the sums (`error_counts`)
so that images, batches, devices and hosts combine exactly. `ErrorAccumulator` keeps the
per-image sums and reports both conventions, labelled:

    pooled      sum of numerators over the split / sum of denominators
                (KITTI 2015 devkit; the paper's edge / non-edge table)
    image_mean  mean over images of the per-image ratio
                (KITTI 2012 devkit); images with no valid pixel in a region are skipped

Region masks: all (the given valid mask), noc (valid and non-occluded), bg / fg (KITTI 2015
`obj_map` == 0 / > 0), and the paper's edge / non-edge regions (`edge_region_masks`).

All functions accept NumPy arrays (computing in float64 / int64) or JAX arrays, including
tracers inside `jit` (float32 / int32).
"""

from __future__ import annotations

from typing import Mapping, Optional

import jax
import jax.numpy as jnp
import numpy as np

THRESHOLDS = (0.5, 1.0, 2.0, 3.0, 4.0, 5.0)
D1_ABS_PX = 3.0
D1_REL = 0.05


def _tau_name(t: float) -> str:
    return f"bad_{t:g}px"


BAD_NAMES = tuple(_tau_name(t) for t in THRESHOLDS)
METRIC_NAMES = ("epe",) + BAD_NAMES + ("d1",)
COUNT_NAMES = ("n_valid", "sum_abs_err") + tuple("n_" + n for n in BAD_NAMES) + ("n_d1",)


def _xp(*arrays):
    return jnp if any(isinstance(a, jax.Array) for a in arrays) else np


def error_counts(pred, gt, valid, *, axis=None) -> dict:
    """Sums behind every metric: n_valid, sum_abs_err, n_bad_Tpx for each T, n_d1.

    Args:
      pred, gt: disparities in pixels, same shape.
      valid: boolean mask of the pixels to score (same shape). Non-finite gt or pred under
        the mask is an error in NumPy; mask it out first (`finite_mask`).
      axis: axes to sum over; None sums everything, (-2, -1) gives per-image sums for
        [B, H, W] inputs.

    Returns:
      A dict keyed by `COUNT_NAMES`.
    """
    xp = _xp(pred, gt, valid)
    pred = xp.asarray(pred)
    gt = xp.asarray(gt)
    valid = xp.asarray(valid).astype(bool)
    if not (pred.shape == gt.shape == valid.shape):
        raise ValueError(
            f"pred {pred.shape}, gt {gt.shape} and valid {valid.shape} must have the same shape"
        )
    fdt = np.float64 if xp is np else jnp.float32
    idt = np.int64 if xp is np else jnp.int32
    err = xp.where(valid, xp.abs(pred.astype(fdt) - gt.astype(fdt)), 0.0)
    if xp is np and not np.all(np.isfinite(err)):
        raise ValueError("non-finite prediction or ground truth inside the valid mask")
    out = {
        "n_valid": xp.sum(valid, axis=axis, dtype=idt),
        "sum_abs_err": xp.sum(err, axis=axis, dtype=fdt),
    }
    for t, name in zip(THRESHOLDS, BAD_NAMES):
        out["n_" + name] = xp.sum(valid & (err > t), axis=axis, dtype=idt)
    absgt = xp.abs(xp.where(valid, gt.astype(fdt), 0.0))
    d1 = valid & (err > D1_ABS_PX) & (err > D1_REL * absgt)
    out["n_d1"] = xp.sum(d1, axis=axis, dtype=idt)
    return out


def ratios_from_counts(counts: Mapping) -> dict:
    """Turns sums into metric fractions; NaN where a denominator is 0."""
    xp = _xp(*counts.values())
    n = xp.asarray(counts["n_valid"])
    denom = xp.where(n > 0, n, 1).astype(np.float64 if xp is np else jnp.float32)
    nan = xp.nan

    def ratio(num):
        return xp.where(n > 0, xp.asarray(num) / denom, nan)

    out = {"epe": ratio(counts["sum_abs_err"])}
    for name in BAD_NAMES:
        out[name] = ratio(counts["n_" + name])
    out["d1"] = ratio(counts["n_d1"])
    return out


def disparity_errors(pred, gt, valid) -> dict:
    """EPE, bad-T (T = 0.5..5 px) and KITTI D1 over `valid`, as fractions (not percent).

    Keys: `epe`, `bad_0.5px`, `bad_1px`, `bad_2px`, `bad_3px`, `bad_4px`, `bad_5px`, `d1`.
    The values are Python floats for NumPy input and scalars for JAX input; NaN if the mask
    is empty.
    """
    r = ratios_from_counts(error_counts(pred, gt, valid))
    if _xp(pred, gt, valid) is np:
        return {k: float(v) for k, v in r.items()}
    return r


def finite_mask(gt, *, max_disp: Optional[float] = None):
    """0 < gt (< max_disp if given) and finite: the valid set most benchmarks use."""
    xp = _xp(gt)
    gt = xp.asarray(gt)
    m = xp.isfinite(gt) & (xp.where(xp.isfinite(gt), gt, 0) > 0)
    if max_disp is not None:
        m = m & (xp.where(m, gt, 0) < max_disp)
    return m


def edge_region_masks(gt, max_disp: float = 192):
    """The paper's edge and non-edge regions for ground truth `gt` ([..., H, W]).

    valid V = {0 < gt < max_disp}; for p in V whose right and lower neighbours are both in V,
    g(p) = max(|gt(p + e_x) - gt(p)|, |gt(p + e_y) - gt(p)|). Seed = {g > 1 px}; the seed is
    dilated once with a 3x3 square and intersected with V to give the edge region; the
    non-edge region is V minus the edge region. Pixels in the last row or column have no
    forward neighbour and are never seeds (they can still be edge pixels by dilation).

    Returns:
      (edge, non_edge) boolean arrays with the shape of gt.
    """
    xp = _xp(gt)
    gt = xp.asarray(gt)
    if gt.ndim < 2:
        raise ValueError(f"gt must be [..., H, W], got shape {gt.shape}")
    v = finite_mask(gt, max_disp=max_disp)
    g0 = xp.where(v, gt, 0.0)
    dx = xp.abs(g0[..., :-1, 1:] - g0[..., :-1, :-1])
    dy = xp.abs(g0[..., 1:, :-1] - g0[..., :-1, :-1])
    ok = v[..., :-1, :-1] & v[..., :-1, 1:] & v[..., 1:, :-1]
    seed_inner = ok & (xp.maximum(dx, dy) > 1.0)
    pad_cfg = [(0, 0)] * (gt.ndim - 2)
    seed = xp.pad(seed_inner, pad_cfg + [(0, 1), (0, 1)])
    dil = _dilate3x3(seed, xp)
    edge = dil & v
    non_edge = v & ~edge
    return edge, non_edge


def _dilate3x3(mask, xp):
    pad_cfg = [(0, 0)] * (mask.ndim - 2) + [(1, 1), (1, 1)]
    p = xp.pad(mask, pad_cfg)
    H, W = mask.shape[-2], mask.shape[-1]
    out = xp.zeros_like(mask)
    for dy in range(3):
        for dx in range(3):
            out = out | p[..., dy : dy + H, dx : dx + W]
    return out


def region_masks(
    gt,
    valid,
    *,
    noc_valid=None,
    obj_map=None,
    max_disp: float = 192,
    edges: bool = True,
) -> dict:
    """Boolean masks for every region the paper's tables use.

    Args:
      gt: ground truth disparity [..., H, W].
      valid: the all-pixels valid mask (e.g. KITTI disp_occ > 0, Scene Flow finite).
      noc_valid: optional non-occluded valid mask (KITTI disp_noc > 0, Middlebury mask==255).
      obj_map: optional KITTI 2015 object map (0 = background, > 0 = foreground).
      max_disp: upper bound for the edge regions' valid set.
      edges: whether to add the edge / non-edge regions.

    Returns:
      {"all", ["noc"], ["bg", "fg"], ["edge", "non_edge"]} -> mask.
    """
    xp = _xp(gt, valid)
    valid = xp.asarray(valid).astype(bool)
    out = {"all": valid}
    if noc_valid is not None:
        out["noc"] = valid & xp.asarray(noc_valid).astype(bool)
    if obj_map is not None:
        obj = xp.asarray(obj_map)
        out["bg"] = valid & (obj == 0)
        out["fg"] = valid & (obj > 0)
    if edges:
        out["edge"], out["non_edge"] = edge_region_masks(gt, max_disp=max_disp)
    return out


class ErrorAccumulator:
    """Keeps per-image integer counts and error sums per region; reports pooled and per-image.

    Usage:
        acc = ErrorAccumulator()
        acc.update(pred, gt, region_masks(gt, valid, ...))   # one image or a [B, H, W] batch
        acc.summary()  # {"pooled": {region: {metric: v}}, "image_mean": {...}, "num_images": n}
    """

    def __init__(self):
        self._counts: dict[str, dict[str, list]] = {}
        self._num_images = 0

    def add_counts(self, region: str, counts: Mapping) -> None:
        """Adds per-image counts: each value a scalar (one image) or a [B] array."""
        store = self._counts.setdefault(region, {k: [] for k in COUNT_NAMES})
        for k in COUNT_NAMES:
            store[k].append(np.atleast_1d(np.asarray(counts[k], dtype=np.float64)))

    def update(self, pred, gt, masks: Mapping) -> None:
        """Adds one image ([H, W]) or a batch ([B, H, W]) for every region in `masks`."""
        pred = np.asarray(pred)
        gt = np.asarray(gt)
        if pred.ndim not in (2, 3):
            raise ValueError(f"pred must be [H, W] or [B, H, W], got shape {pred.shape}")
        n = 1 if pred.ndim == 2 else pred.shape[0]
        for region, m in masks.items():
            gt_safe = np.where(np.asarray(m), gt, 0.0)
            self.add_counts(region, error_counts(pred, gt_safe, m, axis=(-2, -1)))
        self._num_images += n

    @property
    def num_images(self) -> int:
        return self._num_images

    def _stacked(self, region):
        return {k: np.concatenate(v) for k, v in self._counts[region].items()}

    def pooled(self) -> dict:
        """{region: {metric: value}}: sums over the whole split, then one ratio."""
        return {
            r: {k: float(v) for k, v in ratios_from_counts(
                {k: c.sum() for k, c in self._stacked(r).items()}).items()}
            for r in self._counts
        }

    def image_mean(self) -> dict:
        """{region: {metric: value}}: the mean of per-image ratios (empty images skipped)."""
        out = {}
        for r in self._counts:
            per = ratios_from_counts(self._stacked(r))
            keep = self._stacked(r)["n_valid"] > 0
            out[r] = {
                k: (float(np.mean(v[keep])) if keep.any() else float("nan")) for k, v in per.items()
            }
        return out

    def summary(self) -> dict:
        return {"pooled": self.pooled(), "image_mean": self.image_mean(),
                "num_images": self._num_images}
