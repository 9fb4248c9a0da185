"""Readers and writers for the stereo benchmarks' file formats (NumPy only).

Conventions: images come back as RGB uint8 [H, W, 3]; disparities as float32 [H, W],
positive, left-referenced, in pixels. Every error names the file and what was wrong.

PFM (Scene Flow, Middlebury, ETH3D): a text header "Pf" (1 channel) or "PF" (3 channels),
"W H", and a scale whose sign gives the byte order (negative = little endian), followed by
float32 rows stored bottom to top.

KITTI disparity PNG: one-channel uint16, disparity = value / 256, value 0 = no ground truth
(or no estimate). Valid disparities are never written as 0 (the devkit writes
max(round(256 d), 1)).

Middlebury / ETH3D calib.txt: `key=value` lines (cam0, cam1, doffs, baseline, width, height,
ndisp, isint, vmin, vmax, dyavg, dymax); matrices are written `[a b c; d e f; g h i]`.
"""

from __future__ import annotations

import os
import re
import warnings
from typing import Union

import cv2
import numpy as np

PathLike = Union[str, os.PathLike]


class StereoIOError(ValueError):
    """A stereo file is missing, unreadable, truncated or in the wrong format."""


def _read_bytes(path: PathLike) -> bytes:
    path = os.fspath(path)
    if not os.path.exists(path):
        raise FileNotFoundError(f"{path}: no such file")
    if os.path.isdir(path):
        raise StereoIOError(f"{path}: is a directory, expected a file")
    with open(path, "rb") as f:
        return f.read()


def _atomic_write(path: PathLike, data: bytes) -> None:
    path = os.fspath(path)
    d = os.path.dirname(os.path.abspath(path))
    os.makedirs(d, exist_ok=True)
    tmp = f"{path}.tmp-{os.getpid()}"
    with open(tmp, "wb") as f:
        f.write(data)
    os.replace(tmp, path)


# ----------------------------------------------------------------------------------- PFM


def parse_pfm(data: bytes, name: str = "<bytes>") -> np.ndarray:
    """Decodes PFM bytes to float32 [H, W] (Pf) or [H, W, 3] (PF), top row first."""
    pos = 0
    tokens = []
    # Three header tokens (type, "W H" counts as two, scale), each ended by whitespace; the
    # binary data starts right after the single whitespace character ending the scale.
    while len(tokens) < 4:
        while pos < len(data) and data[pos : pos + 1].isspace():
            pos += 1
        start = pos
        while pos < len(data) and not data[pos : pos + 1].isspace():
            pos += 1
        if start == pos:
            raise StereoIOError(f"{name}: truncated PFM header")
        tokens.append(data[start:pos])
        if len(tokens) == 1 and tokens[0] not in (b"PF", b"Pf"):
            raise StereoIOError(f"{name}: not a PFM file (header {tokens[0][:8]!r}, expected PF or Pf)")
    pos += 1  # the single whitespace after the scale
    channels = 3 if tokens[0] == b"PF" else 1
    try:
        width, height = int(tokens[1]), int(tokens[2])
        scale = float(tokens[3])
    except ValueError as e:
        raise StereoIOError(f"{name}: malformed PFM header {tokens!r}") from e
    if width <= 0 or height <= 0:
        raise StereoIOError(f"{name}: PFM size {width} x {height} is not positive")
    if scale == 0.0 or not np.isfinite(scale):
        raise StereoIOError(f"{name}: PFM scale {scale} must be a finite non-zero number")
    dtype = np.dtype("<f4") if scale < 0 else np.dtype(">f4")
    count = width * height * channels
    need = count * 4
    have = len(data) - pos
    if have < need:
        raise StereoIOError(
            f"{name}: truncated PFM data: {have} bytes after the header, expected {need} "
            f"for {width} x {height} x {channels}"
        )
    arr = np.frombuffer(data, dtype=dtype, count=count, offset=pos).astype(np.float32)
    shape = (height, width, 3) if channels == 3 else (height, width)
    return np.ascontiguousarray(np.flipud(arr.reshape(shape)))


def read_pfm(path: PathLike) -> np.ndarray:
    """Reads a PFM file: float32 [H, W] (Pf) or [H, W, 3] (PF), top row first."""
    return parse_pfm(_read_bytes(path), os.fspath(path))


def encode_pfm(array: np.ndarray, *, little_endian: bool = True) -> bytes:
    """Encodes float32 [H, W] or [H, W, 3] as PFM bytes."""
    a = np.asarray(array)
    if a.ndim == 2:
        kind = b"Pf"
    elif a.ndim == 3 and a.shape[2] == 3:
        kind = b"PF"
    elif a.ndim == 3 and a.shape[2] == 1:
        a, kind = a[..., 0], b"Pf"
    else:
        raise ValueError(f"PFM holds [H, W] or [H, W, 3] arrays, got shape {a.shape}")
    h, w = a.shape[:2]
    dtype = np.dtype("<f4") if little_endian else np.dtype(">f4")
    scale = b"-1.0" if little_endian else b"1.0"
    body = np.flipud(a).astype(dtype).tobytes()
    return kind + b"\n" + f"{w} {h}".encode() + b"\n" + scale + b"\n" + body


def write_pfm(path: PathLike, array: np.ndarray, *, little_endian: bool = True) -> None:
    """Writes float32 [H, W] or [H, W, 3] to a PFM file (atomically)."""
    _atomic_write(path, encode_pfm(array, little_endian=little_endian))


# --------------------------------------------------------------------------- KITTI PNG


def _decode_png16(path: PathLike) -> np.ndarray:
    data = _read_bytes(path)
    name = os.fspath(path)
    if not data:
        raise StereoIOError(f"{name}: empty file")
    # libpng reports truncation as a warning and may return a partial image, so check the
    # end of the stream: every PNG ends with an IEND chunk.
    if data[:8] == b"\x89PNG\r\n\x1a\n" and b"IEND" not in data[-12:]:
        raise StereoIOError(f"{name}: truncated PNG (no IEND chunk at the end)")
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise StereoIOError(f"{name}: not a readable image")
    return img


def read_kitti_disparity(path: PathLike) -> tuple[np.ndarray, np.ndarray]:
    """Reads a KITTI disparity PNG.

    Returns:
      (disp float32 [H, W] in pixels, valid bool [H, W]); disp is 0 where invalid.
    """
    raw = _decode_png16(path)
    name = os.fspath(path)
    if raw.dtype != np.uint16:
        raise StereoIOError(f"{name}: KITTI disparity must be a uint16 PNG, got {raw.dtype}")
    if raw.ndim != 2:
        raise StereoIOError(f"{name}: KITTI disparity must have one channel, got shape {raw.shape}")
    valid = raw > 0
    disp = raw.astype(np.float32) / 256.0
    return disp, valid


def encode_kitti_disparity(disp: np.ndarray) -> np.ndarray:
    """float disparities -> the uint16 KITTI encoding; non-finite or <= 0 becomes 0 (invalid)."""
    d = np.asarray(disp, dtype=np.float64)
    if d.ndim != 2:
        raise ValueError(f"disparity must be [H, W], got shape {d.shape}")
    ok = np.isfinite(d) & (d > 0)
    top = 65535 / 256.0
    if np.any(d[ok] > top):
        warnings.warn(f"disparities above {top:.2f} px cannot be stored in a KITTI PNG; clipped")
    v = np.where(ok, np.clip(np.round(np.where(ok, d, 0) * 256.0), 1, 65535), 0)
    return v.astype(np.uint16)


def write_kitti_disparity(path: PathLike, disp: np.ndarray) -> None:
    """Writes a KITTI disparity PNG (uint16, 256 d; valid pixels never 0), atomically."""
    enc = encode_kitti_disparity(disp)
    ok, buf = cv2.imencode(".png", enc)
    if not ok:
        raise StereoIOError(f"{os.fspath(path)}: PNG encoding failed")
    _atomic_write(path, buf.tobytes())


# ------------------------------------------------------------------------------ images


def to_rgb_uint8(img: np.ndarray, name: str = "<array>", *, bgr: bool = False) -> np.ndarray:
    """Any decoded image -> RGB uint8 [H, W, 3] (grey expanded, alpha dropped, 16-bit scaled)."""
    a = np.asarray(img)
    if a.ndim == 2:
        a = a[..., None]
    if a.ndim != 3 or a.shape[2] not in (1, 3, 4):
        raise StereoIOError(f"{name}: expected a grey, RGB or RGBA image, got shape {a.shape}")
    if a.dtype == np.uint16:
        a = (a.astype(np.uint32) * 255 + 32767) // 65535
        a = a.astype(np.uint8)
    elif a.dtype != np.uint8:
        if np.issubdtype(a.dtype, np.floating) and a.size and np.nanmax(a) <= 1.0:
            a = np.clip(np.round(np.nan_to_num(a) * 255.0), 0, 255).astype(np.uint8)
        else:
            raise StereoIOError(f"{name}: unsupported image dtype {a.dtype}")
    if a.shape[2] == 4:
        a = a[..., :3]
    if bgr and a.shape[2] == 3:
        a = a[..., ::-1]
    if a.shape[2] == 1:
        a = np.repeat(a, 3, axis=2)
    return np.ascontiguousarray(a)


def _jpeg_end(data: bytes):
    """Offset just past the JPEG's end-of-image marker, or None when it is truncated.

    Walks the marker segments from SOI; entropy-coded data after each SOS is skipped to the
    next marker that is not a stuffed byte (FF 00), a restart marker (FF D0-D7) or fill
    (FF FF). Bytes after EOI (appended by some phones and editors) are not looked at.
    """
    n = len(data)
    if n < 4 or data[0] != 0xFF or data[1] != 0xD8:
        return None
    i = 2
    while i < n:
        if data[i] != 0xFF:
            return None  # not at a marker: corrupt
        while i < n and data[i] == 0xFF:
            i += 1
        if i >= n:
            return None
        m = data[i]
        i += 1
        if m == 0xD9:
            return i
        if m == 0x01 or 0xD0 <= m <= 0xD7:
            continue  # standalone markers
        if i + 2 > n:
            return None
        length = (data[i] << 8) | data[i + 1]
        if length < 2:
            return None
        i += length
        if m == 0xDA:  # start of scan: skip the entropy-coded data
            while True:
                j = data.find(b"\xff", i)
                if j < 0 or j + 1 >= n:
                    return None
                nxt = data[j + 1]
                if nxt == 0x00 or 0xD0 <= nxt <= 0xD7:
                    i = j + 2
                    continue
                if nxt == 0xFF:
                    i = j + 1
                    continue
                i = j
                break
    return None


def read_image(path: PathLike) -> np.ndarray:
    """Reads an image file as RGB uint8 [H, W, 3].

    Grayscale images are expanded to 3 channels, 16-bit images scaled to 8 bits and an alpha
    channel dropped; each conversion is reported with a warning that names the file.
    """
    name = os.fspath(path)
    data = _read_bytes(path)
    if not data:
        raise StereoIOError(f"{name}: empty file")
    if data[:8] == b"\x89PNG\r\n\x1a\n" and b"IEND" not in data[-12:]:
        raise StereoIOError(f"{name}: truncated PNG (no IEND chunk at the end)")
    if data[:2] == b"\xff\xd8":
        end = _jpeg_end(data)
        if end is None:
            raise StereoIOError(f"{name}: truncated JPEG (no end-of-image marker)")
        if end < len(data):  # bytes after the image (some phones append data there)
            data = data[:end]
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise StereoIOError(f"{name}: not a readable image")
    if img.ndim == 2 or (img.ndim == 3 and img.shape[2] == 1):
        warnings.warn(f"{name}: grayscale image expanded to 3 channels", stacklevel=2)
    if img.dtype == np.uint16:
        warnings.warn(f"{name}: 16-bit image scaled to 8 bits", stacklevel=2)
    if img.ndim == 3 and img.shape[2] == 4:
        warnings.warn(f"{name}: alpha channel dropped", stacklevel=2)
    return to_rgb_uint8(img, name, bgr=True)


def write_image(path: PathLike, rgb: np.ndarray) -> None:
    """Writes an RGB uint8 [H, W, 3] (or grey [H, W]) array as PNG, atomically."""
    a = np.asarray(rgb)
    if a.ndim == 3:
        a = a[..., ::-1]
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(a))
    if not ok:
        raise StereoIOError(f"{os.fspath(path)}: PNG encoding failed")
    _atomic_write(path, buf.tobytes())


def read_stereo_pair(left_path: PathLike, right_path: PathLike) -> tuple[np.ndarray, np.ndarray]:
    """Reads two images and checks that their sizes agree."""
    left, right = read_image(left_path), read_image(right_path)
    if left.shape != right.shape:
        raise StereoIOError(
            f"stereo pair sizes differ: {os.fspath(left_path)} is {left.shape[1]}x{left.shape[0]}, "
            f"{os.fspath(right_path)} is {right.shape[1]}x{right.shape[0]} (width x height)"
        )
    return left, right


# ------------------------------------------------------------------------- calib.txt

_MATRIX = re.compile(r"^\[(.*)\]$")


def parse_calib(text: str, name: str = "<calib>") -> dict:
    """Parses Middlebury / ETH3D `calib.txt` text into a dict.

    Matrices (`cam0`, `cam1`) become float64 [3, 3] arrays; `ndisp`, `width`, `height`,
    `isint`, `vmin`, `vmax` become ints when integral; everything else floats.
    """
    out: dict = {}
    for lineno, line in enumerate(text.splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        if "=" not in line:
            raise StereoIOError(f"{name}:{lineno}: expected key=value, got {line!r}")
        key, value = (s.strip() for s in line.split("=", 1))
        m = _MATRIX.match(value)
        try:
            if m:
                rows = [r.split() for r in m.group(1).split(";")]
                out[key] = np.array(rows, dtype=np.float64)
            else:
                f = float(value)
                out[key] = int(f) if f.is_integer() and key in (
                    "ndisp", "width", "height", "isint", "vmin", "vmax") else f
        except ValueError as e:
            raise StereoIOError(f"{name}:{lineno}: cannot parse value of {key!r}: {value!r}") from e
    return out


def read_calib(path: PathLike) -> dict:
    """Reads a Middlebury / ETH3D `calib.txt`."""
    data = _read_bytes(path)
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as e:
        raise StereoIOError(f"{os.fspath(path)}: calib file is not text") from e
    return parse_calib(text, os.fspath(path))
