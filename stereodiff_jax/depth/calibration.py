"""Stereo calibration: what turns disparities into metres, read from the files users have.

Conventions (OpenCV's pinhole model, which Middlebury and KITTI also use): pixel (u, v) has u
to the right and v down, integer coordinates at pixel centres; the left camera's frame has x
right, y down, z forward, in metres. Disparity d = u_left - u_right is positive, in pixels of
the images the calibration describes, and

    depth Z = fx * B / (d + doffs),    doffs = cx_right - cx_left,

with B the baseline in metres (doffs is Middlebury's x-difference of the principal points;
0 for pairs rectified with equal principal points, as KITTI's and OpenCV's are).

Formats read by `read_calibration` (the format is told from the text):

  Middlebury 2014 / ETH3D `calib.txt`: `key=value` lines, cam0=[f 0 cx0; 0 f cy; 0 0 1],
      cam1=[... cx1 ...], doffs (px), baseline in MILLIMETRES, width, height (others ignored).
  KITTI `calib_cam_to_cam.txt` (the raw recordings; KITTI 2015 ships one per frame):
      P_rect_02 / P_rect_03, the 3 x 4 projections of the rectified left and right colour
      cameras: f = P[0, 0], cx = P[0, 2], cy = P[1, 2], B = (P2[0, 3] - P3[0, 3]) / f in
      METRES; S_rect_02 the rectified size; K_xx, D_xx, R_xx, T_xx, S_xx describe the
      unrectified cameras (x_xx = R_xx x_cam0 + T_xx) and are kept for `rectify_pair`.
  KITTI per-frame `calib/*.txt` (object benchmark, stereo 2012): `P2:` / `P3:` lines, the
      same matrices as P_rect_02 / P_rect_03 (no image size).
  plain: the numbers `fx fy cx cy baseline [doffs]` (px, px, px, px, METRES, px), separated
      by spaces, commas or new lines; `#` starts a comment.

Every error names the file and what was wrong (`CalibrationError`, a `StereoIOError`).
"""

from __future__ import annotations

import dataclasses
import math
import os
import re
from typing import Optional, Sequence

import numpy as np

from stereodiff_jax.data import io


class CalibrationError(io.StereoIOError):
    """A calibration file or value is missing, malformed or physically impossible."""


@dataclasses.dataclass(frozen=True, eq=False)
class CameraPair:
    """Both cameras of an unrectified pair, as OpenCV's stereoCalibrate describes them."""

    K_left: np.ndarray  # [3, 3] intrinsics of the left camera (px)
    D_left: np.ndarray  # [N] distortion, OpenCV's order k1 k2 p1 p2 [k3 ...]
    K_right: np.ndarray  # [3, 3]
    D_right: np.ndarray  # [N]
    R: np.ndarray  # [3, 3] left camera's frame -> right camera's frame: x_r = R x_l + T
    T: np.ndarray  # [3] metres
    image_size: tuple  # (width, height) of the unrectified images


@dataclasses.dataclass(frozen=True)
class StereoCalibration:
    """A rectified pair's geometry: the left camera's intrinsics, the baseline and doffs.

    `cameras` (optional) holds the unrectified cameras when the file gave them; only
    `rectification.rectify_pair` reads it. `image_size` is (width, height) of the rectified
    images the numbers belong to, None when the file does not say.
    """

    fx: float  # px
    fy: float  # px
    cx: float  # px, left camera
    cy: float  # px
    baseline_m: float  # metres
    doffs: float = 0.0  # px: cx_right - cx_left
    image_size: Optional[tuple] = None  # (width, height)
    cameras: Optional[CameraPair] = None
    source: str = ""  # where the values came from (a file name, "options")

    def __post_init__(self):
        where = f"{self.source}: " if self.source else ""
        for name in ("fx", "fy", "cx", "cy", "baseline_m", "doffs"):
            v = getattr(self, name)
            try:
                x = float(v)
            except (TypeError, ValueError):
                raise CalibrationError(f"{where}{name} must be a number, got {v!r}") from None
            positive = name in ("fx", "fy", "baseline_m")
            if not math.isfinite(x) or (positive and x <= 0):
                what = {"fx": "focal length fx", "fy": "focal length fy",
                        "baseline_m": "baseline"}.get(name, name)
                raise CalibrationError(f"{where}{what} must be a "
                                       f"{'positive' if positive else 'finite'} number, got {x}")
            object.__setattr__(self, name, x)
        if self.image_size is not None:
            w, h = self.image_size
            if not (w > 0 and h > 0):
                raise CalibrationError(f"{where}image size {w} x {h} is not positive")

    def scaled(self, sx: float, sy: float) -> "StereoCalibration":
        """The calibration of the images resized by (sx, sy): pixel quantities scale, the
        baseline does not. The unrectified cameras are dropped (they describe other images)."""
        size = None
        if self.image_size is not None:
            size = (int(round(self.image_size[0] * sx)), int(round(self.image_size[1] * sy)))
        return dataclasses.replace(self, fx=self.fx * sx, fy=self.fy * sy, cx=self.cx * sx,
                                   cy=self.cy * sy, doffs=self.doffs * sx, image_size=size,
                                   cameras=None)


# ---------------------------------------------------------------------------- Middlebury


def parse_middlebury(text: str, name: str = "<calib.txt>") -> StereoCalibration:
    """Middlebury 2014 / ETH3D `calib.txt` text -> StereoCalibration (baseline mm -> m)."""
    cal = io.parse_calib(text, name)
    missing = [k for k in ("cam0", "baseline") if k not in cal]
    if missing:
        raise CalibrationError(f"{name}: Middlebury calib.txt needs {', '.join(missing)} "
                               f"(found {', '.join(sorted(cal)) or 'nothing'})")
    cams = {}
    for key in ("cam0", "cam1"):
        if key in cal:
            m = np.asarray(cal[key])
            if m.shape != (3, 3):
                raise CalibrationError(f"{name}: {key} must be a 3 x 3 matrix "
                                       f"[f 0 cx; 0 f cy; 0 0 1], got shape {m.shape}")
            cams[key] = m
    k0 = cams["cam0"]
    if "doffs" in cal:
        doffs = float(cal["doffs"])
    elif "cam1" in cams:
        doffs = float(cams["cam1"][0, 2] - k0[0, 2])
    else:
        raise CalibrationError(f"{name}: needs doffs or cam1 (the right camera's cx)")
    size = None
    if "width" in cal and "height" in cal:
        size = (int(cal["width"]), int(cal["height"]))
    return StereoCalibration(fx=float(k0[0, 0]), fy=float(k0[1, 1]), cx=float(k0[0, 2]),
                             cy=float(k0[1, 2]), baseline_m=float(cal["baseline"]) / 1000.0,
                             doffs=doffs, image_size=size, source=name)


# --------------------------------------------------------------------------------- KITTI


def _kitti_entries(text: str, name: str) -> dict:
    """`key: numbers` lines -> {key: float64 array}; lines of other values (calib_time) are
    skipped, and a line that is neither raises."""
    out = {}
    for lineno, line in enumerate(text.splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        if ":" not in line:
            raise CalibrationError(f"{name}:{lineno}: expected 'key: numbers', got {line[:60]!r}")
        key, value = (s.strip() for s in line.split(":", 1))
        try:
            out[key] = np.array([float(v) for v in value.split()], np.float64)
        except ValueError:
            if key == "calib_time":
                continue
            raise CalibrationError(f"{name}:{lineno}: cannot parse the numbers of {key!r}")
    return out


def _need(entries: dict, key: str, count: int, name: str) -> np.ndarray:
    v = entries[key]
    if v.size != count:
        raise CalibrationError(f"{name}: {key} needs {count} numbers, got {v.size}")
    return v


def _kitti_cameras(entries: dict, left: int, right: int, name: str) -> Optional[CameraPair]:
    keys = [f"{k}_{c:02d}" for c in (left, right) for k in ("K", "D", "R", "T", "S")]
    if not all(k in entries for k in keys):
        return None
    K = {c: _need(entries, f"K_{c:02d}", 9, name).reshape(3, 3) for c in (left, right)}
    D = {c: entries[f"D_{c:02d}"] for c in (left, right)}
    R = {c: _need(entries, f"R_{c:02d}", 9, name).reshape(3, 3) for c in (left, right)}
    T = {c: _need(entries, f"T_{c:02d}", 3, name) for c in (left, right)}
    size = _need(entries, f"S_{left:02d}", 2, name)
    # Each camera is given relative to camera 0 (x_c = R_c x_0 + T_c); chain the two.
    r = R[right] @ R[left].T
    return CameraPair(K_left=K[left], D_left=D[left], K_right=K[right], D_right=D[right],
                      R=r, T=T[right] - r @ T[left],
                      image_size=(int(round(size[0])), int(round(size[1]))))


def parse_kitti(text: str, name: str = "<kitti calib>",
                cameras: Sequence[int] = (2, 3)) -> StereoCalibration:
    """KITTI calibration text -> StereoCalibration of the cameras (left, right).

    Reads calib_cam_to_cam.txt (P_rect_0L / P_rect_0R, S_rect_0L, and K_/D_/R_/T_/S_ of both
    cameras when present) or the per-frame form (`PL:` / `PR:` lines). cameras: KITTI's
    camera numbers, (2, 3) the colour pair (image_2 / image_3, colored_0 / colored_1),
    (0, 1) the grey pair.
    """
    left, right = (int(c) for c in cameras)
    entries = _kitti_entries(text, name)
    proj = {}
    for c in (left, right):
        for key in (f"P_rect_{c:02d}", f"P{c}"):
            if key in entries:
                proj[c] = _need(entries, key, 12, name).reshape(3, 4)
                break
        else:
            raise CalibrationError(
                f"{name}: no projection matrix of camera {c} (expected P_rect_{c:02d}: in a "
                f"calib_cam_to_cam.txt or P{c}: in a per-frame calib file; found "
                f"{', '.join(sorted(entries)) or 'nothing'})")
    pl, pr = proj[left], proj[right]
    f = float(pl[0, 0])
    if not f > 0:
        raise CalibrationError(f"{name}: camera {left}'s focal length {f} is not positive")
    if abs(pr[0, 0] - f) > 1e-6 * f or abs(pr[1, 2] - pl[1, 2]) > 1e-3:
        raise CalibrationError(f"{name}: cameras {left} and {right} are not a rectified pair "
                               f"(focal lengths {f} / {pr[0, 0]}, cy {pl[1, 2]} / {pr[1, 2]})")
    baseline = float(pl[0, 3] - pr[0, 3]) / f
    if not baseline > 0:
        raise CalibrationError(f"{name}: camera {right} is not to the right of camera {left} "
                               f"(baseline {baseline:.4f} m from P[0, 3]): swap the cameras")
    size = None
    key = f"S_rect_{left:02d}"
    if key in entries:
        s = _need(entries, key, 2, name)
        size = (int(round(s[0])), int(round(s[1])))
    return StereoCalibration(fx=f, fy=float(pl[1, 1]), cx=float(pl[0, 2]), cy=float(pl[1, 2]),
                             baseline_m=baseline, doffs=float(pr[0, 2] - pl[0, 2]),
                             image_size=size, cameras=_kitti_cameras(entries, left, right, name),
                             source=name)


# --------------------------------------------------------------------------------- plain

_COMMENT = re.compile(r"#.*$", re.MULTILINE)


def parse_plain(text: str, name: str = "<calib>") -> StereoCalibration:
    """`fx fy cx cy baseline [doffs]` (px, px, px, px, metres, px) -> StereoCalibration."""
    tokens = [t for t in re.split(r"[\s,;]+", _COMMENT.sub("", text)) if t]
    try:
        numbers = [float(t) for t in tokens]
    except ValueError:
        bad = next(t for t in tokens if not _is_number(t))
        raise CalibrationError(f"{name}: the plain form holds only numbers "
                               f"(fx fy cx cy baseline [doffs]), found {bad[:40]!r}") from None
    if len(numbers) not in (5, 6):
        raise CalibrationError(f"{name}: expected 5 or 6 numbers fx fy cx cy baseline [doffs] "
                               f"(baseline in metres), got {len(numbers)}")
    fx, fy, cx, cy, b = numbers[:5]
    return StereoCalibration(fx=fx, fy=fy, cx=cx, cy=cy, baseline_m=b,
                             doffs=numbers[5] if len(numbers) == 6 else 0.0, source=name)


def _is_number(t: str) -> bool:
    try:
        float(t)
        return True
    except ValueError:
        return False


# ------------------------------------------------------------------------------ any file

_MIDDLEBURY = re.compile(r"^\s*cam0\s*=", re.MULTILINE)
_KITTI = re.compile(r"^\s*(P_rect_\d\d|P\d)\s*:", re.MULTILINE)


def parse_calibration(text: str, name: str = "<calib>") -> StereoCalibration:
    """Calibration text in any of the module's formats, told apart by their keys."""
    if _MIDDLEBURY.search(text):
        return parse_middlebury(text, name)
    if _KITTI.search(text):
        return parse_kitti(text, name)
    body = _COMMENT.sub("", text)
    if body.strip() and all(_is_number(t) for t in re.split(r"[\s,;]+", body) if t):
        return parse_plain(text, name)
    raise CalibrationError(
        f"{name}: cannot tell the calibration format: expected Middlebury's calib.txt "
        f"(cam0=, cam1=, doffs=, baseline= in mm), KITTI's calib_cam_to_cam.txt "
        f"(P_rect_02:, P_rect_03:) or per-frame calib (P2:, P3:), or the numbers "
        f"fx fy cx cy baseline [doffs] (baseline in metres)")


def read_calibration(path) -> StereoCalibration:
    """Reads a calibration file in any of the module's formats."""
    name = os.fspath(path)
    if not os.path.exists(name):
        raise FileNotFoundError(f"{name}: no such calibration file")
    if os.path.isdir(name):
        raise CalibrationError(f"{name}: is a directory, expected a calibration file")
    with open(name, "rb") as f:
        data = f.read()
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        raise CalibrationError(f"{name}: not a text file") from None
    return parse_calibration(text, name)


def calibration_from_options(path=None, *, fx=None, fy=None, cx=None, cy=None, baseline=None,
                             doffs=None, image_size=None) -> Optional[StereoCalibration]:
    """The calibration the tool's options describe, or None when they give none.

    path: a calibration file; the numbers, where given, override its values. Without a file,
    fx and baseline (metres) are needed; fy defaults to fx, cx and cy to the image centre
    ((W - 1) / 2, (H - 1) / 2, needs image_size = (width, height)), doffs to 0.
    """
    given = {k: v for k, v in dict(fx=fx, fy=fy, cx=cx, cy=cy, baseline=baseline,
                                   doffs=doffs).items() if v is not None}
    if path is not None:
        calib = read_calibration(path)
        if given:
            fields = {("baseline_m" if k == "baseline" else k): v for k, v in given.items()}
            calib = dataclasses.replace(calib, **fields,
                                        source=f"{calib.source} with --{', --'.join(given)}")
        return calib
    if not given:
        return None
    missing = [k for k, v in (("--fx", fx), ("--baseline", baseline)) if v is None]
    if missing:
        raise CalibrationError(f"a calibration from options needs {' and '.join(missing)} "
                               f"(or --calib FILE)")
    if (cx is None or cy is None) and image_size is None:
        raise CalibrationError("--cx and --cy default to the image centre, which needs the "
                               "image size")
    w, h = image_size if image_size is not None else (None, None)
    return StereoCalibration(
        fx=float(fx), fy=float(fy if fy is not None else fx),
        cx=float(cx if cx is not None else (w - 1) / 2.0),
        cy=float(cy if cy is not None else (h - 1) / 2.0),
        baseline_m=float(baseline), doffs=float(doffs or 0.0), source="options")


def match_image_size(calib: StereoCalibration, width: int, height: int):
    """The calibration for a (width x height) pair, and a warning when its size differs.

    Returns (calibration, message or None). A pair whose size is the calibration's scaled
    alike in both directions (within 1 %, e.g. a half-size Middlebury pair) gets the scaled
    intrinsics; any other difference (cropped images?) keeps the values as given.
    """
    if calib.image_size is None or tuple(calib.image_size) == (width, height):
        return calib, None
    cw, ch = calib.image_size
    sx, sy = width / cw, height / ch
    where = f"{calib.source}: " if calib.source else ""
    if abs(sx - sy) <= 0.01 * max(sx, sy):
        return calib.scaled(sx, sy), (
            f"warning: {where}the calibration is for {cw} x {ch} images, the pair is "
            f"{width} x {height}: its focal length, principal point and doffs were scaled by "
            f"{sx:.4g} (the baseline stays {calib.baseline_m:.4g} m)")
    return calib, (
        f"warning: {where}the calibration is for {cw} x {ch} images, the pair is {width} x "
        f"{height} (not a uniform scaling): depth and points use the calibration as given, "
        f"which is right only if the images were cropped without moving the principal point")
