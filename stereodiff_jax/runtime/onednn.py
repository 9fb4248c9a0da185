"""Optional float32 convolutions through oneDNN on XLA:CPU (`conv3d_impl="onednn"`).

XLA:CPU runs convolutions on Eigen or YNNPACK; on this project's CPU both are slower than
oneDNN, the library PyTorch's CPU convolutions use (benchmarks/compare_pytorch.py).
This module builds a small XLA FFI extension (`native/onednn_conv.cc`) against the oneDNN
that pip installs (`pip install -e '.[onednn]'`: onednn-cpu-gomp and its headers), registers
three custom calls (forward, input gradient, kernel gradient) and exposes `conv`, a
differentiable NDHWC x DHWIO convolution with any stride and left padding.

The extension is compiled once with the system C++ compiler (`CXX`, default g++) into
`$STEREODIFF_CACHE` (default ~/.cache/stereodiff_jax), named by a hash of the source and of the
jaxlib and oneDNN it was built for; the write is atomic, so concurrent first uses are safe.
`available()` says whether all of that worked and `unavailable_reason()` why not; nothing
here is imported by the package unless a model asks for the "onednn" form.

`conv3d_impl = conv2d_impl = "auto"` (the defaults) pick these convolutions on a single CPU
device when the extension is available (`preferred`), and XLA's forms otherwise. Custom
calls are CPU-only and are not serialised by `jax.export`: `stereodiff_jax.export` uses
XLA's forms.
"""

from __future__ import annotations

import functools
import hashlib
import os
import shutil
import subprocess
import sys
import tempfile

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

_SOURCE = os.path.join(os.path.dirname(os.path.abspath(__file__)), "native", "onednn_conv.cc")
_TARGETS = {"forward": "SdConvForward", "backward_data": "SdConvBackwardData",
            "backward_weights": "SdConvBackwardWeights"}
_LIBNAME = "libdnnl.so.3"
_state: dict = {}


def _prefixes() -> list:
    roots = [os.environ.get("STEREODIFF_ONEDNN_ROOT"), sys.prefix, sys.base_prefix]
    return [r for r in dict.fromkeys(roots) if r]


def _find_onednn() -> tuple[str, str]:
    """(include dir, lib dir) of a oneDNN with headers and libdnnl.so.3, or RuntimeError."""
    for root in _prefixes():
        inc, lib = os.path.join(root, "include"), os.path.join(root, "lib")
        if (os.path.exists(os.path.join(inc, "oneapi", "dnnl", "dnnl.hpp"))
                and os.path.exists(os.path.join(lib, _LIBNAME))):
            return inc, lib
    raise RuntimeError(
        f"oneDNN not found (looked for include/oneapi/dnnl/dnnl.hpp and lib/{_LIBNAME} under "
        f"{_prefixes()}); install it with pip install -e '.[onednn]' or set "
        "STEREODIFF_ONEDNN_ROOT")


def _cache_dir() -> str:
    return os.environ.get("STEREODIFF_CACHE",
                          os.path.join(os.path.expanduser("~"), ".cache", "stereodiff_jax"))


def build(verbose: bool = True) -> str:
    """Compiles the extension if no matching build is cached (saying so on stderr unless
    not `verbose`); returns the .so path."""
    inc, lib = _find_onednn()
    jax_inc = jax.ffi.include_dir()
    cxx = os.environ.get("CXX", "g++")
    if shutil.which(cxx) is None:
        raise RuntimeError(f"no C++ compiler {cxx!r} on PATH (set CXX) to build {_SOURCE}")
    with open(_SOURCE, "rb") as f:
        src = f.read()
    libfile = os.path.realpath(os.path.join(lib, _LIBNAME))
    h = hashlib.sha256(src + jax.__version__.encode() + jax_inc.encode() + libfile.encode()
                       + str(os.path.getsize(libfile)).encode()).hexdigest()[:16]
    out = os.path.join(_cache_dir(), f"sd_onednn_conv-{h}.so")
    if os.path.exists(out):
        return out
    os.makedirs(_cache_dir(), exist_ok=True)
    if verbose:
        print(f"stereodiff_jax: building the oneDNN convolutions once ({out})", file=sys.stderr,
              flush=True)
    fd, tmp = tempfile.mkstemp(suffix=".so", dir=_cache_dir())
    os.close(fd)
    cmd = [cxx, "-O2", "-std=c++17", "-shared", "-fPIC", "-w", "-I", jax_inc, "-I", inc,
           _SOURCE, "-o", tmp, "-L", lib, f"-l:{_LIBNAME}", f"-Wl,-rpath,{lib}"]
    try:
        r = subprocess.run(cmd, capture_output=True, text=True)
        if r.returncode != 0:
            raise RuntimeError(f"building {_SOURCE} failed ({' '.join(cmd)}):\n{r.stderr[-4000:]}")
        os.replace(tmp, out)  # atomic: a concurrent build writes the same bytes
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)
    return out


def _load() -> None:
    if "error" in _state or "lib" in _state:
        return
    try:
        import ctypes

        path = build()
        so = ctypes.cdll.LoadLibrary(path)
        for name in _TARGETS.values():
            jax.ffi.register_ffi_target(name, jax.ffi.pycapsule(getattr(so, name)),
                                        platform="cpu")
        _state["lib"] = path
    except Exception as e:  # reported by available() / require()
        _state["error"] = f"{type(e).__name__}: {e}"


def available() -> bool:
    """Whether the oneDNN convolutions can run here (builds and loads them on first call)."""
    _load()
    return "lib" in _state


def unavailable_reason() -> str | None:
    _load()
    return _state.get("error")


def preferred() -> bool:
    """Whether "auto" picks oneDNN: the CPU backend with a single device, and the extension
    available. With several devices the SPMD partitioner would replicate the custom calls'
    operands (it has no sharding rule for them), so data-parallel runs keep XLA's forms."""
    if jax.default_backend() != "cpu" or jax.device_count() != 1:
        return False
    if not available() and _installed_but_broken():
        import warnings

        warnings.warn(f"oneDNN is installed but its convolutions are unusable, so XLA's are "
                      f"used: {_state['error']}", stacklevel=2)
        _state["warned"] = True
    return available()


def _installed_but_broken() -> bool:
    if _state.get("warned"):
        return False
    try:
        _find_onednn()
    except RuntimeError:
        return False  # not installed: XLA's forms, silently (the extra is optional)
    return True


def require() -> None:
    """Raises a RuntimeError that says why, unless `available()`."""
    if not available():
        raise RuntimeError(f"conv3d_impl='onednn' is not usable here: {_state['error']}")


def _call(target: str, shape, a, b, strides, pads):
    attrs = {n: np.int64(v) for n, v in zip(("sd", "sh", "sw"), strides)}
    attrs.update({n: np.int64(v) for n, v in zip(("pd", "ph", "pw"), pads)})
    out = jax.ShapeDtypeStruct(tuple(shape), jnp.float32)
    # Under vmap a call per batch element (nothing in the model vmaps a convolution).
    return jax.ffi.ffi_call(_TARGETS[target], out, vmap_method="sequential")(a, b, **attrs)


def output_shape(x_shape, k_shape, strides, pads) -> tuple:
    spatial = tuple((i + 2 * p - k) // s + 1
                    for i, k, s, p in zip(x_shape[1:4], k_shape[:3], strides, pads))
    return (x_shape[0],) + spatial + (k_shape[-1],)


@functools.partial(jax.custom_vjp, nondiff_argnums=(2, 3))
def conv(x: jax.Array, k: jax.Array, strides: tuple, pads: tuple) -> jax.Array:
    """Float32 conv of x [N, D, H, W, C] with k [KD, KH, KW, C, O]; `pads` zeros on the left
    of each axis and as many on the right as floor((i + 2 p - k) / s) + 1 outputs need."""
    return _forward(x, k, strides, pads)


def _forward(x, k, strides, pads):
    if x.dtype != jnp.float32 or k.dtype != jnp.float32:
        raise TypeError(f"oneDNN convolutions are float32 only, got {x.dtype} x {k.dtype}")
    if x.ndim != 5 or k.ndim != 5 or x.shape[-1] != k.shape[3]:
        raise ValueError(f"expected x [N, D, H, W, C] and k [KD, KH, KW, C, O], got "
                         f"{x.shape} and {k.shape}")
    return _call("forward", output_shape(x.shape, k.shape, strides, pads), x, k, strides, pads)


def _conv_fwd(x, k, strides, pads):
    return _forward(x, k, strides, pads), (x, k)


def _conv_bwd(strides, pads, res, g):
    x, k = res
    g = g.astype(jnp.float32)
    dx = _call("backward_data", x.shape, g, k, strides, pads)
    dk = _call("backward_weights", k.shape, x, g, strides, pads)
    return dx, dk


conv.defvjp(_conv_fwd, _conv_bwd)


@jax.custom_vjp
def conv_transpose_s2(x: jax.Array, k: jax.Array) -> jax.Array:
    """PyTorch's ConvTranspose3d(k=3, stride=2, padding=1, output_padding=1) of x
    [N, D, H, W, Cin] with k [3, 3, 3, Cin, Cout]: the input gradient of the stride-2,
    padding-1 conv whose kernel is k with its channel axes swapped."""
    return _transpose_forward(x, k)


def _transpose_forward(x, k):
    n, d, h, w, _ = x.shape
    kc = jnp.swapaxes(k, 3, 4)  # the forward conv's kernel: [3, 3, 3, Cout, Cin]
    return _call("backward_data", (n, 2 * d, 2 * h, 2 * w, k.shape[-1]), x, kc,
                 (2, 2, 2), (1, 1, 1))


def _transpose_fwd(x, k):
    return _transpose_forward(x, k), (x, k)


def _transpose_bwd(res, g):
    x, k = res
    g = g.astype(jnp.float32)
    kc = jnp.swapaxes(k, 3, 4)
    dx = _call("forward", x.shape, g, kc, (2, 2, 2), (1, 1, 1))
    dkc = _call("backward_weights", kc.shape, g, x, (2, 2, 2), (1, 1, 1))
    return dx, jnp.swapaxes(dkc, 3, 4)


conv_transpose_s2.defvjp(_transpose_fwd, _transpose_bwd)


def _padding_pairs(padding, in_sp, k_sp, strides):
    if isinstance(padding, str):
        return lax.padtype_to_pads(in_sp, k_sp, strides, padding)
    return [tuple(p) for p in padding]


def conv_general_dilated(lhs, rhs, window_strides, padding, lhs_dilation=None,
                         rhs_dilation=None, dimension_numbers=None, feature_group_count=1,
                         precision=None, **kwargs):
    """`lax.conv_general_dilated` for Flax's `nn.Conv(conv_general_dilated=...)`: 2-D float32
    NHWC x HWIO convolutions without dilation or groups run on oneDNN (as depth-1 3-D convs),
    every other case on lax (also paddings whose output size differs from `conv`'s, which
    pads the left as asked and the right as far as the last output reads)."""
    def fallback():
        return lax.conv_general_dilated(lhs, rhs, window_strides, padding, lhs_dilation,
                                        rhs_dilation, dimension_numbers, feature_group_count,
                                        precision=precision, **kwargs)

    nhwc = lax.conv_dimension_numbers(lhs.shape, rhs.shape, ("NHWC", "HWIO", "NHWC"))
    dn = (lax.conv_dimension_numbers(lhs.shape, rhs.shape, dimension_numbers)
          if dimension_numbers is not None else None)
    if (lhs.ndim != 4 or dn != nhwc or feature_group_count != 1 or kwargs
            or any(d != 1 for d in (lhs_dilation or ()) + (rhs_dilation or ()))
            or lhs.dtype != jnp.float32 or rhs.dtype != jnp.float32 or not available()):
        return fallback()
    strides = tuple(window_strides)
    pairs = _padding_pairs(padding, lhs.shape[1:3], rhs.shape[:2], strides)
    lo = tuple(p[0] for p in pairs)
    out = output_shape((lhs.shape[0], 1) + lhs.shape[1:], (1,) + rhs.shape, (1,) + strides,
                       (0,) + lo)
    lax_out = tuple((i + p[0] + p[1] - k) // st + 1 for i, p, k, st in
                    zip(lhs.shape[1:3], pairs, rhs.shape[:2], strides))
    want_hi = tuple((o - 1) * st + k - i - p for o, st, k, i, p in
                    zip(out[2:4], strides, rhs.shape[:2], lhs.shape[1:3], lo))
    # Right pads beyond what the last output reads change nothing: only the sizes must agree.
    if lax_out != out[2:4] or min(lo) < 0 or min(want_hi) < 0:
        return fallback()
    return conv(lhs[:, None], rhs[None], (1,) + strides, (0,) + lo)[:, 0]
