"""A second procedural stereo generator, built differently from `synthetic.py`, for held-out
evaluation only (no config trains on it).

Where `synthetic.py` paints fronto-parallel shapes with multi-scale noise textures over one
slanted plane, this one builds a scene of slanted planar polygons (random star-shaped
polygons with 5-12 vertices, each with its own disparity plane d = a + b x + c y) over a
background of two slanted planes, the nearer one cut by a random line, and textures them with
other families: oriented sinusoidal stripes, checkerboards, smooth low-texture gradients and
sparse random dots. The disparity range of a scene is drawn per scene (its maximum between
0.3 D and 0.85 D), so scenes differ in range as well as in content.

Rendering is exact: a layer's right-view pixel x_r shows the layer's texel at the left
coordinate x_l with x_l - d(x_l, y) = x_r, which for a plane is x_l = (x_r + a + c y) / (1 - b).
Layers are painted far to near in both views (occlusions consistent, left disparity map =
nearest layer). A pure function of (seed, index), like `SyntheticStereo`.
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np


def _texture(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """One texture of a random family, float32 [h, w, 3] in [0, 255]."""
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    kind = rng.integers(0, 4)
    c0 = rng.uniform(0, 255, 3).astype(np.float32)
    c1 = rng.uniform(0, 255, 3).astype(np.float32)
    if kind == 0:  # oriented stripes, period 4-24 px, with a little noise
        th = rng.uniform(0, np.pi)
        period = rng.uniform(4, 24)
        t = 0.5 + 0.5 * np.sin(2 * np.pi * (xs * np.cos(th) + ys * np.sin(th)) / period)
        t = t + rng.normal(0, 0.08, (h, w)).astype(np.float32)
    elif kind == 1:  # checkerboard, cells 3-16 px
        cell = rng.uniform(3, 16)
        t = ((np.floor(xs / cell) + np.floor(ys / cell)) % 2).astype(np.float32)
        t = cv2.GaussianBlur(t, (0, 0), 0.7)
    elif kind == 2:  # weak texture: a smooth gradient plus faint fine noise
        g = rng.uniform(-1, 1, 2)
        t = 0.5 + 0.3 * (g[0] * (xs / w - 0.5) + g[1] * (ys / h - 0.5))
        t = t + rng.normal(0, 0.05, (h, w)).astype(np.float32)
    else:  # sparse dots on a flat colour
        t = (rng.uniform(0, 1, (h, w)) < rng.uniform(0.05, 0.3)).astype(np.float32)
        t = cv2.GaussianBlur(t, (0, 0), rng.uniform(0.5, 1.5))
        t = t / max(float(t.max()), 1e-6)
    t = np.clip(t, 0, 1)[..., None]
    return (1 - t) * c0 + t * c1


def _polygon_mask(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """A random star-shaped polygon (5-12 vertices) as a bool mask [h, w]."""
    n = int(rng.integers(5, 13))
    cx, cy = rng.uniform(0.05, 0.95) * w, rng.uniform(0.05, 0.95) * h
    r0 = rng.uniform(0.05, 0.22) * min(h, w) * 1.6
    ang = np.sort(rng.uniform(0, 2 * np.pi, n))
    rad = r0 * rng.uniform(0.4, 1.0, n)
    pts = np.stack([cx + rad * np.cos(ang), cy + rad * np.sin(ang)], 1).astype(np.int32)
    mask = np.zeros((h, w), np.uint8)
    cv2.fillPoly(mask, [pts], 1)
    return mask.astype(bool)


def _plane(rng, lo, hi, w, h):
    """Disparity plane (a, b, c) about the image centre with values in [lo, hi] at the centre."""
    a = rng.uniform(lo, hi)
    span = 0.4 * (hi - lo)
    return a, rng.uniform(-1, 1) * span / w, rng.uniform(-1, 1) * span / h


def render_planes_scene(seed: int, height: int, width: int, max_disp: float):
    """Renders one scene: dict(left, right uint8 [H, W, 3], disp float32 [H, W], valid)."""
    rng = np.random.default_rng(seed)
    H, W = height, width
    ys, xs = np.mgrid[0:H, 0:W].astype(np.float32)
    xc, yc = xs - W / 2, ys - H / 2
    top = rng.uniform(0.3, 0.85) * max_disp
    low = rng.uniform(0.02, 0.3) * top
    pad = int(np.ceil(max_disp)) + 8
    left = np.zeros((H, W, 3), np.float32)
    right = np.zeros((H, W, 3), np.float32)
    disp = np.zeros((H, W), np.float32)

    def paint(mask_fn, plane):
        a, b, c = plane
        tex = _texture(rng, H, W + 2 * pad)
        d_l = np.clip(a + b * xc + c * yc, 0.0, max_disp - 1).astype(np.float32)
        # left view: texel at x_l (texture shifted by pad so right-view look-ups stay inside)
        m_l = mask_fn(xs, ys)
        left[m_l] = tex[:, pad:pad + W][m_l]
        disp[m_l] = d_l[m_l]
        # right view: solve x_l - (a + b (x_l - W/2) + c yc) = x_r for x_l
        xl = (xs - b * (W / 2) + a + c * yc) / (1.0 - b)
        m_r = mask_fn(xl, ys)
        d_r = a + b * (xl - W / 2) + c * yc
        m_r &= (d_r >= 0) & (d_r < max_disp - 1)
        tex_r = cv2.remap(tex, (xl + pad).astype(np.float32), ys, cv2.INTER_LINEAR,
                          borderMode=cv2.BORDER_REFLECT)
        right[m_r] = tex_r[m_r]

    # Background: two slanted half-planes split by a random line (the farther one first).
    p1, p2 = _plane(rng, low, 0.5 * (low + top), W, H), _plane(rng, low, 0.5 * (low + top), W, H)
    th, off = rng.uniform(0, np.pi), rng.uniform(-0.3, 0.3) * W
    nx, ny = np.cos(th), np.sin(th)
    far, near = sorted((p1, p2), key=lambda p: p[0])
    # the farther plane extends behind the nearer one (it fills what the near half disoccludes)
    paint(lambda x, y: np.ones(np.shape(x), bool), far)
    paint(lambda x, y: (x - W / 2) * nx + (y - H / 2) * ny >= off, near)
    # Foreground polygons, far to near.
    n_obj = int(rng.integers(2, 9))
    planes = sorted((_plane(rng, 0.5 * (low + top), top, W, H) for _ in range(n_obj)),
                    key=lambda p: p[0])
    for plane in planes:
        mask = _polygon_mask(rng, H, W)

        def inside(x, y, mask=mask):
            xi = np.round(x).astype(np.int64)
            yi = np.round(y).astype(np.int64)
            ok = (xi >= 0) & (xi < W) & (yi >= 0) & (yi < H)
            out = np.zeros(x.shape, bool)
            out[ok] = mask[yi[ok], xi[ok]]
            return out

        paint(inside, plane)
    gain = rng.uniform(0.85, 1.15)  # a mild photometric difference between the views
    left = left + rng.normal(0, 1.5, left.shape).astype(np.float32)
    right = right * np.float32(gain) + rng.normal(0, 1.5, right.shape).astype(np.float32)
    return {"left": np.clip(np.round(left), 0, 255).astype(np.uint8),
            "right": np.clip(np.round(right), 0, 255).astype(np.uint8),
            "disp": disp, "valid": (disp > 0)}


@dataclasses.dataclass(frozen=True)
class PlanesStereo:
    """Deterministic held-out pairs from `render_planes_scene` (pair i: seed * 1_000_003 + i)."""

    size: int = 8
    height: int = 240
    width: int = 480
    max_disp: float = 64.0
    seed: int = 7

    def __len__(self) -> int:
        return self.size

    def __getitem__(self, i: int) -> dict:
        if not 0 <= int(i) < self.size:
            raise IndexError(f"planes pair {i} outside [0, {self.size})")
        s = render_planes_scene(self.seed * 1_000_003 + int(i), self.height, self.width,
                                self.max_disp)
        s["id"] = f"planes_{self.seed}_{int(i):06d}"
        return s
