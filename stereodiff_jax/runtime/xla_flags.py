"""XLA:CPU flags that `runtime.configure_cpu()` applies (before JAX creates a backend).

On XLA:CPU (jaxlib 0.10.2) convolutions go to YNNPACK by default. On this project's CPU
(benchmarks/compare_pytorch.py and shared/reference/cpu-performance.md), for the depth-stacked
3-D conv of the finest volume (1 x 48 x 64 x 128 x 32, 21.7 GFLOP): YNNPACK's forward takes
139-150 ms on both cores, but its input gradient 248 ms on one core and its kernel gradient
830-890 ms; XLA's Eigen convolutions take 122, 118 and 234 ms. Whole programs, same run:
the full config's stereo-part training step 28.6 s -> 15.6 s, its forward 2.89 -> 2.32 s; the
small config's training step 2.00 -> 1.50 s, its 4-step predict 2.45 -> 2.31 s. So the
package keeps YNNPACK for dots only (`--xla_cpu_experimental_ynn_fusion_type=individual_dot`)
unless the user chose otherwise: the flag is added only when XLA_FLAGS does not already set
it, and `STEREODIFF_XLA_DEFAULTS=0` turns the whole thing off. It is an xla_cpu_* flag:
GPU and TPU backends ignore it. Both libraries compute the same float32 convolutions (the
layer tests compare every form with NumPy either way).
"""

from __future__ import annotations

import os
import warnings

CPU_FLAGS = {"xla_cpu_experimental_ynn_fusion_type": "individual_dot"}
DISABLE_ENV = "STEREODIFF_XLA_DEFAULTS"


def apply_defaults(environ=os.environ) -> list:
    """Adds the package's XLA:CPU flags to XLA_FLAGS unless already set; returns those added.

    Effective only before the first JAX computation creates the CPU backend (XLA reads
    XLA_FLAGS once); the command-line tools call it (through `configure_cpu`) first.
    """
    if environ.get(DISABLE_ENV, "1") == "0":
        return []
    flags = environ.get("XLA_FLAGS", "")
    added = [f"--{k}={v}" for k, v in CPU_FLAGS.items() if f"--{k}" not in flags]
    if added:
        environ["XLA_FLAGS"] = " ".join([flags] + added).strip()
        if environ is os.environ and _backend_exists():
            warnings.warn("stereodiff_jax.runtime.configure_cpu() was called after JAX created "
                          f"its backend, so its XLA:CPU flags ({' '.join(added)}) do not apply "
                          "in this process; call it before the first JAX computation "
                          "(see stereodiff_jax/runtime/xla_flags.py)", stacklevel=3)
    return added


def _backend_exists() -> bool:
    import sys

    if "jax" not in sys.modules:
        return False
    try:
        from jax._src import xla_bridge

        return bool(xla_bridge.backends_are_initialized())
    except Exception:  # a private API: never fail an import over a warning
        return False


# Programs that initialise variables (a run's training state, a model's variables) run once
# and are mostly random-number code. At XLA:CPU's default backend optimisation level (3:
# LLVM -O3) the small config's state initialiser took 67.6 s to compile and 24.4 s at level
# 2, with the same state bit for bit and a run of 0.06 s either way; the training step and
# `predict` gain nothing from level 2 and run slower (benchmarks/compile_effort.py,
# docs/performance.md "Compilation"). Only the initialisers use it, and only on CPU.
INITIALISER_OPTIONS = {"xla_backend_optimization_level": 2}


def initialiser_options():
    """The compile options of an initialiser's program: `INITIALISER_OPTIONS` on the CPU
    backend, none elsewhere or under `jax_disable_most_optimizations` (the tests' setting,
    which asks for less)."""
    import jax

    if jax.default_backend() != "cpu" or jax.config.read("jax_disable_most_optimizations"):
        return None
    return dict(INITIALISER_OPTIONS)
