"""Alias of `stereodiff_jax.geometry` (padding helpers), importable next to `data.io`."""

from stereodiff_jax.geometry import Padding, check_stereo_pair, pad_to_multiple, padding_for, unpad

__all__ = ["Padding", "check_stereo_pair", "pad_to_multiple", "padding_for", "unpad"]
