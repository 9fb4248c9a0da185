"""The package's malloc settings (stereodiff_jax/runtime/host_memory.py): when they apply, that only
`runtime.configure_cpu()` applies them (importing the package changes nothing), and that
they stop XLA:CPU's large per-call buffers from being faulted in again on every call."""

import json
import os
import statistics
import subprocess
import sys

import pytest

from stereodiff_jax.runtime import host_memory

_REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_settings_respect_the_user_and_the_platform():
    assert host_memory.skip_reason({}, plugins=["numpy", "jax"]) is None
    assert host_memory.skip_reason({"JAX_PLATFORMS": "cpu"}, plugins=["jax_cuda12_plugin"]) is None
    cases = {
        "STEREODIFF_MALLOC_DEFAULTS=0": ({"STEREODIFF_MALLOC_DEFAULTS": "0"}, []),
        "GLIBC_TUNABLES": ({"GLIBC_TUNABLES": "glibc.malloc.arena_max=4"}, []),
        "MALLOC_ARENA_MAX": ({"MALLOC_ARENA_MAX": "2"}, []),
        "JAX_PLATFORMS=cuda": ({"JAX_PLATFORMS": "cuda"}, []),
        "jax_cuda12_plugin": ({}, ["numpy", "jax_cuda12_plugin"]),
    }
    for expected, (env, plugins) in cases.items():
        reason = host_memory.skip_reason(env, plugins=plugins)
        assert reason is not None and expected.split("=")[0] in reason, (env, reason)
    # Unrelated glibc tunables leave malloc to us.
    assert host_memory.skip_reason({"GLIBC_TUNABLES": "glibc.rtld.optional_static_tls=512"},
                                   plugins=[]) is None


_PROBE = r"""
import importlib, json, os, pkgutil, resource, sys
import stereodiff_jax
for m in pkgutil.walk_packages(stereodiff_jax.__path__, "stereodiff_jax."):
    importlib.import_module(m.name)  # every module: none may change the process
from jax._src import xla_bridge
from stereodiff_jax import runtime
from stereodiff_jax.runtime import host_memory
at_import = {"malloc": dict(host_memory.applied), "backend": xla_bridge.backends_are_initialized(),
             "xla_flags": os.environ.get("XLA_FLAGS", "")}
configured = runtime.configure_cpu()
import jax, jax.numpy as jnp
f = jax.jit(lambda x: jnp.sin(x) * 2.0 + 1.0)  # a 128 MiB output, allocated on every call
x = jnp.ones((32 * 1024 * 1024,), jnp.float32)
faults = []
for _ in range(48):
    r0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    y = f(x)
    y.block_until_ready()
    faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - r0)
    del y
print(json.dumps({"applied": host_memory.applied, "faults": faults, "at_import": at_import,
                  "configured": configured, "retained": host_memory.retained_free_bytes()}))
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc malloc only")
def test_large_buffers_are_reused_instead_of_faulted_in_on_every_call():
    def probe(extra_env):
        # JAX's own defaults, not the suite's (conftest.py exports its compilation cache and
        # jax_disable_most_optimizations for the subprocesses of other tests)
        env = {k: v for k, v in os.environ.items()
               if k not in ("GLIBC_TUNABLES", host_memory.DISABLE_ENV)
               and not k.startswith(("MALLOC_", "JAX_")) and k != "XLA_FLAGS"}
        env.update(extra_env, PYTHONPATH=_REPO)
        out = subprocess.run([sys.executable, "-c", _PROBE], env=env, capture_output=True,
                             text=True, timeout=300)
        assert out.returncode == 0, out.stderr[-2000:]
        return json.loads(out.stdout.strip().splitlines()[-1])

    on, off = probe({}), probe({"STEREODIFF_MALLOC_DEFAULTS": "0"})
    if not on["applied"]:
        pytest.skip("not glibc: the settings do not apply here")
    assert on["applied"] == {"M_ARENA_MAX": 1, "M_MMAP_MAX": 0, "M_TRIM_THRESHOLD": -1}
    assert off["applied"] == {}
    # Importing the package and all its modules changes nothing: no malloc settings, no
    # XLA flags, no backend; configure_cpu() applies both settings.
    assert on["at_import"] == {"malloc": {}, "backend": False, "xla_flags": ""}, on["at_import"]
    assert on["configured"]["malloc"] == on["applied"]
    assert on["configured"]["xla_flags"] == ["--xla_cpu_experimental_ynn_fusion_type=individual_dot"]
    pages = 32 * 1024 * 1024 * 4 // 4096  # 32,768 pages of 4 KiB in the output
    # Without the settings every call maps the output afresh and touches each page. With
    # them the heap grows for a few calls before its freed blocks are taken again (for 2 to
    # 12 calls in the runs here, and in one run beside another pytest worker for at least
    # 12 of 23), then the calls reuse its pages: most of 48 calls fault nothing.
    assert min(off["faults"][1:]) > pages // 2, off
    assert statistics.median(on["faults"][1:]) < pages // 20, on
    # The freed outputs stay in the heap with the settings (the memory checks of predict
    # count them as available, inference.available_memory_bytes), and are unmapped without.
    out_bytes = 32 * 1024 * 1024 * 4
    assert on["retained"] >= out_bytes and off["retained"] < out_bytes, (on["retained"],
                                                                         off["retained"])


def test_the_host_description_names_the_cpu_its_cores_and_vector_width(tmp_path):
    from stereodiff_jax.runtime import host

    info = tmp_path / "cpuinfo"
    block = ("processor\t: {i}\nvendor_id\t: AuthenticAMD\ncpu family\t: 26\nmodel\t\t: 2\n"
             "model name\t: AMD EPYC\nflags\t\t: fpu sse2 {flags}\n\n")
    info.write_text(block.format(i=0, flags="avx avx2 avx512f avx512bw")
                    + block.format(i=1, flags="avx"))
    assert host.describe(str(info), cores=2) == "AMD EPYC (family 26, model 2), 2 cores, AVX-512"
    info.write_text("model name\t: Some CPU\nflags\t\t: sse2 avx avx2\n")
    assert host.describe(str(info), cores=4) == "Some CPU, 4 cores, AVX2"
    # no file (another OS): the platform's name and this process's cores, no vector width
    missing = host.describe(str(tmp_path / "absent"))
    assert missing.endswith(f"{len(os.sched_getaffinity(0))} cores") and "AVX" not in missing
