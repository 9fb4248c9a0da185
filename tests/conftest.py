"""Shared test set-up: fast XLA compiles and two simulated CPU devices.

`jax_num_cpu_devices` must be set before any JAX computation runs, so it lives here.
"""

import os

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")

import sys  # noqa: E402

import jax  # noqa: E402

# configs/ is installed as a package with stereodiff-jax; from a bare checkout the
# repository root makes it importable.
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

jax.config.update("jax_num_cpu_devices", 2)
# Tests check numbers, not speed: skip most of XLA's optimisation passes to compile faster.
jax.config.update("jax_disable_most_optimizations", True)
