"""Alias of `stereodiff_jax.viz` (colour maps and figures), importable next to `data.io`."""

from stereodiff_jax.viz import compose, disparity_to_color, error_to_color, write_side_by_side

__all__ = ["compose", "disparity_to_color", "error_to_color", "write_side_by_side"]
