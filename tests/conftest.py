"""Shared test set-up: fast XLA compiles and two simulated CPU devices.

`jax_num_cpu_devices` must be set before any JAX computation runs, so it lives here.
"""

import os

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")
# The package's malloc settings (stereodiff_jax/runtime/host_memory.py) speed up repeated calls of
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

from stereodiff_jax.runtime import configure_cpu  # noqa: E402

# XLA:CPU's older kernel emitters compile the unoptimised programs of the tests in about half
# the time of its MLIR fusion emitters (the smoke config's training step 22-23 s against
# 37-38 s, the same loss; docs/testing.md). With optimisations on, what the tools
# run, they are the slower ones (267 s against 55 s for the small config's step), so this is
# the tests' choice only. In XLA_FLAGS, so the tests' subprocesses inherit it with the cache.
if "--xla_cpu_use_fusion_emitters" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = " ".join(
        [os.environ.get("XLA_FLAGS", ""), "--xla_cpu_use_fusion_emitters=false"]).strip()

# The tools' XLA:CPU flags (malloc stays off, above), so the programs compiled here and in
# the tools' subprocesses share their persistent-cache keys.
configure_cpu()

jax.config.update("jax_num_cpu_devices", 2)
# Tests check numbers, not speed: skip most of XLA's optimisation passes to compile faster.
jax.config.update("jax_disable_most_optimizations", True)

# One persistent compilation cache for the whole run, shared by the pytest workers
# (pytest-xdist starts them with the controller's environment) and by the subprocesses the
# tests start (they inherit the variables below): a program built alike twice compiles once.
if "STEREODIFF_TEST_XLA_CACHE" not in os.environ:
    _CACHE = tempfile.mkdtemp(prefix="stereodiff_xla_cache_")
    os.environ["STEREODIFF_TEST_XLA_CACHE"] = _CACHE
    atexit.register(shutil.rmtree, _CACHE, ignore_errors=True)
CACHE_DIR = os.environ["STEREODIFF_TEST_XLA_CACHE"]
os.environ.update(JAX_COMPILATION_CACHE_DIR=CACHE_DIR, JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
                  JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0", JAX_DISABLE_MOST_OPTIMIZATIONS="1")
jax.config.update("jax_compilation_cache_dir", CACHE_DIR)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


import numpy as _np  # noqa: E402
import pytest  # noqa: E402


@pytest.fixture
def random_smoke_batch():
    """A function (seed, batch, height, width) -> a random uint8 training batch with
    disparities in [1, 40) px and every pixel valid; 64 x 64 by default, the smallest size
    the smoke config takes (a training step runs in about a third of a 64 x 128 step's time)."""
    def make(seed=0, batch=1, height=64, width=64):
        rng = _np.random.default_rng(seed)
        return {"left": rng.integers(0, 255, (batch, height, width, 3), dtype=_np.uint8),
                "right": rng.integers(0, 255, (batch, height, width, 3), dtype=_np.uint8),
                "disp": rng.uniform(1, 40, (batch, height, width)).astype(_np.float32),
                "valid": _np.ones((batch, height, width), bool)}
    return make


# What the tests of the training machinery (what trains, what is held, what loads) use: the
# smoke config with one cost-volume scale, no guided-upsampling cue and XLA's own 3-D
# convolutions (what accelerators run; "auto" picks the CPU forms only on the CPU), whose
# training step compiles in about half the smoke config's time. The tests of the model
# itself keep all of it.
LEAN = {"scales": 1, "cond_dini_guided": False, "conv3d_impl": "lax"}
# What the tests of the training loop and the tools use, where nothing depends on the network
# (checkpoints, resume, two processes, the tools' plumbing): LEAN without SAP and the
# cross-attention and with a U-Net of two levels of one width; its training step compiles in
# about 70 % of LEAN's time. (With one level the U-Net's self-attention runs over every
# pixel: a 64 x 128 predict took 5.2 s instead of 0.5 s, a step 1.7 s instead of 0.7 s.)
MACHINERY = {**LEAN, "condition": "dini_only", "attention": "none", "unet_mults": (1, 1)}


def smoke_config_with(fields):
    """The smoke config with the given model fields (LEAN, MACHINERY, ...)."""
    from stereodiff_jax.config import load_config

    c = load_config(os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
                                 "configs", "smoke.py"))
    for k, v in fields.items():
        c.model[k] = v
    return c


def lean_smoke_config():
    """The smoke config with LEAN's model fields."""
    return smoke_config_with(LEAN)


@pytest.fixture
def lean_smoke():
    """The function lean_smoke_config, for tests that take it as a fixture."""
    return lean_smoke_config


# `make test-fast` (-m "not slow"): the files that train, evaluate or export a network are
# marked slow; what is left checks the math, I/O, data and the single modules.
SLOW_FILES = {
    "test_ablation_switches.py", "test_ablations.py", "test_evaluate.py", "test_export.py",
    "test_memory_and_gpu_check.py", "test_mixed_precision.py", "test_model.py",
    "test_onednn.py", "test_train_loop.py", "test_train_step_options.py",
}


# The files in order of their time in the suite, longest first (`pytest --durations=0`,
# summed by file). `make test` hands whole files to its two workers in collection order, so
# the longest go first and the short ones fill the gaps at the end: in alphabetical order the
# longest file started last and one worker idled about 70 s at the end.
LONGEST_FIRST = [
    "test_train_loop.py", "test_model.py", "test_train_step_options.py",
    "test_ablation_switches.py", "test_evaluate.py", "test_mixed_precision.py",
    "test_export.py", "test_memory_and_gpu_check.py", "test_model_parts.py",
    "test_refiners.py", "test_ablations.py", "test_onednn.py", "test_layers.py",
    "test_host_memory.py", "test_data.py", "test_sampler.py",
]


def pytest_collection_modifyitems(config, items):
    for item in items:
        if item.path.name in SLOW_FILES:
            item.add_marker(pytest.mark.slow)
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: keeps the rest


# At the end of a `make test` run an xdist worker can be interrupted (KeyboardInterrupt)
# while the garbage collector runs JAX's `_xla_gc_callback`, after every test has passed; pytest
# then prints it as a PytestUnraisableExceptionWarning with a traceback, outside any test,
# which reads like a failure. The filter is added here because pytest's unraisable-exception
# check runs right after this hook, past the test-time warning filters; it matches only that
# callback interrupted, nothing a test raises.
def pytest_unconfigure(config):
    import warnings

    warnings.filterwarnings(
        "ignore", message=r"(?s)Exception ignored in: <function _xla_gc_callback .*KeyboardInterrupt",
        category=pytest.PytestUnraisableExceptionWarning)


# STEREODIFF_TEST_PROFILE=FILE: one JSON line per test with the seconds this process spent
# in XLA compilation, the number of programs it compiled and how many of those came from the
# persistent cache (from JAX's own log records), and the programs that took over a second by
# name: to see where the suite's time goes and which programs two tests could share
# (`pytest --durations` gives the wall time). A module-scoped fixture's programs count for
# the first test that uses it.
if os.environ.get("STEREODIFF_TEST_PROFILE"):
    import json as _json
    import logging as _logging
    import re as _re

    _spent = {"compile_s": 0.0, "compiles": 0, "cache_hits": 0, "slow_programs": []}

    class _TimingLog(_logging.Handler):
        def emit(self, record):
            msg = record.getMessage()
            m = _re.search(r"Finished XLA compilation of (.*) in ([\d.e-]+) ?s", msg)
            if m:
                _spent["compile_s"] += float(m.group(2))
                _spent["compiles"] += 1
                if float(m.group(2)) >= 1.0:
                    _spent["slow_programs"].append((m.group(1), round(float(m.group(2)), 1)))
            elif msg.startswith("Persistent compilation cache hit"):
                _spent["cache_hits"] += 1

    for _name in ("jax._src.dispatch", "jax._src.interpreters.pxla", "jax._src.pjit",
                  "jax._src.compiler"):
        _logger = _logging.getLogger(_name)
        _logger.setLevel(_logging.DEBUG)
        _logger.addHandler(_TimingLog())
        _logger.propagate = False

    def pytest_runtest_logfinish(nodeid, location):
        row = {"test": nodeid, **_spent}
        path = os.environ["STEREODIFF_TEST_PROFILE"] + "." + os.environ.get(
            "PYTEST_XDIST_WORKER", "main")
        with open(path, "a") as f:
            f.write(_json.dumps(row) + "\n")
        _spent.update(compile_s=0.0, compiles=0, cache_hits=0, slow_programs=[])
