"""Flax Linen modules of StereoDiffuer (NHWC images, NDHWC volumes)."""
