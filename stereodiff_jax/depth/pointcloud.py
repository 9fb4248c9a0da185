"""Disparity -> depth in metres -> a coloured point cloud in a binary PLY file.

Depth follows calibration.py's conventions: Z = fx * B / (d + doffs) in metres, inf where the
disparity gives none (not finite, or d + doffs <= 0). A pixel (u, v) with finite depth Z is
the point

    X = (u - cx) Z / fx,   Y = (v - cy) Z / fy,   Z

in the left camera's frame (OpenCV's axes: x right, y down, z forward), metres.

PLY layout (`write_ply`): `format binary_little_endian 1.0`, one `element vertex N` with
`property float x`, `float y`, `float z`, `uchar red`, `uchar green`, `uchar blue`, 15 bytes
a point, packed; MeshLab, Open3D and CloudCompare read it. Points are in row-major pixel
order.
"""

from __future__ import annotations

import os
from typing import Optional

import numpy as np

from stereodiff_jax.data import io
from stereodiff_jax.depth.calibration import StereoCalibration

PLY_VERTEX = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
                       ("red", "u1"), ("green", "u1"), ("blue", "u1")])


def _map(a, name: str, shape=None) -> np.ndarray:
    a = np.asarray(a)
    if a.ndim != 2:
        raise ValueError(f"{name} must be a [H, W] map, got shape {a.shape}")
    if shape is not None and a.shape != tuple(shape):
        raise ValueError(f"{name} is {a.shape[1]} x {a.shape[0]} (W x H), the disparity / "
                         f"depth map {shape[1]} x {shape[0]}: they must match")
    return a


def disparity_to_depth(disparity: np.ndarray, calib: StereoCalibration) -> np.ndarray:
    """[H, W] disparity (px) -> [H, W] float32 depth (m); inf where there is no depth."""
    d = _map(disparity, "disparity").astype(np.float64)
    denom = d + calib.doffs
    ok = np.isfinite(denom) & (denom > 0)
    z = np.full(d.shape, np.inf)
    z[ok] = calib.fx * calib.baseline_m / denom[ok]
    return z.astype(np.float32)


def point_mask(depth: np.ndarray, *, min_depth: Optional[float] = None,
               max_depth: Optional[float] = None, confidence: Optional[np.ndarray] = None,
               min_confidence: Optional[float] = None, uncertainty: Optional[np.ndarray] = None,
               max_uncertainty: Optional[float] = None) -> np.ndarray:
    """[H, W] bool: finite depth within [min_depth, max_depth] (m), confidence >= min_confidence
    and uncertainty <= max_uncertainty; each bound applies only when given."""
    z = _map(depth, "depth")
    keep = np.isfinite(z) & (z > 0)
    if min_depth is not None:
        keep &= z >= min_depth
    if max_depth is not None:
        keep &= z <= max_depth
    if min_confidence is not None:
        if confidence is None:
            raise ValueError("min_confidence needs the confidence map")
        keep &= _map(confidence, "confidence", z.shape) >= min_confidence
    if max_uncertainty is not None:
        if uncertainty is None:
            raise ValueError("max_uncertainty needs the uncertainty map")
        keep &= _map(uncertainty, "uncertainty", z.shape) <= max_uncertainty
    return keep


def depth_to_points(depth: np.ndarray, calib: StereoCalibration,
                    image: Optional[np.ndarray] = None, mask: Optional[np.ndarray] = None):
    """[H, W] depth (m) -> (points [N, 3] float32 in metres, colours [N, 3] uint8 or None).

    Every pixel with a finite positive depth (and mask, when given) becomes a point, in
    row-major order; image: the left view, RGB uint8 [H, W, 3], gives the colours.
    """
    z = _map(depth, "depth").astype(np.float64)
    keep = np.isfinite(z) & (z > 0)
    if mask is not None:
        keep &= _map(mask, "mask", z.shape).astype(bool)
    v, u = np.nonzero(keep)
    zz = z[v, u]
    points = np.stack([(u - calib.cx) * zz / calib.fx, (v - calib.cy) * zz / calib.fy, zz],
                      axis=1).astype(np.float32)
    colors = None
    if image is not None:
        img = np.asarray(image)
        if img.dtype != np.uint8 or img.shape != z.shape + (3,):
            raise ValueError(f"image must be RGB uint8 [H, W, 3] of the depth's size "
                             f"{z.shape}, got {img.dtype} {img.shape}")
        colors = img[v, u]
    return points, colors


def encode_ply(points: np.ndarray, colors: Optional[np.ndarray] = None,
               comment: str = "") -> bytes:
    """points [N, 3] (m), colours [N, 3] uint8 (grey 200 when None) -> binary PLY bytes."""
    p = np.asarray(points)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"points must be [N, 3], got shape {p.shape}")
    n = p.shape[0]
    if colors is None:
        c = np.full((n, 3), 200, np.uint8)
    else:
        c = np.asarray(colors)
        if c.shape != (n, 3) or c.dtype != np.uint8:
            raise ValueError(f"colours must be uint8 [{n}, 3], got {c.dtype} {c.shape}")
    vertices = np.empty(n, PLY_VERTEX)
    vertices["x"], vertices["y"], vertices["z"] = p[:, 0], p[:, 1], p[:, 2]
    vertices["red"], vertices["green"], vertices["blue"] = c[:, 0], c[:, 1], c[:, 2]
    lines = ["ply", "format binary_little_endian 1.0"]
    lines += [f"comment {line}" for line in comment.splitlines() if line.strip()]
    lines += [f"element vertex {n}", "property float x", "property float y",
              "property float z", "property uchar red", "property uchar green",
              "property uchar blue", "end_header"]
    return ("\n".join(lines) + "\n").encode("ascii") + vertices.tobytes()


def write_ply(path, points: np.ndarray, colors: Optional[np.ndarray] = None,
              comment: str = "") -> None:
    """Writes a binary little-endian PLY of coloured points (module docstring), atomically."""
    io._atomic_write(path, encode_ply(points, colors, comment))


def write_depth_outputs(out_dir, disparity: np.ndarray, calib: StereoCalibration,
                        image: np.ndarray, **bounds) -> dict:
    """Writes out_dir/depth.pfm (m, inf = none) and out_dir/cloud.ply; returns a summary.

    bounds: point_mask's keywords (min_depth, max_depth, confidence, min_confidence,
    uncertainty, max_uncertainty), which thin the cloud only, never depth.pfm.
    """
    depth = disparity_to_depth(disparity, calib)
    keep = point_mask(depth, **bounds)
    points, colors = depth_to_points(depth, calib, image, keep)
    io.write_pfm(os.path.join(out_dir, "depth.pfm"), depth)
    comment = ("stereodiff-jax: the left camera's frame in metres, x right, y down, "
               "z forward (OpenCV)")
    write_ply(os.path.join(out_dir, "cloud.ply"), points, colors, comment)
    finite = np.isfinite(depth)
    return {"finite_depth": int(finite.sum()), "pixels": int(depth.size),
            "points": int(points.shape[0]),
            "depth_median_m": float(np.median(depth[finite])) if finite.any() else float("nan")}
