"""Disparity and error visualisation: the KITTI false-colour scheme, error maps, figures.

`disparity_to_color` follows the KITTI devkit's disparity colour scheme (an 8-node
piecewise-linear map black -> blue -> red -> magenta -> green -> cyan -> yellow -> white
with node spacings 114/185/114/174/114/185/114 per mille of the range). `error_to_color`
follows the devkit's 10-bin log colour table indexed by min(|e| / 3, |e| / (0.05 gt)), so
everything up to one bin below "D1 outlier" is blue and outliers are orange to red. Both
are re-implemented here from those definitions; pixels without ground truth are black.
"""

from __future__ import annotations

from typing import Optional, Sequence

import cv2
import numpy as np

from stereodiff_jax.data.io import PathLike, write_image

# Node colours (RGB in [0, 1]) and spacing of the KITTI disparity scheme.
_KITTI_NODES = np.array(
    [[0, 0, 0], [0, 0, 1], [1, 0, 0], [1, 0, 1], [0, 1, 0], [0, 1, 1], [1, 1, 0], [1, 1, 1]],
    dtype=np.float64,
)
_KITTI_SPACING = np.array([114, 185, 114, 174, 114, 185, 114], dtype=np.float64)
_KITTI_POS = np.concatenate([[0.0], np.cumsum(_KITTI_SPACING) / _KITTI_SPACING.sum()])

# (lower bound, upper bound, R, G, B) of the devkit's log error colour table.
_ERROR_BINS = np.array(
    [
        [0.0, 0.0625, 49, 54, 149],
        [0.0625, 0.125, 69, 117, 180],
        [0.125, 0.25, 116, 173, 209],
        [0.25, 0.5, 171, 217, 233],
        [0.5, 1.0, 224, 243, 248],
        [1.0, 2.0, 254, 224, 144],
        [2.0, 4.0, 253, 174, 97],
        [4.0, 8.0, 244, 109, 67],
        [8.0, 16.0, 215, 48, 39],
        [16.0, np.inf, 165, 0, 38],
    ]
)


def disparity_to_color(disp: np.ndarray, max_disp: Optional[float] = None,
                       valid: Optional[np.ndarray] = None) -> np.ndarray:
    """KITTI false colours for a disparity map [H, W] -> RGB uint8 [H, W, 3].

    Args:
      disp: disparities in pixels.
      max_disp: the value mapped to white; the map's finite maximum when None.
      valid: optional mask; pixels outside it (and non-finite ones) are black.
    """
    d = np.asarray(disp, dtype=np.float64)
    if d.ndim != 2:
        raise ValueError(f"disparity must be [H, W], got shape {d.shape}")
    finite = np.isfinite(d)
    if max_disp is None:
        max_disp = float(d[finite].max()) if finite.any() else 1.0
    max_disp = max(float(max_disp), 1e-6)
    v = np.clip(np.where(finite, d, 0.0) / max_disp, 0.0, 1.0)
    rgb = np.stack([np.interp(v, _KITTI_POS, _KITTI_NODES[:, c]) for c in range(3)], axis=-1)
    keep = finite if valid is None else finite & np.asarray(valid, bool)
    rgb = np.where(keep[..., None], rgb, 0.0)
    return np.round(rgb * 255.0).astype(np.uint8)


def error_to_color(pred: np.ndarray, gt: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """The KITTI log error colour map of |pred - gt| -> RGB uint8 [H, W, 3]; black = no GT."""
    pred = np.asarray(pred, np.float64)
    gt = np.asarray(gt, np.float64)
    valid = np.asarray(valid, bool) & np.isfinite(gt) & np.isfinite(pred)
    err = np.abs(np.where(valid, pred - gt, 0.0))
    absgt = np.where(valid, np.abs(gt), 1.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        rel = np.where(absgt > 0, err / (0.05 * absgt), np.inf)
    n = np.minimum(err / 3.0, rel)
    idx = np.clip(np.searchsorted(_ERROR_BINS[:, 1], n, side="right"), 0, len(_ERROR_BINS) - 1)
    rgb = _ERROR_BINS[idx, 2:5]
    rgb = np.where(valid[..., None], rgb, 0.0)
    return rgb.astype(np.uint8)


def _label(img: np.ndarray, text: str) -> np.ndarray:
    out = np.ascontiguousarray(img.copy())
    scale = max(0.4, img.shape[0] / 500.0)
    thick = max(1, int(round(scale * 1.5)))
    org = (6, int(18 * scale) + 4)
    cv2.putText(out, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), thick + 2, cv2.LINE_AA)
    cv2.putText(out, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), thick, cv2.LINE_AA)
    return out


def compose(panels: Sequence[tuple[str, np.ndarray]], *, columns: Optional[int] = None,
            gap: int = 4) -> np.ndarray:
    """Tiles labelled RGB panels of one size into a grid (row-major), white gaps between."""
    if not panels:
        raise ValueError("compose needs at least one panel")
    h, w = panels[0][1].shape[:2]
    for title, p in panels:
        if p.shape[:2] != (h, w):
            raise ValueError(f"panel {title!r} is {p.shape[:2]}, expected {(h, w)}")
    cols = columns or len(panels)
    rows = -(-len(panels) // cols)
    canvas = np.full((rows * h + (rows - 1) * gap, cols * w + (cols - 1) * gap, 3), 255, np.uint8)
    for i, (title, p) in enumerate(panels):
        r, c = divmod(i, cols)
        y, x = r * (h + gap), c * (w + gap)
        tile = p if p.ndim == 3 else np.repeat(p[..., None], 3, axis=2)
        canvas[y : y + h, x : x + w] = _label(tile.astype(np.uint8), title) if title else tile
    return canvas


def write_side_by_side(
    path: PathLike,
    left: np.ndarray,
    disp: np.ndarray,
    gt: Optional[np.ndarray] = None,
    valid: Optional[np.ndarray] = None,
    *,
    max_disp: Optional[float] = None,
    title: str = "disparity",
) -> np.ndarray:
    """Writes a PNG with the left image, the coloured disparity and (given gt) its error map.

    Returns the composed RGB image.
    """
    if max_disp is None:
        ref = gt if gt is not None else disp
        fin = np.isfinite(ref)
        max_disp = float(np.asarray(ref)[fin].max()) if fin.any() else 1.0
    panels = [("left", np.asarray(left, np.uint8)), (title, disparity_to_color(disp, max_disp))]
    if gt is not None:
        v = np.isfinite(gt) & (np.nan_to_num(gt) > 0) if valid is None else valid
        panels.append(("error", error_to_color(disp, gt, v)))
    img = compose(panels)
    write_image(path, img)
    return img
