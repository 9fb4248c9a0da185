"""CPU runtime settings and the oneDNN convolution extension.

Importing stereodiff_jax changes nothing in the process. The command-line tools, `make demo`
and the benchmarks call `configure_cpu()` first; a library user who wants the same CPU speed
calls it once, before the first JAX computation:

    import stereodiff_jax.runtime
    stereodiff_jax.runtime.configure_cpu()

It applies two settings, each documented in its module and each skipped where it does not
help (another backend, user-chosen values):
  xla_flags.py    XLA:CPU convolutions through Eigen rather than YNNPACK (faster training);
                  off with STEREODIFF_XLA_DEFAULTS=0
  host_memory.py  glibc malloc options that keep XLA:CPU's large per-call buffers in the heap;
                  off with STEREODIFF_MALLOC_DEFAULTS=0
"""

from __future__ import annotations

import os

from stereodiff_jax.runtime import host_memory, xla_flags


def configure_cpu(environ=os.environ) -> dict:
    """Applies the XLA:CPU flags and the malloc settings to this process; returns what was
    applied ({"xla_flags": [...], "malloc": {...}}). Call it before JAX creates its backend
    (a warning says so when it is too late); calling it again does nothing more."""
    return {"xla_flags": xla_flags.apply_defaults(environ),
            "malloc": host_memory.apply_defaults(environ)}
