"""Shared test set-up: fast XLA compiles and two simulated CPU devices.

`jax_num_cpu_devices` must be set before any JAX computation runs, so it lives here.
"""

import os

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")
# The package's malloc settings (stereodiff_jax/host_memory.py) speed up repeated calls of
# big programs; the tests compile many small ones, which ran ~7 % slower with them
# (tests/test_layers.py, two runs each way). tests/test_host_memory.py checks them itself.
os.environ.setdefault("STEREODIFF_MALLOC_DEFAULTS", "0")

import atexit  # noqa: E402
import shutil  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402

import jax  # noqa: E402

# configs/ is installed as a package with stereodiff-jax; from a bare checkout the
# repository root makes it importable.
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

jax.config.update("jax_num_cpu_devices", 2)
# Tests check numbers, not speed: skip most of XLA's optimisation passes to compile faster.
jax.config.update("jax_disable_most_optimizations", True)

# One persistent compilation cache for the session: a program two tests build alike (the
# smoke training step of gpu_check --tiny and of the mixed-precision test) compiles once.
_CACHE = tempfile.mkdtemp(prefix="stereodiff_xla_cache_")
atexit.register(shutil.rmtree, _CACHE, ignore_errors=True)
jax.config.update("jax_compilation_cache_dir", _CACHE)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


import numpy as _np  # noqa: E402
import pytest  # noqa: E402


@pytest.fixture
def random_smoke_batch():
    """A function (seed, batch, height, width) -> a random uint8 training batch with
    disparities in [1, 40) px and every pixel valid (smoke-config sizes by default)."""
    def make(seed=0, batch=1, height=64, width=128):
        rng = _np.random.default_rng(seed)
        return {"left": rng.integers(0, 255, (batch, height, width, 3), dtype=_np.uint8),
                "right": rng.integers(0, 255, (batch, height, width, 3), dtype=_np.uint8),
                "disp": rng.uniform(1, 40, (batch, height, width)).astype(_np.float32),
                "valid": _np.ones((batch, height, width), bool)}
    return make
