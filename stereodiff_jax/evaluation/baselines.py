"""Classical reference: OpenCV semi-global block matching (SGBM).

Every report shows an SGBM row next to the network's numbers, so a reader can see at a
glance whether a number is plausible for the data. SGBM leaves holes (occlusions,
uniqueness failures); they are filled with the KITTI devkit's rule for incomplete
submissions (each hole in a row takes the smaller of its two valid neighbours; holes at the
row ends extend the nearest valid value), so the map is dense and scored on every pixel.
"""

from __future__ import annotations

import cv2
import numpy as np

from stereodiff_jax.data.geometry import check_stereo_pair


def fill_holes_background(disp: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Fills invalid pixels row by row with the smaller neighbouring valid disparity."""
    d = np.asarray(disp, np.float32).copy()
    valid = np.asarray(valid, bool)
    H, W = d.shape
    cols = np.arange(W)
    for y in range(H):
        v = valid[y]
        if not v.any():
            d[y] = 0.0
            continue
        # index of the nearest valid pixel on the left / right of every column
        left_i = np.maximum.accumulate(np.where(v, cols, -1))
        right_i = np.minimum.accumulate(np.where(v, cols, W)[::-1])[::-1]
        lv = np.where(left_i >= 0, d[y, np.clip(left_i, 0, W - 1)], np.inf)
        rv = np.where(right_i < W, d[y, np.clip(right_i, 0, W - 1)], np.inf)
        fill = np.minimum(lv, rv)
        d[y] = np.where(v, d[y], fill)
    return d


def sgbm(left: np.ndarray, right: np.ndarray, max_disp: int, *, block_size: int = 5,
         fill: bool = True) -> np.ndarray:
    """OpenCV StereoSGBM on an RGB uint8 pair.

    Args:
      left, right: RGB uint8 [H, W, 3] (or grey [H, W]) images of the same size.
      max_disp: the largest disparity searched (rounded up to a multiple of 16).
      block_size: the matching block size (odd).
      fill: fill holes with `fill_holes_background`; otherwise they are NaN.

    Returns:
      float32 [H, W] disparities in pixels.
    """
    check_stereo_pair(left, right)
    if max_disp < 1:
        raise ValueError(f"max_disp must be >= 1, got {max_disp}")
    if block_size < 1 or block_size % 2 == 0:
        raise ValueError(f"block_size must be odd and positive, got {block_size}")
    num = int(-(-int(max_disp) // 16) * 16)
    ch = 1 if np.ndim(left) == 2 else 3
    matcher = cv2.StereoSGBM_create(
        minDisparity=0,
        numDisparities=num,
        blockSize=block_size,
        P1=8 * ch * block_size**2,
        P2=32 * ch * block_size**2,
        disp12MaxDiff=1,
        uniquenessRatio=10,
        speckleWindowSize=100,
        speckleRange=2,
        mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY,
    )
    l = np.ascontiguousarray(np.asarray(left, np.uint8)[..., ::-1] if ch == 3 else left)
    r = np.ascontiguousarray(np.asarray(right, np.uint8)[..., ::-1] if ch == 3 else right)
    raw = matcher.compute(l, r).astype(np.float32) / 16.0
    valid = raw >= 0
    if fill:
        return fill_holes_background(raw, valid)
    return np.where(valid, raw, np.nan).astype(np.float32)
