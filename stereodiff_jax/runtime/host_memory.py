"""glibc malloc settings that `runtime.configure_cpu()` applies (before JAX creates a backend).

XLA:CPU allocates every program's temporary buffer (and its outputs) afresh for each call, with
`posix_memalign` on one of its worker threads. glibc serves a thread's request from that
thread's own arena, and an arena's heap holds at most 64 MiB, so anything bigger is a fresh
`mmap` that `free` unmaps again: every call of a program with a large temp buffer faults all
of its pages in, zero-filled by the kernel, one 4 KiB page at a time. The small config's
stereo-part training step (batch 2, 128 x 256) has a 207 MiB temp buffer: 53,000 page faults
and about 0.2 s of system time per call, against 0.9-1.3 s of wall time (measured
with `resource.getrusage` around the compiled step, and traced to this `mmap` with gdb).

Three settings, through `mallopt`, keep that memory in the process instead:
  M_ARENA_MAX = 1      every thread allocates from the main arena, whose heap can grow,
  M_MMAP_MAX = 0       which then serves big requests too instead of mapping them,
  M_TRIM_THRESHOLD = -1  and keeps freed memory at its top rather than returning it
                         ("-1 disables trimming completely", mallopt(3)).
The next calls then reuse the same pages: no faults, and the step is faster by about the
system time it saved (benchmarks/compare_pytorch.py, variants "onednn" and "onednn_glibc").
The costs: freed memory stays resident until the process exits (it counts as used in the
host's MemAvailable, so `retained_free_bytes` reports it for memory checks that read that),
and the heap grows to room
for several buffers before it reuses freed ones, so the peak RSS grows (the same
stereo-part training steps, maximum RSS over a process that compiles and runs the step:
1,313 vs 1,238 MiB in the small config, 6,686 vs 4,491 MiB in the full config at 256 x 512,
whose temp buffer is 2.5 GiB); and every thread takes one arena's lock, which could slow a
many-threaded data pipeline on a big host. `STEREODIFF_MALLOC_DEFAULTS=0` turns them off.

They are applied only where they help: on Linux with glibc, when the process will run XLA's
CPU backend (JAX_PLATFORMS unset or starting with "cpu", and no accelerator plugin of JAX
installed; an accelerator's buffers are not on this heap), when the user has not set glibc
malloc options (GLIBC_TUNABLES with glibc.malloc.*, or MALLOC_*_ variables), and before JAX
creates its backend: a thread that has already allocated keeps its arena, so settings made
later help nothing (a warning then says so).
"""

from __future__ import annotations

import functools
import os
import sys
import warnings

DISABLE_ENV = "STEREODIFF_MALLOC_DEFAULTS"
# mallopt(3) parameters (malloc.h) and the values we set.
M_TRIM_THRESHOLD, M_MMAP_MAX, M_ARENA_MAX = -1, -4, -8
SETTINGS = {"M_ARENA_MAX": (M_ARENA_MAX, 1), "M_MMAP_MAX": (M_MMAP_MAX, 0),
            "M_TRIM_THRESHOLD": (M_TRIM_THRESHOLD, -1)}
_USER_MALLOC_ENV = ("MALLOC_ARENA_MAX", "MALLOC_ARENA_TEST", "MALLOC_MMAP_MAX_",
                    "MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_", "MALLOC_TOP_PAD_")
# Top-level modules of JAX's accelerator plugins (jax_cuda12_plugin, jax_rocm7_plugin, ...).
_ACCELERATOR_PLUGINS = ("jax_cuda", "jax_rocm", "libtpu", "jax_plugins")
applied: dict = {}


def skip_reason(environ=os.environ, plugins=None) -> str | None:
    """Why the settings would not be applied in a process with this environment (None: they
    would). `plugins`: importable top-level module names (default: those on sys.path)."""
    if environ.get(DISABLE_ENV, "1") == "0":
        return f"{DISABLE_ENV}=0"
    if not sys.platform.startswith("linux"):
        return f"not Linux ({sys.platform})"
    if "glibc.malloc." in environ.get("GLIBC_TUNABLES", ""):
        return "GLIBC_TUNABLES sets glibc.malloc options"
    user = [k for k in _USER_MALLOC_ENV if k in environ]
    if user:
        return f"{user[0]} is set"
    platforms = environ.get("JAX_PLATFORMS", "").strip().lower()
    if platforms and not platforms.startswith("cpu"):
        return f"JAX_PLATFORMS={platforms}"
    if not platforms:
        names = _top_level_modules() if plugins is None else plugins
        accel = sorted(n for n in names if n.startswith(_ACCELERATOR_PLUGINS))
        if accel:
            return f"an accelerator plugin is installed ({accel[0]})"
    return None


def _top_level_modules() -> list:
    import pkgutil

    try:
        return [m.name for m in pkgutil.iter_modules()]
    except Exception:  # an unreadable sys.path entry must not break the import
        return []


def apply_defaults(environ=os.environ) -> dict:
    """Sets the three malloc options unless `skip_reason`; returns what was set (also kept
    in `applied`). Call it before the first JAX computation, as the command-line tools do."""
    if applied or skip_reason(environ) is not None:
        return dict(applied)
    from stereodiff_jax.runtime.xla_flags import _backend_exists

    if _backend_exists():
        warnings.warn("stereodiff_jax.runtime.configure_cpu() was called after JAX created "
                      "its backend, so its malloc settings (stereodiff_jax/runtime/host_memory.py) "
                      "are not applied: XLA:CPU's large buffers are mapped and faulted in on "
                      "every call; call it before the first JAX computation", stacklevel=3)
        return {}
    try:
        import ctypes

        libc = ctypes.CDLL(None)
        if not hasattr(libc, "gnu_get_libc_version"):
            return {}  # not glibc (musl and others): its allocator is not the one described
        mallopt = libc.mallopt
        mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    except (OSError, AttributeError):
        return {}
    for name, (param, value) in SETTINGS.items():
        if mallopt(param, value) == 1:
            applied[name] = value
    return dict(applied)


@functools.lru_cache(maxsize=None)
def _mallinfo2():
    """glibc's mallinfo2 with its result type, looked up once; None where it is missing."""
    try:
        import ctypes

        class _MallInfo2(ctypes.Structure):
            _fields_ = [(name, ctypes.c_size_t) for name in (
                "arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks",
                "uordblks", "fordblks", "keepcost")]

        fn = ctypes.CDLL(None).mallinfo2
    except (OSError, AttributeError):
        return None
    fn.argtypes, fn.restype = (), _MallInfo2
    return fn


def retained_free_bytes() -> int:
    """Bytes this process's malloc holds free for reuse (glibc's mallinfo2 `fordblks`): with
    trimming off (above) memory freed by earlier XLA calls stays here, and the host's
    MemAvailable no longer counts it although the next allocation takes it first. 0 where
    unknown (not glibc, or a glibc older than 2.33)."""
    fn = _mallinfo2()
    return 0 if fn is None else int(fn().fordblks)
