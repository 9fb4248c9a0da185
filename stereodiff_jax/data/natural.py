"""Stereo pairs with natural image statistics and exact disparity, from bundled photographs.

Three scene families, all rendered by one exact layered renderer (`render_layers`):

- "objects" (FlyingThings3D-like): a background surface and tens of foreground objects
  (ellipses, polygons, boxes, thin bars and rings), each a planar or curved disparity
  surface textured with its own crop of a photograph (random scale, rotation, flip and
  colour). Objects overlap in depth and occlude each other consistently.
- "single_image" (after Watson et al., ECCV 2020, "Learning Stereo from Single Images"):
  ONE photograph is the left view; a random layered disparity map (the same layers) says
  how far each part of it moves; the right view shows the photograph warped by that map,
  and what the left view hides but the right view sees (disocclusions) is filled from
  another photograph.
- "outdoor" (a driving camera): a ground plane from the bottom of the frame to a horizon,
  its disparity a ramp over the scene's whole range, textured in perspective (lane marks,
  shadows); a far background; vehicles, poles, signs, trunks standing on the road at the
  row where its disparity equals theirs, sized by their disparity (metres x d / B); side
  façades receding to the vanishing point; the exposure of a dark scene, a gain difference
  between the two cameras and sensor noise (`render_natural`); with `specular`, highlights
  on the road and on things that sit at their own disparity, not the surface's
  (`specular_highlights`).

The photographs are the ones scikit-image and matplotlib install (`PHOTOS`): never the
Middlebury Motorcycle pair scikit-image also ships, nor anything of the evaluation sets.

Rendering is exact by construction. Every layer k is a surface x -> d_k(x, y) on the left
view's canvas (the frame widened by D on the right, so the right view's content exists),
with |d d_k / dx| <= 0.5. The left view shows, at each pixel, the layer with the largest
disparity among those covering it (the nearest surface). The right pixel (x_r, y) sees layer
k at the left coordinate x_l solving x_l - d_k(x_l, y) = x_r (a contraction, solved by
fixed-point iteration to < 1e-4 px), and shows the nearest layer among those whose mask
holds x_l. So right(x - d(x)) = left(x) wherever the left pixel is visible in both views
(`noc`), up to the texture's bilinear interpolation. Specular highlights are the one
view-dependent term: they are added to the views, never to the disparity, which stays the
surfaces' (what a LiDAR measures).

Everything is a pure function of (seed, index).
"""

from __future__ import annotations

import dataclasses
import functools
import os
from typing import Optional

import cv2
import numpy as np

# (package, file) of every photograph used: natural scenes, objects, textures, micrographs
# (not skimage's colour wheel, motion-blurred clock or near-uniform fundus photograph).
PHOTOS = (
    ("skimage", "astronaut.png"), ("skimage", "brick.png"), ("skimage", "camera.png"),
    ("skimage", "cell.png"), ("skimage", "chelsea.png"), ("skimage", "coffee.png"),
    ("skimage", "coins.png"), ("skimage", "grass.png"),
    ("skimage", "gravel.png"), ("skimage", "hubble_deep_field.jpg"), ("skimage", "ihc.png"),
    ("skimage", "moon.png"), ("skimage", "page.png"), ("skimage", "retina.jpg"),
    ("skimage", "rocket.jpg"), ("skimage", "text.png"),
    ("matplotlib", "grace_hopper.jpg"), ("matplotlib", "Minduka_Present_Blue_Pack.png"),
)
FAMILIES = ("objects", "single_image", "outdoor")
# a baseline for sizing outdoor objects: a thing w metres wide at disparity d is w d / B px
OUTDOOR_BASELINE_M = 0.54


def _photo_path(package: str, name: str) -> str:
    if package == "skimage":
        import skimage.data

        return os.path.join(os.path.dirname(skimage.data.__file__), name)
    import matplotlib

    return os.path.join(matplotlib.get_data_path(), "sample_data", name)


_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _without_icc_profile(data: bytes) -> bytes:
    """A PNG file's bytes without its iCCP chunk (anything else: unchanged).

    One bundled photograph (scikit-image's page.png) carries a colour profile whose rendering
    intent libpng rejects with a "libpng warning: iCCP" line on every load; the profile does
    not change the decoded pixels, so it is dropped before decoding. Chunks are
    (length, type, data, CRC); the others are copied byte for byte."""
    if not data.startswith(_PNG_SIGNATURE):
        return data
    out, pos = [data[:8]], 8
    while pos + 12 <= len(data):
        n = int.from_bytes(data[pos:pos + 4], "big")
        end = pos + 12 + n
        if data[pos + 4:pos + 8] != b"iCCP":
            out.append(data[pos:end])
        pos = end
    return b"".join(out)


PHOTO_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")


def photo_files(folder: str) -> list:
    """The image files under `folder` (any depth, sorted), for `photos=folder`."""
    if not os.path.isdir(folder):
        raise ValueError(f"data.photos = {folder!r} is not a folder")
    files = sorted(os.path.join(root, n) for root, _, names in os.walk(folder)
                   for n in names if n.lower().endswith(PHOTO_SUFFIXES))
    if not files:
        raise ValueError(f"data.photos = {folder!r} holds no image files "
                         f"({', '.join(PHOTO_SUFFIXES)})")
    return files


@functools.lru_cache(maxsize=4)
def photo_bank(folder: str = "") -> tuple:
    """The photographs textures are cut from, as float32 RGB [h, w, 3] in [0, 255] (grey
    ones expanded, 16-bit ones scaled to 8 bits), each at most 512 px on its longer side:
    the bundled ones (`PHOTOS`), or with `folder` every image file under it instead (a
    user's own collection; about 2.4 MB of memory per photograph). Loaded once per process."""
    if folder:
        paths = [(path, None) for path in photo_files(folder)]
    else:
        paths = [(_photo_path(package, name), package) for package, name in PHOTOS]
    out = []
    for path, package in paths:
        try:
            with open(path, "rb") as f:
                data = f.read()
        except OSError:
            data = b""
        img = cv2.imdecode(np.frombuffer(_without_icc_profile(data), np.uint8),
                           cv2.IMREAD_COLOR) if data else None
        if img is None and package is not None:
            raise FileNotFoundError(f"bundled photograph {path} ({package}) is missing or "
                                    "unreadable: reinstall the package")
        if img is None:
            raise ValueError(f"data.photos: {path} is not a readable image")
        img = img[..., ::-1].astype(np.float32)
        f = 512.0 / max(img.shape[:2])
        if f < 1:
            img = cv2.resize(img, None, fx=f, fy=f, interpolation=cv2.INTER_AREA)
        out.append(np.ascontiguousarray(img))
    return tuple(out)


@functools.lru_cache(maxsize=None)
def _is_grey(index: int, folder: str = "") -> bool:
    """Whether photograph `index` of the bank is grey (its colours within 2 grey levels of
    their mean on average)."""
    src = photo_bank(folder)[index]
    return float(np.abs(src - src.mean(-1, keepdims=True)).mean()) < 2.0


def photo_texture(rng: np.random.Generator, h: int, w: int, *,
                  low_contrast: float = 0.0, window=None, photos: str = "") -> np.ndarray:
    """A random view of a random photograph: float32 [h, w, 3] in [0, 255].

    Scale 2^U(-1, 0.7) source pixels per texture pixel, rotation U(-45, 45) degrees half of the time,
    random flips, a random crop position (reflected at the photograph's borders), then
    colour: channel permutation, per-channel gains U(0.6, 1.4), saturation U(0.3, 1.3),
    a tint for grey photographs, and with probability `low_contrast` contrast x
    U_log(0.05, 0.3) (weak texture).

    window: (y0, y1, x0, x1), only that part of the [h, w] texture ([y1 - y0, x1 - x0, 3]);
    the same random draws, so the window shows the pixels the whole texture has there (the
    grey test and the weak-texture mean are taken over the window).
    photos: a folder of the user's photographs instead of the bundled ones (`photo_bank`)."""
    bank = photo_bank(photos)
    pick = int(rng.integers(len(bank)))
    src = bank[pick]
    sh, sw = src.shape[:2]
    scale = float(2.0 ** rng.uniform(-1.0, 0.7))  # source px per output px
    angle = float(np.radians(rng.uniform(-45, 45))) if rng.uniform() < 0.5 else 0.0
    flip = -1.0 if rng.uniform() < 0.5 else 1.0
    cx, cy = rng.uniform(0, sw), rng.uniform(0, sh)
    # output (u, v) -> source (x, y) = scale R(angle) diag(flip, 1) (u - w/2, v - h/2) + (cx, cy)
    ca, sa = np.cos(angle) * scale, np.sin(angle) * scale
    A = np.array([[ca * flip, -sa], [sa * flip, ca]])
    t = np.array([cx, cy]) - A @ np.array([w / 2.0, h / 2.0])
    y0, y1, x0, x1 = (0, h, 0, w) if window is None else (int(v) for v in window)
    t = t + A @ np.array([x0, y0], np.float64)  # output (u, v) of the window is (u + x0, v + y0)
    M = np.concatenate([A, t[:, None]], 1)
    tex = cv2.warpAffine(src, M, (x1 - x0, y1 - y0),
                         flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                         borderMode=cv2.BORDER_REFLECT_101)
    tex = tex[..., rng.permutation(3)]
    grey = tex.mean(-1, keepdims=True)
    if _is_grey(pick, photos):  # a grey photograph: tint it
        tex = grey * rng.uniform(0.5, 1.2, 3).astype(np.float32)
    else:
        sat = np.float32(rng.uniform(0.3, 1.3))
        tex = grey + sat * (tex - grey)
    tex = tex * rng.uniform(0.6, 1.4, 3).astype(np.float32)
    if low_contrast and rng.uniform() < low_contrast:
        mean = tex.mean(axis=(0, 1), keepdims=True)
        tex = mean + np.float32(np.exp(rng.uniform(np.log(0.05), np.log(0.3)))) * (tex - mean)
    return np.clip(tex, 0, 255).astype(np.float32)


@dataclasses.dataclass
class Layer:
    """One surface: a mask on the canvas [H, Wc] (bool), its disparity
    d(x, y) = d0 + b (x - cx) + c (y - cy) + q ((x - cx)^2 / r^2 + (y - cy)^2 / r^2)
    and a texture on the canvas [H, Wc, 3] (float32)."""

    mask: np.ndarray
    d0: float
    x0: float = -np.inf  # the mask's column range: d is held constant in x outside it, so
    x1: float = np.inf   # the right view's fixed-point iteration stays a contraction
    b: float = 0.0
    c: float = 0.0
    q: float = 0.0
    cx: float = 0.0
    cy: float = 0.0
    r: float = 1.0
    texture: Optional[np.ndarray] = None
    origin: tuple = (0, 0)  # the canvas (row, column) of texture[0, 0]: a texture may cover
    #                         only a window of the canvas that holds the mask

    def disparity(self, x, y):
        dx, dy = np.clip(x, self.x0, self.x1) - self.cx, y - self.cy
        return (self.d0 + self.b * dx + self.c * dy
                + self.q * (dx * dx + dy * dy) / (self.r * self.r))

    @functools.cached_property
    def box(self):
        """The mask's bounding box (y0, y1, x0, x1) on the canvas, ends exclusive; None when
        the mask is empty. Computed once: a layer's mask is never changed."""
        rows = np.flatnonzero(self.mask.any(1))
        if len(rows) == 0:
            return None
        cols = np.flatnonzero(self.mask[rows[0]:rows[-1] + 1].any(0))
        return int(rows[0]), int(rows[-1]) + 1, int(cols[0]), int(cols[-1]) + 1

    def left_x(self, xr, y, iterations: int = 24):
        """The left coordinate x_l with x_l - d(x_l, y) = x_r (float32, like xr).

        g(x) = x - d(clip(x, x0, x1), y) increases strictly (|d d / dx| <= 0.5), so the
        solution is unique. A layer without curvature (q = 0) is linear in x between x0 and
        x1 and constant outside: solved in closed form on the piece that holds it. A curved
        one by the fixed-point iteration x <- x_r + d(x, y), a contraction of factor 0.5 or
        less, stopped when a sweep moves no pixel by 1e-5 px."""
        if self.q == 0.0:
            xr64, y64 = xr.astype(np.float64), y.astype(np.float64)
            xl = (xr64 + self.d0 - self.b * self.cx + self.c * (y64 - self.cy)) / (1.0 - self.b)
            if np.isfinite(self.x0):
                d0 = self.disparity(np.float64(self.x0), y64)
                xl = np.where(xr64 < self.x0 - d0, xr64 + d0, xl)
            if np.isfinite(self.x1):
                d1 = self.disparity(np.float64(self.x1), y64)
                xl = np.where(xr64 > self.x1 - d1, xr64 + d1, xl)
            return xl.astype(np.float32)
        xl = xr + np.float32(self.d0)
        for _ in range(iterations):
            nxt = xr + self.disparity(xl, y)
            done = float(np.abs(nxt - xl).max(initial=0.0)) < 1e-5
            xl = nxt
            if done:
                break
        return xl.astype(np.float32)

    def texels(self, ys, xs):
        """The texture at integer canvas pixels (ys, xs), [N, 3]."""
        return self.texture[ys - self.origin[0], xs - self.origin[1]]


def _nearest_layer(layers, H: int, Wc: int):
    """The left view's z-buffer on the canvas: (disparity, index) of the covering layer with
    the largest disparity at each pixel."""
    best = np.full((H, Wc), -np.inf, np.float32)
    idx = np.full((H, Wc), -1, np.int32)
    for k, lay in enumerate(layers):
        box = lay.box
        if box is None:
            continue
        y0, y1, x0, x1 = box
        ys, xs = np.mgrid[y0:y1, x0:x1].astype(np.float32)
        d = lay.disparity(xs, ys).astype(np.float32)
        b, i = best[y0:y1, x0:x1], idx[y0:y1, x0:x1]  # views: written in place
        take = lay.mask[y0:y1, x0:x1] & (d > b)
        b[take], i[take] = d[take], k
    return best, idx


def render_layers(layers, height: int, width: int, *, iterations: int = 24):
    """The exact two-view rendering of `layers` (see the module docstring).

    Each layer is solved only where it can appear: the left view on its mask's bounding box,
    the right view on those rows and on the columns x_r = x_l - d that its box's disparities
    can reach (what the layer covers elsewhere is hidden by construction).

    Returns dict(left float32 [H, W, 3], right float32 [H, W, 3], disp float32 [H, W],
    noc bool [H, W]: left pixels visible in the right view, inside its frame).
    """
    H, W = height, width
    Wc = layers[0].mask.shape[1]
    best_l, id_l = _nearest_layer(layers, H, Wc)  # the left view
    # right view: per layer, the left coordinate it shows at each right pixel
    best_r = np.full((H, W), -np.inf, np.float32)
    id_r = np.full((H, W), -1, np.int32)
    xl_r = np.zeros((H, W), np.float32)
    boxes = [lay.box for lay in layers]
    for k, (lay, box) in enumerate(zip(layers, boxes)):
        if box is None:
            continue
        y0, y1, bx0, bx1 = box
        ys, xs = np.mgrid[y0:y1, bx0:bx1].astype(np.float32)
        d_box = lay.disparity(xs, ys)  # d(x_l) for any x_l in the box, clipped or not
        c0 = max(0, int(np.floor(bx0 - 0.5 - float(d_box.max()))) - 2)
        c1 = min(W, int(np.ceil(bx1 - 0.5 - float(d_box.min()))) + 2)
        if c0 >= c1:
            continue
        yr, xr = np.mgrid[y0:y1, c0:c1].astype(np.float32)
        xl = lay.left_x(xr, yr, iterations)
        xi = np.round(xl).astype(np.int64)
        inside = (xi >= 0) & (xi < Wc)
        hit = np.zeros_like(inside)
        rr = np.broadcast_to(np.arange(y0, y1)[:, None], xi.shape)
        hit[inside] = lay.mask[rr[inside], xi[inside]]
        d = xl - xr
        cur = best_r[y0:y1, c0:c1]
        take = hit & (d > cur)
        cur[take] = d[take]
        id_r[y0:y1, c0:c1][take] = k
        xl_r[y0:y1, c0:c1][take] = xl[take]
    left = np.zeros((H, W, 3), np.float32)
    right = np.zeros((H, W, 3), np.float32)
    for k, (lay, box) in enumerate(zip(layers, boxes)):
        if box is None:
            continue
        y0, y1, x0, x1 = box
        x1 = min(x1, W)
        if x0 < x1:
            ml = id_l[y0:y1, x0:x1] == k
            if ml.any():
                ys, xs = np.nonzero(ml)
                left[y0:y1, x0:x1][ml] = lay.texels(ys + y0, xs + x0)
        mr = id_r[y0:y1] == k
        if mr.any():
            cols = np.flatnonzero(mr.any(0))
            c0, c1 = int(cols[0]), int(cols[-1]) + 1
            m = mr[:, c0:c1]
            oy, ox = lay.origin
            yr = np.broadcast_to(np.arange(y0, y1, dtype=np.float32)[:, None] - oy,
                                 m.shape).copy()
            samp = cv2.remap(lay.texture, xl_r[y0:y1, c0:c1] - np.float32(ox), yr,
                             cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT_101)
            right[y0:y1, c0:c1][m] = samp[m]
    disp = best_l[:, :W]
    # visibility: the right pixel x - d shows the same layer at the same left point
    xs = np.broadcast_to(np.arange(W, dtype=np.float32)[None], (H, W))
    xt = np.round(xs - disp).astype(np.int64)
    ok = (xt >= 0) & (xt < W)
    xt = np.clip(xt, 0, W - 1)
    rows = np.arange(H)[:, None]
    noc = ok & (id_r[rows, xt] == id_l[:, :W]) & (np.abs(xl_r[rows, xt] - xs) < 1.0)
    return {"left": left, "right": right, "disp": disp.astype(np.float32), "noc": noc,
            "layer_left": id_l[:, :W], "layer_right": id_r}


def _shape_mask(rng: np.random.Generator, H: int, Wc: int, W: int, size: float) -> np.ndarray:
    """A random shape on the canvas; `size` its radius in px. One of ellipse, rotated box,
    polygon (4-9 vertices, star-like), thin bar (1-4 px wide) and ring."""
    mask = np.zeros((H, Wc), np.uint8)
    cx, cy = rng.uniform(-0.1, 1.1) * W, rng.uniform(-0.1, 1.1) * H
    rx, ry = size * rng.uniform(0.5, 1.5), size * rng.uniform(0.5, 1.5)
    kind = rng.choice(5, p=(0.25, 0.2, 0.25, 0.2, 0.1))
    ang = float(rng.uniform(0, 180))
    c = (int(cx), int(cy))
    if kind == 0:
        cv2.ellipse(mask, c, (max(int(rx), 1), max(int(ry), 1)), ang, 0, 360, 1, -1)
    elif kind == 1:
        box = cv2.boxPoints(((cx, cy), (2 * rx, 2 * ry), ang))
        cv2.fillPoly(mask, [box.astype(np.int32)], 1)
    elif kind == 2:
        n = int(rng.integers(4, 10))
        t = np.sort(rng.uniform(0, 2 * np.pi, n))
        rad = rng.uniform(0.4, 1.0, n)
        pts = np.stack([cx + rx * rad * np.cos(t), cy + ry * rad * np.sin(t)], 1)
        cv2.fillPoly(mask, [pts.astype(np.int32)], 1)
    elif kind == 3:  # a thin structure: a bar or pole
        length = size * rng.uniform(2, 5)
        th = int(rng.integers(1, 5))
        dx, dy = np.cos(np.radians(ang)) * length, np.sin(np.radians(ang)) * length
        cv2.line(mask, (int(cx - dx), int(cy - dy)), (int(cx + dx), int(cy + dy)), 1, th)
    else:
        th = int(max(2, rng.uniform(0.1, 0.4) * min(rx, ry)))
        cv2.ellipse(mask, c, (max(int(rx), 2), max(int(ry), 2)), ang, 0, 360, 1, th)
    return mask.astype(bool)


def _surface(rng: np.random.Generator, mask: np.ndarray, d0: float, lo: float, hi: float,
             curved: float) -> dict:
    """Slope and curvature for a layer centred on its mask, kept inside [lo, hi] on the mask
    and with |d d / dx| <= 0.5 there."""
    yy, xx = np.nonzero(mask)
    cx, cy = 0.5 * (xx.min() + xx.max()), 0.5 * (yy.min() + yy.max())
    r = max(0.5 * (xx.max() - xx.min()), 0.5 * (yy.max() - yy.min()), 2.0)
    span = hi - lo
    b = rng.uniform(-1, 1) * 0.3 * span / r
    c = rng.uniform(-1, 1) * 0.3 * span / r
    q = rng.uniform(-1, 1) * 0.25 * span if rng.uniform() < curved else 0.0
    lay = Layer(mask=mask, d0=d0, b=b, c=c, q=q, cx=cx, cy=cy, r=r)
    dev = lay.disparity(xx.astype(np.float64), yy.astype(np.float64)) - d0
    room = min(d0 - lo, hi - d0)
    dx_max = abs(b) + 2 * abs(q) * float(np.abs(xx - cx).max()) / (r * r)
    s = min(1.0, room / max(float(np.abs(dev).max()), 1e-6), 0.5 / max(dx_max, 1e-6))
    return dict(b=b * s, c=c * s, q=q * s, cx=cx, cy=cy, r=r, x0=float(xx.min()),
                x1=float(xx.max()))


@dataclasses.dataclass(frozen=True)
class SceneSettings:
    """What a natural scene holds.

    Attributes:
      family: "objects" (each layer its own photograph) or "single_image" (one photograph
        seen through the layers, disocclusions from another).
      num_objects: (min, max) foreground objects per scene.
      max_disp_range: the scene's largest disparity as (min, max) fractions of D; each
        scene draws its own, so small-range scenes (Middlebury 2001, ETH3D) appear too.
      curved: probability that a surface (background or object) is curved.
      low_contrast: probability that an object's texture is weak.
      noise: sensor noise sigma in grey levels, drawn per view from U(0, noise).
      exposure: "outdoor" only: the scene's exposure, a gain on both views from U(exposure)
        (below 1: a dark scene).
      gain_diff: "outdoor" only: each view's own gain differs by up to this fraction.
      specular: "outdoor" only: the probability that a scene holds specular highlights
        (`specular_highlights`: wet road, car bodies), drawn from a random stream of their
        own, so the scene is otherwise the one rendered without them.
      photos: a folder of photographs to cut textures from instead of the bundled ones
        (every image file under it; "" = the bundled ones).
    """

    family: str = "objects"
    num_objects: tuple = (8, 40)
    max_disp_range: tuple = (0.3, 0.95)
    curved: float = 0.4
    low_contrast: float = 0.15
    noise: float = 3.0
    exposure: tuple = (0.35, 1.0)
    gain_diff: float = 0.08
    specular: float = 0.0
    photos: str = ""

    def __post_init__(self):
        if self.photos:
            photo_files(self.photos)  # a clear error now, not in a reader thread
        if self.family not in FAMILIES:
            raise ValueError(f"natural scene family {self.family!r} is not one of {FAMILIES}")
        lo, hi = (float(v) for v in self.max_disp_range)
        if not 0 < lo <= hi <= 1:
            raise ValueError(f"max_disp_range {self.max_disp_range} must satisfy "
                             "0 < min <= max <= 1 (fractions of D)")
        a, b = (int(v) for v in self.num_objects)
        if not 0 <= a <= b:
            raise ValueError(f"num_objects {self.num_objects} must satisfy 0 <= min <= max")
        e0, e1 = (float(v) for v in self.exposure)
        if not 0 < e0 <= e1 or not 0.0 <= float(self.gain_diff) < 1.0:
            raise ValueError(f"exposure {self.exposure} must satisfy 0 < min <= max and "
                             f"gain_diff {self.gain_diff} lie in [0, 1)")
        for name in ("curved", "low_contrast", "specular"):
            if not 0.0 <= float(getattr(self, name)) <= 1.0:
                raise ValueError(f"{name} = {getattr(self, name)} is a probability in [0, 1]")


def _texture_window(lay: Layer, H: int, Wc: int) -> tuple:
    """The canvas window (y0, y1, x0, x1) a layer's texture covers: its mask's box and 2 px
    around it (what bilinear look-ups reach); sets the layer's `origin` to its corner."""
    y0, y1, x0, x1 = lay.box
    win = (max(y0 - 2, 0), min(y1 + 2, H), max(x0 - 2, 0), min(x1 + 2, Wc))
    lay.origin = win[0], win[2]
    return win


def scene_layers(rng: np.random.Generator, H: int, W: int, max_disp: float,
                 settings: SceneSettings) -> list:
    """The layers of one scene (textures included)."""
    if settings.family == "outdoor":
        return outdoor_layers(rng, H, W, max_disp, settings)
    margin = int(np.ceil(max_disp)) + 2
    Wc = W + margin
    top = float(rng.uniform(*settings.max_disp_range)) * max_disp
    bottom = float(rng.uniform(0.0, 0.4)) * top
    lo_bg, hi_bg = max(bottom, 0.5), max(bottom + 0.35 * (top - bottom), 1.0)
    full = np.ones((H, Wc), bool)
    d_bg = float(rng.uniform(lo_bg, hi_bg))
    bg = Layer(mask=full, d0=d_bg,
               **_surface(rng, full[:, :W], d_bg, lo_bg, hi_bg, settings.curved))
    layers = [bg]
    n = int(rng.integers(settings.num_objects[0], settings.num_objects[1] + 1))
    for _ in range(n):
        size = float(np.exp(rng.uniform(np.log(0.03), np.log(0.3)))) * min(H, W) * 1.5
        mask = _shape_mask(rng, H, Wc, W, size)
        if not mask[:, :W].any():
            continue
        lo = float(rng.uniform(lo_bg, top))
        d0 = float(rng.uniform(lo, top))
        layers.append(Layer(mask=mask, d0=d0, **_surface(rng, mask, d0, max(lo * 0.9, 0.5),
                                                          top, settings.curved)))
    windows = [_texture_window(lay, H, Wc) for lay in layers]
    if settings.family == "objects":
        for k, (lay, win) in enumerate(zip(layers, windows)):
            lay.texture = photo_texture(rng, H, Wc, window=win, photos=settings.photos,
                                        low_contrast=settings.low_contrast if k else 0.0)
    else:
        photo = photo_texture(rng, H, Wc, photos=settings.photos)
        # which layer the left view shows on the canvas: there a layer wears the photograph;
        # where it is hidden in the left view it wears another one (what disocclusions show)
        _, top_id = _nearest_layer(layers, H, Wc)
        fill = photo_texture(rng, H, Wc, photos=settings.photos)
        for k, (lay, (y0, y1, x0, x1)) in enumerate(zip(layers, windows)):
            lay.texture = np.where((top_id[y0:y1, x0:x1] == k)[..., None],
                                   photo[y0:y1, x0:x1], fill[y0:y1, x0:x1])
    return layers


def _road_texture(rng: np.random.Generator, H: int, Wc: int, yh: int, xv: float,
                  low_contrast: float, photos: str = "") -> np.ndarray:
    """The ground plane's texture on rows yh..H of the canvas, [H - yh, Wc, 3]: a photograph
    laid on the plane in perspective (row y of the frame is a distance along the road
    proportional to g = (H - yh) / (y - yh + 1), a column x a lateral offset (x - xv) g), with
    lane marks and shadows drawn in the road's own coordinates."""
    h = H - yh
    ys, xs = np.mgrid[yh:H, 0:Wc].astype(np.float32)
    g = np.minimum(h / (ys - yh + 1.0), 8.0)  # at most 8x compressed near the horizon
    lateral = (xs - xv) * g / h  # lateral offset in units of the bottom row's width / h
    along = g
    base = photo_texture(rng, 4 * h, 2 * Wc, low_contrast=low_contrast, photos=photos)
    k = float(rng.uniform(0.5, 1.5))  # the texture's scale on the road
    mx = (base.shape[1] / 2 + lateral * h * k).astype(np.float32)
    my = (base.shape[0] - 1 - (along - 1) * h * 0.5 * k).astype(np.float32)
    tex = cv2.remap(base, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT_101)
    grey = tex.mean(-1, keepdims=True)
    tex = grey + np.float32(rng.uniform(0.0, 0.4)) * (tex - grey)  # roads are nearly grey
    # lane marks: thin bright lines at fixed lateral offsets, dashed along the road
    lanes = rng.uniform(0.25, 0.6) * np.arange(-2, 3) + rng.uniform(-0.1, 0.1)
    width = float(rng.uniform(0.006, 0.015))
    dash = float(rng.uniform(0.8, 2.5))
    for j, x_lane in enumerate(lanes):
        if rng.uniform() < 0.3:
            continue
        on = np.abs(lateral - x_lane) < width * (1.0 + 0.3 * g)
        if j != 2:  # the side lines are dashed
            on &= np.mod(along, dash) < 0.5 * dash
        tex[on] = np.float32(rng.uniform(170, 240))
    # shadows: dark convex patches in the road's coordinates
    for _ in range(int(rng.integers(0, 4))):
        cxs, cys = rng.uniform(-0.5, 0.5), rng.uniform(1.0, 4.0)
        r = rng.uniform(0.1, 0.5)
        inside = ((lateral - cxs) / r) ** 2 + ((along - cys) / (r * rng.uniform(1, 4))) ** 2 < 1
        tex[inside] *= np.float32(rng.uniform(0.25, 0.6))
    return np.clip(tex, 0, 255).astype(np.float32)


def outdoor_layers(rng: np.random.Generator, H: int, W: int, max_disp: float,
                   settings: SceneSettings) -> list:
    """The layers of one "outdoor" scene: far background, ground plane, side façades and the
    things that stand on the road (textures included; exact like every family).

    The road's disparity is d_far + c (y - yh) below the horizon row yh, reaching the scene's
    largest disparity on the bottom row. A thing at disparity d stands at the row where the
    road has d, and w metres of it cover w d / B px (`OUTDOOR_BASELINE_M`).
    """
    margin = int(np.ceil(max_disp)) + 2
    Wc = W + margin
    B = OUTDOOR_BASELINE_M
    top = float(rng.uniform(*settings.max_disp_range)) * max_disp
    yh = int(H * rng.uniform(0.3, 0.55))
    xv = float(rng.uniform(0.3, 0.7)) * W
    d_far = float(rng.uniform(0.5, max(0.6, 0.04 * top)))
    c = (top - d_far) / max(H - 1 - yh, 1)
    full = np.ones((H, Wc), bool)
    road_mask = np.zeros((H, Wc), bool)
    road_mask[yh + 1:] = True
    layers = [Layer(mask=full, d0=d_far), Layer(mask=road_mask, d0=d_far, c=c, cy=float(yh))]

    def row_of(d):  # the road's row at disparity d
        return yh + (d - d_far) / c

    def far_to_near(n):  # disparities of things: many far, few near
        return np.sort(np.exp(rng.uniform(np.log(d_far + 1.0), np.log(top), n)))

    # side façades: vertical planes at a lateral offset X: d = B (x - xv) / X
    for side in (-1, 1):
        if rng.uniform() < 0.5:
            continue
        X = side * float(rng.uniform(4.0, 15.0))
        b = B / X  # |b| <= 0.14 px / px: a contraction
        height_m = float(rng.uniform(4.0, 25.0))
        x_near = xv + X * top / B  # where the façade reaches the scene's largest disparity
        x_far = xv + X * (d_far + 1.0) / B
        xa, xb = sorted((float(np.clip(x_near, 0, Wc - 1)), float(np.clip(x_far, 0, Wc - 1))))
        if xb - xa < 4:
            continue
        pts = []
        for x in (xa, xb, xb, xa):
            d = B * (x - xv) / X
            pts.append((x, row_of(d) if len(pts) in (2, 3) else row_of(d) - height_m * d / B))
        mask = np.zeros((H, Wc), np.uint8)
        cv2.fillPoly(mask, [np.round(np.array(pts)).astype(np.int32)], 1)
        mask = mask.astype(bool)
        if mask[:, :W].any():
            layers.append(Layer(mask=mask, d0=B * (xa - xv) / X, b=b, cx=xa, x0=xa, x1=xb))

    n = int(rng.integers(settings.num_objects[0], settings.num_objects[1] + 1))
    for d in far_to_near(n):
        d = float(d)
        px = d / B  # px per metre at this disparity
        y_b = row_of(d)
        kind = rng.choice(4, p=(0.45, 0.25, 0.15, 0.15))  # vehicle, pole / sign, trunk, box
        lateral = float(rng.uniform(-9.0, 9.0))
        x_c = xv + lateral * px
        mask = np.zeros((H, Wc), np.uint8)

        def box(xc, w, yb, h):  # a w x h px rectangle standing on row yb, centred on xc
            cv2.rectangle(mask, (int(xc - w / 2), int(yb - h)), (int(xc + w / 2), int(yb)), 1, -1)

        if kind == 0:  # a vehicle: body and cabin
            w, h = rng.uniform(1.6, 2.1) * px, rng.uniform(0.7, 1.1) * px
            box(x_c, w, y_b, h)
            box(x_c, w * rng.uniform(0.5, 0.8), y_b - h, rng.uniform(0.4, 0.7) * px)
        elif kind == 1:  # a pole, half of them with a sign
            w = max(rng.uniform(0.08, 0.3) * px, 1.0)
            h = rng.uniform(3.0, 7.0) * px
            box(x_c, w, y_b, h)
            if rng.uniform() < 0.5:
                r = rng.uniform(0.3, 0.5) * px
                if rng.uniform() < 0.5:
                    cv2.circle(mask, (int(x_c), int(y_b - h)), max(int(r), 1), 1, -1)
                else:
                    cv2.rectangle(mask, (int(x_c - r), int(y_b - h - r)), (int(x_c + r),
                                  int(y_b - h + r)), 1, -1)
        elif kind == 2:  # a trunk and its crown
            w = max(rng.uniform(0.2, 0.6) * px, 1.0)
            h = rng.uniform(2.0, 5.0) * px
            box(x_c, w, y_b, h)
            r = rng.uniform(1.0, 2.5) * px
            cv2.ellipse(mask, (int(x_c), int(y_b - h)), (max(int(r), 1), max(int(0.7 * r), 1)),
                        0, 0, 360, 1, -1)
        else:  # a box: a wall, a bin, a kerb stone
            w, h = rng.uniform(0.5, 4.0) * px, rng.uniform(0.3, 2.0) * px
            box(x_c, w, y_b, h)
        mask = mask.astype(bool)
        if mask[:, :W].any():
            layers.append(Layer(mask=mask, d0=d))
    # textures: a photograph per layer on its box (+2 px), the road in perspective
    for k, lay in enumerate(layers):
        win = _texture_window(lay, H, Wc)
        if k == 1:
            lay.origin = (yh, 0)
            lay.texture = _road_texture(rng, H, Wc, yh, xv, settings.low_contrast,
                                        settings.photos)
        else:
            lay.texture = photo_texture(rng, H, Wc, window=win, photos=settings.photos,
                                        low_contrast=settings.low_contrast if k else 0.0)
    if rng.uniform() < 0.7:  # a sky: bright, smooth, above a ragged skyline
        sky = layers[0].texture
        skyline = yh - np.abs(np.cumsum(rng.normal(0, 1.5, Wc))) - rng.uniform(0, 0.3) * yh
        rows = np.arange(sky.shape[0])[:, None] + layers[0].origin[0]
        cols = slice(layers[0].origin[1], layers[0].origin[1] + sky.shape[1])
        above = rows < skyline[None, cols]
        shade = np.float32(rng.uniform(150, 250)) * rng.uniform(0.85, 1.05, 3).astype(np.float32)
        grad = (1.0 - 0.25 * rows / max(yh, 1)).astype(np.float32)[..., None]
        sky[:] = np.where(above[..., None], shade * grad, sky)
    return layers


def specular_highlights(rng: np.random.Generator, disp: np.ndarray, layer_left: np.ndarray,
                        layer_right: np.ndarray, count: tuple = (1, 6)):
    """Highlights that move between the views by their own disparity, not the surface's.

    A mirror-like surface (a wet road, a car body) shows a light's reflection at the light's
    virtual image, behind the surface: the highlight's disparity d_v is a fraction U(0, 0.8)
    of the surface's d at its left position, so a matcher that follows it reads the surface
    too far. Each highlight sits on a pixel of a layer other than the far background (layer
    0), is an elliptical Gaussian (sigma_x U(1, 4) px, sigma_y 1-3 times it: streaks on a
    road), of U(40, 160) grey levels, centred at (x, y) in the left view and (x - d_v, y) in
    the right, and drawn only on that layer's pixels in each view.

    Returns (left [H, W], right [H, W] float32 grey levels to add, [(x, y, d, d_v), ...]).
    """
    H, W = disp.shape
    add = [np.zeros((H, W), np.float32), np.zeros((H, W), np.float32)]
    ys, xs = np.nonzero(layer_left >= 1)
    spots = []
    if not len(ys):
        return add[0], add[1], spots
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
    for _ in range(int(rng.integers(count[0], count[1] + 1))):
        i = int(rng.integers(len(ys)))
        y, x = int(ys[i]), int(xs[i])
        k, d = int(layer_left[y, x]), float(disp[y, x])
        d_v = d * float(rng.uniform(0.0, 0.8))
        sx = float(rng.uniform(1.0, 4.0))
        sy = sx * float(rng.uniform(1.0, 3.0))
        amp = np.float32(rng.uniform(40.0, 160.0))
        for view, (cx, ids) in enumerate(((x, layer_left), (x - d_v, layer_right))):
            g = np.exp(-0.5 * (((xx - cx) / sx) ** 2 + ((yy - y) / sy) ** 2)).astype(np.float32)
            add[view] += amp * g * (ids == k)
        spots.append((x, y, d, d_v))
    return add[0], add[1], spots


def render_natural(seed: int, height: int, width: int, max_disp: float,
                   settings: SceneSettings = SceneSettings()) -> dict:
    """One natural scene: dict(left, right uint8 [H, W, 3], disp float32 [H, W], valid (all
    True), noc bool [H, W])."""
    rng = np.random.default_rng([seed, 31])
    layers = scene_layers(rng, height, width, float(max_disp), settings)
    out = render_layers(layers, height, width)
    gains = (1.0, 1.0)
    if settings.family == "outdoor" and settings.specular > 0:
        srng = np.random.default_rng([seed, 37])  # their own stream: the scene is unchanged
        if srng.uniform() < settings.specular:
            hl, hr, _ = specular_highlights(srng, out["disp"], out["layer_left"],
                                            out["layer_right"])
            tint = srng.uniform(0.9, 1.0, 3).astype(np.float32)  # a light's colour, near white
            out["left"] = out["left"] + hl[..., None] * tint
            out["right"] = out["right"] + hr[..., None] * tint
    if settings.family == "outdoor":  # a driving camera: exposure, two cameras' gains
        g = float(rng.uniform(*settings.exposure))
        gains = tuple(g * (1.0 + float(rng.uniform(-1, 1)) * settings.gain_diff) for _ in "lr")
    views = []
    for key, gain in zip(("left", "right"), gains):
        sigma = float(rng.uniform(0, settings.noise)) if settings.noise > 0 else 0.0
        v = out[key] * np.float32(gain) if gain != 1.0 else out[key]
        v = v + (rng.normal(0, sigma, v.shape).astype(np.float32) if sigma else 0)
        views.append(np.clip(np.round(v), 0, 255).astype(np.uint8))
    return {"left": views[0], "right": views[1], "disp": out["disp"],
            "valid": np.ones((height, width), bool), "noc": out["noc"]}


@dataclasses.dataclass(frozen=True)
class NaturalStereo:
    """A deterministic, indexable dataset of natural scenes (a grain/any-sequence source).

    Attributes:
      size: number of pairs; height, width: the frame; max_disp: the model's D.
      seed: pair i uses the seed [seed, i].
      settings: the scene family and its ranges (`SceneSettings`).
      mix: fraction of pairs from the other family (0: all `settings.family`); the other
        family of "objects" is "single_image" and of the other two "objects".
      outdoor: fraction of pairs from the "outdoor" family, drawn first (then `mix`).
    """

    size: int = 1000
    height: int = 160
    width: int = 320
    max_disp: float = 64.0
    seed: int = 0
    settings: SceneSettings = SceneSettings()
    mix: float = 0.0
    outdoor: float = 0.0

    def __len__(self) -> int:
        return self.size

    def __getitem__(self, i: int) -> dict:
        if not 0 <= int(i) < self.size:
            raise IndexError(f"natural pair {i} outside [0, {self.size})")
        settings = self.settings
        if self.outdoor and np.random.default_rng([self.seed, int(i), 7]).uniform() < self.outdoor:
            settings = dataclasses.replace(settings, family="outdoor")
        elif self.mix and np.random.default_rng([self.seed, int(i), 5]).uniform() < self.mix:
            other = "single_image" if settings.family == "objects" else "objects"
            settings = dataclasses.replace(settings, family=other)
        s = render_natural(self.seed * 1_000_003 + int(i), self.height, self.width,
                           self.max_disp, settings)
        s["id"] = f"natural_{settings.family}_{self.seed}_{int(i):06d}"
        return s
