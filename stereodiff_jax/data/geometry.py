"""Padding to the network's size multiple and exact un-padding, plus stereo-pair checks.

Layout conventions used across the project: images NHWC (or HWC), disparities [B, H, W]
(or [H, W]), positive, left-referenced, in full-resolution pixels.

Padding follows the GwcNet KITTI loader: rows are added at the top and columns on the right,
so the bottom-left corner (where the scene's geometry starts for a left-referenced map)
stays in place. The pad amounts travel with the result, so `unpad` is exact, including zero
pads (a right pad of 0 must not slice with `:-0`).
"""

from __future__ import annotations

import dataclasses
from typing import Optional, Sequence

import numpy as np


@dataclasses.dataclass(frozen=True)
class Padding:
    """Rows added at the top and bottom, columns added on the left and right."""

    top: int
    bottom: int
    left: int
    right: int

    @property
    def is_zero(self) -> bool:
        return not (self.top or self.bottom or self.left or self.right)


def _spatial_axes(ndim: int, axes: Optional[Sequence[int]]) -> tuple[int, int]:
    if axes is not None:
        if len(axes) != 2:
            raise ValueError(f"axes must name the (height, width) axes, got {axes}")
        return tuple(a % ndim for a in axes)  # type: ignore[return-value]
    if ndim == 2:  # [H, W]
        return (0, 1)
    if ndim == 3:  # [H, W, C]
        return (0, 1)
    if ndim == 4:  # [B, H, W, C]
        return (1, 2)
    raise ValueError(f"cannot infer the spatial axes of a rank-{ndim} array; pass axes=")


def padding_for(height: int, width: int, multiple: int, *, mode: str = "top_right",
                size: Optional[Sequence[int]] = None) -> Padding:
    """The pad that brings (height, width) up to the next multiple of `multiple`, or up to
    `size` = (H, W): multiples of `multiple`, each at least that next multiple."""
    if not isinstance(multiple, (int, np.integer)) or multiple < 1:
        raise ValueError(f"multiple must be a positive int, got {multiple!r}")
    if height < 1 or width < 1:
        raise ValueError(f"image size {height} x {width} must be positive")
    ph = (-height) % multiple
    pw = (-width) % multiple
    if size is not None:
        H, W = (int(v) for v in size)
        if H % multiple or W % multiple or H < height + ph or W < width + pw:
            raise ValueError(f"pad size {H} x {W} must be multiples of {multiple} no smaller "
                             f"than {height + ph} x {width + pw} (the {height} x {width} "
                             f"image's own padded size)")
        ph, pw = H - height, W - width
    if mode == "top_right":
        return Padding(top=ph, bottom=0, left=0, right=pw)
    if mode == "bottom_right":
        return Padding(top=0, bottom=ph, left=0, right=pw)
    if mode == "center":
        return Padding(top=ph // 2, bottom=ph - ph // 2, left=pw // 2, right=pw - pw // 2)
    raise ValueError(f"mode must be 'top_right', 'bottom_right' or 'center', got {mode!r}")


def pad_to_multiple(
    x,
    multiple: int,
    *,
    axes: Optional[Sequence[int]] = None,
    mode: str = "top_right",
    value: float = 0.0,
    fill: str = "constant",
    size: Optional[Sequence[int]] = None,
):
    """Pads the spatial axes of `x` with `value` up to multiples of `multiple`.

    Args:
      x: [H, W], [H, W, C] or [B, H, W, C] (NumPy or JAX); other layouts need `axes`.
      multiple: the size multiple (64 for StereoDiffuer).
      axes: the (height, width) axes, inferred from the rank when None.
      mode: where the pad goes: "top_right" (default), "bottom_right" or "center".
      value: the constant pad value.
      fill: "constant" (with `value`) or "reflect" (mirror without repeating the border
        row; falls back to "symmetric" where the pad is wider than the image). A top pad by
        vertical reflection is itself a valid rectified stereo pair.
      size: pad up to this (height, width) instead of the next multiples (`padding_for`).

    Returns:
      (padded, Padding) where `unpad(padded, padding)` gives back `x` exactly.
    """
    xp = _xp(x)
    x = xp.asarray(x)
    ha, wa = _spatial_axes(x.ndim, axes)
    pad = padding_for(int(x.shape[ha]), int(x.shape[wa]), multiple, mode=mode, size=size)
    if pad.is_zero:
        return x, pad
    cfg = [(0, 0)] * x.ndim
    cfg[ha] = (pad.top, pad.bottom)
    cfg[wa] = (pad.left, pad.right)
    if fill == "constant":
        return xp.pad(x, cfg, mode="constant", constant_values=value), pad
    if fill == "reflect":
        small = any(w > int(x.shape[a]) - 1 for a, (lo, hi) in ((ha, cfg[ha]), (wa, cfg[wa]))
                    for w in (lo, hi))
        return xp.pad(x, cfg, mode="symmetric" if small else "reflect"), pad
    raise ValueError(f"fill must be 'constant' or 'reflect', got {fill!r}")


def unpad(x, padding: Padding, *, axes: Optional[Sequence[int]] = None):
    """Removes a `Padding` from the spatial axes of `x` (exact, including zero pads)."""
    ha, wa = _spatial_axes(x.ndim, axes)
    H, W = x.shape[ha], x.shape[wa]
    if padding.top + padding.bottom >= H or padding.left + padding.right >= W:
        raise ValueError(f"padding {padding} does not fit an array of spatial size {H} x {W}")
    sl = [slice(None)] * x.ndim
    sl[ha] = slice(padding.top, H - padding.bottom)
    sl[wa] = slice(padding.left, W - padding.right)
    return x[tuple(sl)]


def check_stereo_pair(left, right, *, names: tuple[str, str] = ("left", "right")) -> None:
    """Raises ValueError when the two views of a pair differ in shape."""
    ls, rs = tuple(np.shape(left)), tuple(np.shape(right))
    if ls != rs:
        raise ValueError(
            f"stereo pair shapes differ: {names[0]} is {ls}, {names[1]} is {rs}; "
            f"both views must have the same size"
        )


def _xp(x):
    import jax
    import jax.numpy as jnp

    return jnp if isinstance(x, jax.Array) else np
