"""Procedural stereo pairs in the spirit of FlyingThings3D, with exact left disparity.

A scene is a slanted textured background plane plus a few textured foreground shapes
(ellipses, rectangles, triangles) at larger, constant disparities. Both views are painted
far-to-near from the same layers, each layer shifted by its own disparity in the right view
(right(x - d) = left(x)), so occlusions are consistent and the left disparity map (the
nearest layer at each pixel) is exact. Textures are smoothed random noise at several scales
with random colour, so every region is matchable but not trivially so.

Everything is a pure function of (seed, index): `SyntheticStereo(...)[i]` is the same
array on every machine and every call.
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np


def _texture(rng: np.random.Generator, h: int, w: int, contrast: float = 1.0) -> np.ndarray:
    """Multi-scale coloured noise texture, float32 [h, w, 3] in [0, 255].

    contrast < 1 shrinks the texture about its mean (weak texture: walls, floors, sky)."""
    out = np.zeros((h, w, 3), np.float32)
    for scale, weight in ((1, 0.35), (4, 0.35), (16, 0.3)):
        sh, sw = max(2, h // scale), max(2, w // scale)
        noise = rng.uniform(0, 1, (sh, sw, 3)).astype(np.float32)
        out += weight * cv2.resize(noise, (w, h), interpolation=cv2.INTER_CUBIC)
    tint = rng.uniform(0.4, 1.0, 3).astype(np.float32)
    base = rng.uniform(0, 0.4, 3).astype(np.float32)
    out = np.clip(base + tint * (out - out.min()) / max(out.max() - out.min(), 1e-6), 0, 1)
    if contrast != 1.0:
        mean = out.mean(axis=(0, 1), keepdims=True)
        out = mean + np.float32(contrast) * (out - mean)
    return out * 255.0


def _shape_mask(rng: np.random.Generator, h: int, w: int) -> tuple[np.ndarray, tuple]:
    """A random filled shape as a uint8 mask [h, w] in left-view coordinates."""
    mask = np.zeros((h, w), np.uint8)
    cx, cy = rng.uniform(0.1, 0.9) * w, rng.uniform(0.1, 0.9) * h
    rx, ry = rng.uniform(0.06, 0.25) * w, rng.uniform(0.06, 0.3) * h
    kind = rng.integers(0, 3)
    if kind == 0:
        cv2.ellipse(mask, (int(cx), int(cy)), (int(rx), int(ry)), float(rng.uniform(0, 180)),
                    0, 360, 1, -1)
    elif kind == 1:
        box = cv2.boxPoints(((cx, cy), (2 * rx, 2 * ry), float(rng.uniform(0, 90))))
        cv2.fillPoly(mask, [box.astype(np.int32)], 1)
    else:
        pts = np.stack([cx + rng.uniform(-rx, rx, 3) * 1.5, cy + rng.uniform(-ry, ry, 3) * 1.5], 1)
        cv2.fillPoly(mask, [pts.astype(np.int32)], 1)
    return mask.astype(bool), (cx, cy)


def _slanted_object(vrng, mask_l, otex, d0, xs, ys, max_disp, slant):
    """An object on the plane d = d0 + b (x - cx) + c (y - cy) through its box centre.

    Returns (left disparity [H, W], right-view mask, right-view texture). Right pixel x_r
    shows the texel at the left x_l with x_l - d(x_l, y) = x_r, which for the plane is
    x_l = (x_r + d0 - b cx + c (y - cy)) / (1 - b).
    """
    H, W = mask_l.shape
    yy, xx = np.nonzero(mask_l)
    if len(xx) == 0:
        return np.full((H, W), d0, np.float32), mask_l, otex[:, :W]
    cx, cy = 0.5 * (xx.min() + xx.max()), 0.5 * (yy.min() + yy.max())
    rx, ry = max(0.5 * (xx.max() - xx.min()), 2.0), max(0.5 * (yy.max() - yy.min()), 2.0)
    b = vrng.uniform(-1, 1) * slant * max_disp / 2 / rx
    c = vrng.uniform(-1, 1) * slant * max_disp / 2 / ry
    # keep the plane inside [0.02 D, 0.97 D] on the shape and |b| < 0.5 (a visible surface)
    dev = b * (xx - cx) + c * (yy - cy)
    room = min(d0 - 0.02 * max_disp, 0.97 * max_disp - d0)
    s = min(1.0, room / max(float(np.abs(dev).max()), 1e-6), 0.5 / max(abs(b), 1e-6))
    b, c = b * s, c * s
    d_l = (d0 + b * (xs - cx) + c * (ys - cy)).astype(np.float32)
    xl = ((xs + d0 - b * cx + c * (ys - cy)) / (1.0 - b)).astype(np.float32)
    xi, yi = np.round(xl).astype(np.int64), ys.astype(np.int64)
    inside = (xi >= 0) & (xi < W)
    mask_r = np.zeros((H, W), bool)
    mask_r[inside] = mask_l[yi[inside], xi[inside]]
    obj_r = cv2.remap(otex, xl, ys, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    return d_l, mask_r, obj_r


@dataclasses.dataclass(frozen=True)
class Variety:
    """What a scene may hold beyond the base family (all off: the base family, bit for bit).

    Drawn from a random stream of their own, so a scene's layout (plane, shapes, object
    disparities, textures) is the base scene's whatever is switched on.

    Attributes:
      low_contrast: probability that a texture (background or object) has its contrast
        scaled by k, log-uniform in [0.03, 0.3]: weak texture, as on walls and floors.
      object_slant: each object gets a disparity plane d0 + b (x - cx) + c (y - cy) whose
        value at the edge of the shape's box moves by up to +-object_slant x D / 2 per axis
        (scaled down where the plane would leave [0.02 D, 0.97 D] on the shape).
      ground: probability that the background is a floor meeting a wall: disparity growing
        downwards with a slope of 0.5-1.5 x (its range) / H, held at its far value above a
        random row.
    """

    low_contrast: float = 0.0
    object_slant: float = 0.0
    ground: float = 0.0

    def __post_init__(self):
        for name in ("low_contrast", "ground"):
            v = float(getattr(self, name))
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"Variety.{name} = {v} is a probability: it must be in [0, 1]")
        if not 0.0 <= float(self.object_slant) <= 1.0:
            raise ValueError(f"Variety.object_slant = {self.object_slant} must be in [0, 1]")

    @property
    def off(self) -> bool:
        return not (self.low_contrast or self.object_slant or self.ground)


def render_scene(seed: int, height: int, width: int, max_disp: float, num_objects: int = 4,
                 object_range: tuple = (0.45, 0.95), variety: Variety = Variety()):
    """Renders one scene; foreground disparities are drawn from `object_range` x max_disp.

    Returns:
      dict(left uint8 [H, W, 3], right uint8 [H, W, 3], disp float32 [H, W] (left view,
      pixels), valid bool [H, W] (all True: the map is dense)).
    """
    rng = np.random.default_rng(seed)
    # the variety's own stream: its draws never shift the base scene's
    vrng = np.random.default_rng([seed, 29])
    contrast = [1.0] * (num_objects + 1)
    if variety.low_contrast:
        weak = vrng.uniform(size=num_objects + 1) < variety.low_contrast
        ks = np.exp(vrng.uniform(np.log(0.03), np.log(0.3), num_objects + 1))
        contrast = [float(k) if w else 1.0 for k, w in zip(ks, weak)]
    H, W = height, width
    margin = int(np.ceil(max_disp)) + 2
    ys, xs = np.mgrid[0:H, 0:W].astype(np.float32)

    # Background: slanted plane d = a + b x + c y, kept in [0.05 D, 0.45 D].
    lo, hi = 0.05 * max_disp, 0.45 * max_disp
    a = rng.uniform(lo, hi)
    b = rng.uniform(-0.5, 0.5) * (hi - lo) / W
    c = rng.uniform(-0.5, 0.5) * (hi - lo) / H
    if variety.ground and vrng.uniform() < variety.ground:
        # a floor: lo at a random row (the wall above it), growing downwards
        c = vrng.uniform(0.5, 1.5) * (hi - lo) / H
        a = lo + c * (H / 2 - vrng.uniform(0.1, 0.6) * H)
    bg_disp = np.clip(a + b * (xs - W / 2) + c * (ys - H / 2), lo, hi).astype(np.float32)
    tex = _texture(rng, H, W + margin, contrast[0])
    left = cv2.remap(tex, xs, ys, cv2.INTER_LINEAR)
    disp = bg_disp.copy()
    # Right view of the plane: right(x_r) = tex(x_l) where x_l - d(x_l) = x_r. The fixed
    # point x_l = x_r + d(x_l) converges fast because |dd/dx| = |b| << 1.
    xl = xs + bg_disp
    for _ in range(6):
        d_at = np.clip(a + b * (xl - W / 2) + c * (ys - H / 2), lo, hi)
        xl = xs + d_at
    right = cv2.remap(tex, xl.astype(np.float32), ys, cv2.INTER_LINEAR,
                      borderMode=cv2.BORDER_REFLECT)

    # Foreground objects, far to near (increasing disparity), painted into both views.
    ds = np.sort(rng.uniform(object_range[0] * max_disp, object_range[1] * max_disp, num_objects))
    for k, d in enumerate(ds):
        mask_l, _ = _shape_mask(rng, H, W)
        otex = _texture(rng, H, W + margin, contrast[k + 1])
        obj_l = otex[:, :W]
        if variety.object_slant:
            d_l, mask_r, obj_r = _slanted_object(vrng, mask_l, otex, float(d), xs, ys,
                                                 max_disp, variety.object_slant)
            left[mask_l] = obj_l[mask_l]
            right[mask_r] = obj_r[mask_r]
            disp[mask_l] = d_l[mask_l]
            continue
        # the object's texture is attached to the object: left pixel x shows otex(x),
        # right pixel x_r = x - d shows the same texel
        M = np.float32([[1, 0, -d], [0, 1, 0]])
        mask_r = cv2.warpAffine(mask_l.astype(np.uint8), M, (W, H), flags=cv2.INTER_NEAREST) > 0
        obj_r = cv2.remap(otex, xs + np.float32(d), ys, cv2.INTER_LINEAR,
                          borderMode=cv2.BORDER_REFLECT)
        left[mask_l] = obj_l[mask_l]
        right[mask_r] = obj_r[mask_r]
        disp[mask_l] = d
    # mild, view-independent sensor noise
    left = left + rng.normal(0, 2.0, left.shape).astype(np.float32)
    right = right + rng.normal(0, 2.0, right.shape).astype(np.float32)
    return {
        "left": np.clip(np.round(left), 0, 255).astype(np.uint8),
        "right": np.clip(np.round(right), 0, 255).astype(np.uint8),
        "disp": disp.astype(np.float32),
        "valid": np.ones((H, W), bool),
    }


@dataclasses.dataclass(frozen=True)
class SyntheticStereo:
    """A deterministic, indexable dataset of procedural pairs (a grain/any-sequence source).

    Attributes:
      size: number of pairs.
      height, width: image size.
      max_disp: the model's D; disparities stay below object_range[1] x D.
      seed: dataset seed; pair i uses seed * 1_000_003 + i.
      object_range: foreground disparities as fractions of D (background: 0.05-0.45 D).
      scale_range: pair i is rendered at (height, width) x s with s drawn per pair from this
        range (the loader crops it to the training size), so the network sees the same
        scene family at several zooms: objects, slants and occlusion widths at other sizes
        relative to the crop.
      variety: weak textures, slanted objects and floors beyond the base family
        (`Variety`; off by default, and off in every held-out set).
    """

    size: int = 1000
    height: int = 128
    width: int = 256
    max_disp: float = 64.0
    seed: int = 0
    num_objects: int = 4
    object_range: tuple = (0.45, 0.95)
    scale_range: tuple = (1.0, 1.0)
    variety: Variety = Variety()

    def __len__(self) -> int:
        return self.size

    def __getitem__(self, i: int) -> dict:
        if not 0 <= int(i) < self.size:
            raise IndexError(f"synthetic pair {i} outside [0, {self.size})")
        seed = self.seed * 1_000_003 + int(i)
        h, w = self.height, self.width
        lo, hi = (float(v) for v in self.scale_range)
        if hi > lo:
            sc = float(np.random.default_rng([seed, 17]).uniform(lo, hi))
            h, w = int(round(h * sc)), int(round(w * sc))
        s = render_scene(seed, h, w, self.max_disp, self.num_objects,
                         tuple(float(v) for v in self.object_range), self.variety)
        s["id"] = f"synthetic_{self.seed}_{int(i):06d}"
        return s
