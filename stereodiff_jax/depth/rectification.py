"""Is a pair rectified? And rectifying one from both cameras' calibration.

A rectified pair shows every scene point on the same row of both views; every network here,
and SGBM, searches along rows only and returns garbage otherwise. `vertical_offset` measures
the rows between the views: SIFT keypoints of both views (OpenCV), matched by descriptor
with Lowe's ratio test and a mutual (cross) check, then the median of the y-differences
dy = y_right - y_left and their robust spread (1.4826 x the median absolute deviation, a
standard deviation for Gaussian errors). A vertical shift moves the median; a rotation or a
different focal length between the views leaves the median near 0 but spreads dy across
the image.

SIFT, not ORB: ORB's keypoints sit on its pyramid's pixel grid, so its dy come in steps of
up to 1.2^level px: on the real pairs the spread of every rectified pair read 0, a 2-px and
a 3-px shift of KITTI 2012 read 1.73 and 2.49 px, and a 1-degree rotation of mb2001_map went
unflagged; SIFT's keypoints are localised to a fraction of a pixel
(docs/usage.md#the-rectification-check has the measurements).
"""

from __future__ import annotations

import dataclasses
import math

import cv2
import numpy as np

from stereodiff_jax.depth.calibration import CalibrationError, StereoCalibration

# A pair looks unrectified when |median dy| or the spread of dy exceeds this (px). Measured
# (docs/usage.md#the-rectification-check): on the 20 real pairs of shared/data/real
# |median dy| <= 0.39 px and the spread <= 0.33 px; shifting the right view of each by 2 px
# gives |median dy| >= 1.61 px, rotating it by 1 degree a spread >= 1.30 px.
RECTIFIED_TOLERANCE_PX = 1.0
# Fewer matches than this and the check does not decide (texture-poor or tiny pairs).
MIN_MATCHES = 30
# Larger views are downscaled to this longest side for the check (offsets scaled back).
MAX_SIDE = 2048
# SIFT keeps this many of its strongest keypoints per view: the statistics moved by < 0.02 px
# against keeping all on the real pairs, and the worst pair's check took half the time.
MAX_FEATURES = 2000
RATIO = 0.8  # Lowe's ratio test


@dataclasses.dataclass(frozen=True)
class VerticalOffset:
    """What `vertical_offset` measured, in pixels of the input views."""

    median_dy: float  # px, median of y_right - y_left (> 0: lower in the right view), nan: none
    spread: float  # px, 1.4826 * median(|dy - median_dy|), nan when there are no matches
    matches: int  # matches the statistics are over
    tolerance: float = RECTIFIED_TOLERANCE_PX
    min_matches: int = MIN_MATCHES

    @property
    def decided(self) -> bool:
        """Enough matches to tell."""
        return self.matches >= self.min_matches

    @property
    def looks_unrectified(self) -> bool:
        return self.decided and (abs(self.median_dy) > self.tolerance
                                 or self.spread > self.tolerance)

    def message(self) -> str:
        """The line the tools print: a warning when the pair looks unrectified, else a note."""
        if not self.decided:
            return (f"note: the rectification check could not decide: {self.matches} matched "
                    f"points between the views, it needs {self.min_matches} (texture-poor or "
                    f"small images); make sure the pair is rectified")
        if self.looks_unrectified:
            return (f"warning: the pair looks unrectified: the right view is offset vertically "
                    f"by {self.median_dy:+.1f} px (median over {self.matches} matched points; "
                    f"positive = lower in the right view), spreading by {self.spread:.1f} px "
                    f"across the image; rectified pairs stay within {self.tolerance:g} px. "
                    f"Networks and SGBM match along rows only, so the disparity will be wrong: "
                    f"rectify the pair first (--rectify with both cameras' calibration)")
        return (f"rectification check: vertical offset {self.median_dy:+.2f} px, spread "
                f"{self.spread:.2f} px over {self.matches} matched points (rectified pairs "
                f"stay within {self.tolerance:g} px)")


def _gray(img: np.ndarray, name: str) -> np.ndarray:
    a = np.asarray(img)
    if a.dtype != np.uint8 or not (a.ndim == 2 or (a.ndim == 3 and a.shape[2] == 3)):
        raise ValueError(f"{name} view must be uint8 [H, W, 3] (RGB) or [H, W], got "
                         f"{a.dtype} {a.shape}")
    return cv2.cvtColor(a, cv2.COLOR_RGB2GRAY) if a.ndim == 3 else a


def matched_points(left: np.ndarray, right: np.ndarray, *, max_side: int = MAX_SIDE,
                   ratio: float = RATIO):
    """SIFT matches between the views, ratio-tested and mutual.

    Returns (points_left [N, 2], points_right [N, 2]) as (x, y) in pixels of the inputs.
    """
    gl, gr = _gray(left, "left"), _gray(right, "right")
    if gl.shape != gr.shape:
        raise ValueError(f"the views differ in size: {gl.shape} and {gr.shape}")
    scale = min(1.0, max_side / max(gl.shape))
    if scale < 1.0:
        size = (max(1, round(gl.shape[1] * scale)), max(1, round(gl.shape[0] * scale)))
        gl = cv2.resize(gl, size, interpolation=cv2.INTER_AREA)
        gr = cv2.resize(gr, size, interpolation=cv2.INTER_AREA)
    sift = cv2.SIFT_create(nfeatures=MAX_FEATURES)
    kl, dl = sift.detectAndCompute(gl, None)
    kr, dr = sift.detectAndCompute(gr, None)
    empty = np.zeros((0, 2), np.float64)
    if dl is None or dr is None or len(kl) < 2 or len(kr) < 2:
        return empty, empty
    matcher = cv2.BFMatcher(cv2.NORM_L2)
    best_back = {m.queryIdx: m.trainIdx for m in matcher.match(dr, dl)}
    il, ir = [], []
    for pair in matcher.knnMatch(dl, dr, k=2):
        if len(pair) < 2:
            continue
        m, second = pair
        if m.distance < ratio * second.distance and best_back.get(m.trainIdx) == m.queryIdx:
            il.append(m.queryIdx)
            ir.append(m.trainIdx)
    if not il:
        return empty, empty
    pl = np.array([kl[i].pt for i in il], np.float64)
    pr = np.array([kr[i].pt for i in ir], np.float64)
    # Back to the input's pixels (centres at integers; pixel i of the small view covers
    # input pixels [i / scale, (i + 1) / scale)).
    if scale < 1.0:
        pl = (pl + 0.5) / scale - 0.5
        pr = (pr + 0.5) / scale - 0.5
    return pl, pr


def vertical_offset(left: np.ndarray, right: np.ndarray, *,
                    tolerance: float = RECTIFIED_TOLERANCE_PX, min_matches: int = MIN_MATCHES,
                    max_side: int = MAX_SIDE) -> VerticalOffset:
    """Measures the vertical offset between the views of a pair (module docstring).

    left, right: uint8 [H, W, 3] RGB (or [H, W] grey), the same size.
    """
    pl, pr = matched_points(left, right, max_side=max_side)
    dy = pr[:, 1] - pl[:, 1]
    if dy.size == 0:
        return VerticalOffset(math.nan, math.nan, 0, tolerance, min_matches)
    med = float(np.median(dy))
    spread = float(1.4826 * np.median(np.abs(dy - med)))
    return VerticalOffset(med, spread, int(dy.size), tolerance, min_matches)


def rectify_pair(left: np.ndarray, right: np.ndarray, calib: StereoCalibration, *,
                 alpha: float = 0.0):
    """Rectifies an unrectified pair from both cameras' calibration (calib.cameras).

    OpenCV's stereoRectify (CALIB_ZERO_DISPARITY: equal principal points, doffs 0), then
    initUndistortRectifyMap + remap (bilinear) of each view. alpha: 0 keeps only pixels
    both views see (no black borders), 1 keeps every source pixel.

    Returns (left, right, calibration of the rectified pair): uint8 views of the input's size
    and shape; the new calibration's baseline is |T|, doffs 0.
    """
    cams = calib.cameras
    if cams is None:
        raise CalibrationError(
            f"{calib.source or 'the calibration'}: rectifying needs both cameras' intrinsics, "
            f"distortion and relative pose (KITTI's calib_cam_to_cam.txt gives them as "
            f"K_02, D_02, R_02, T_02, S_02 and the same for 03); this one describes an "
            f"already rectified pair")
    a, b = np.asarray(left), np.asarray(right)
    if a.shape != b.shape or a.ndim not in (2, 3):
        raise ValueError(f"the views must be images of one size, got {a.shape} and {b.shape}")
    h, w = a.shape[:2]
    if tuple(cams.image_size) != (w, h):
        raise CalibrationError(
            f"{calib.source or 'the calibration'}: the cameras were calibrated on "
            f"{cams.image_size[0]} x {cams.image_size[1]} images, the pair is {w} x {h} "
            f"(already rectified images need no --rectify)")
    K1, K2 = (np.asarray(k, np.float64) for k in (cams.K_left, cams.K_right))
    D1, D2 = (np.asarray(d, np.float64).ravel() for d in (cams.D_left, cams.D_right))
    R = np.asarray(cams.R, np.float64)
    T = np.asarray(cams.T, np.float64).reshape(3, 1)
    R1, R2, P1, P2, _, _, _ = cv2.stereoRectify(K1, D1, K2, D2, (w, h), R, T,
                                                flags=cv2.CALIB_ZERO_DISPARITY, alpha=alpha)
    if abs(P2[1, 3]) > abs(P2[0, 3]):
        raise CalibrationError(f"{calib.source or 'the calibration'}: the cameras are one above "
                               f"the other; the tools take side-by-side pairs")
    baseline = -P2[0, 3] / P2[0, 0]
    if baseline <= 0:
        raise CalibrationError(f"{calib.source or 'the calibration'}: the right camera is to "
                               f"the left of the left one (T[0] = {T[0, 0]:+.4f} m): swap the "
                               f"views")
    out = []
    for img, K, D, Rr, P in ((a, K1, D1, R1, P1), (b, K2, D2, R2, P2)):
        mx, my = cv2.initUndistortRectifyMap(K, D, Rr, P, (w, h), cv2.CV_32FC1)
        out.append(cv2.remap(img, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT))
    new = StereoCalibration(fx=float(P1[0, 0]), fy=float(P1[1, 1]), cx=float(P1[0, 2]),
                            cy=float(P1[1, 2]), baseline_m=float(baseline),
                            doffs=float(P2[0, 2] - P1[0, 2]), image_size=(w, h),
                            source=f"{calib.source} (rectified)")
    return out[0], out[1], new
