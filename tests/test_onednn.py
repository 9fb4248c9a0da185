"""The oneDNN convolutions (conv3d_impl="onednn") against NumPy and XLA's own convolutions.

Skipped, with the reason, where the extension cannot be built (no oneDNN from the
`onednn` extra, or no C++ compiler)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import lax

from stereodiff_jax.runtime import onednn
from stereodiff_jax.models import layers as L

pytestmark = pytest.mark.skipif(
    not onednn.available(), reason=f"oneDNN extension unavailable: {onednn.unavailable_reason()}")

RNG = np.random.default_rng(0)
X = jnp.asarray(RNG.normal(size=(2, 4, 6, 8, 3)).astype(np.float32))
K = jnp.asarray((RNG.normal(size=(3, 3, 3, 3, 5)) * 0.3).astype(np.float32))


def _numpy_conv(x, k, strides, pads):
    """Direct definition: out[o] = sum_t x[s o + t - p] k[t], zeros outside x."""
    x, k = np.asarray(x, np.float64), np.asarray(k, np.float64)
    B = x.shape[0]
    xp = np.pad(x, ((0, 0),) + tuple((p, p + s) for p, s in zip(pads, strides)) + ((0, 0),))
    out_sp = [(i + 2 * p - kk) // s + 1 for i, kk, s, p in zip(x.shape[1:4], k.shape[:3],
                                                                 strides, pads)]
    out = np.zeros([B] + out_sp + [k.shape[-1]])
    sd, sh, sw = strides
    Do, Ho, Wo = out_sp
    for a in range(k.shape[0]):
        for b in range(k.shape[1]):
            for c in range(k.shape[2]):
                patch = xp[:, a : a + sd * Do : sd, b : b + sh * Ho : sh, c : c + sw * Wo : sw]
                out += patch @ k[a, b, c]
    return out


def _lax_conv(x, k, strides, pads):
    return lax.conv_general_dilated(
        x, k, strides, [(p, (o - 1) * s + kk - i - p) for i, kk, s, p, o in zip(
            x.shape[1:4], k.shape[:3], strides, pads,
            onednn.output_shape(x.shape, k.shape, strides, pads)[1:4])],
        dimension_numbers=("NDHWC", "DHWIO", "NDHWC"), precision=lax.Precision.HIGHEST)


def _grads(fn, x, k):
    return jax.jit(jax.grad(lambda x, k: jnp.sum(jnp.sin(fn(x, k))), argnums=(0, 1)))(x, k)


@pytest.mark.parametrize("strides,pads,kshape", [
    ((1, 1, 1), (1, 1, 1), (3, 3, 3)),   # the stacks' 3x3x3 convs
    ((2, 2, 2), (1, 1, 1), (3, 3, 3)),   # the hourglasses' downsampling
    ((1, 1, 1), (0, 0, 0), (1, 1, 1)),   # a 1x1x1 redirect
    ((1, 2, 2), (0, 1, 1), (1, 3, 3)),   # a strided 2-D conv as a depth-1 3-D conv
    ((1, 1, 1), (0, 0, 0), (1, 1, 3)),   # unequal kernel sides, odd output sizes
])
def test_conv_matches_numpy_and_lax_gradients(strides, pads, kshape):
    k = jnp.asarray((RNG.normal(size=kshape + (3, 4)) * 0.3).astype(np.float32))
    y = jax.jit(lambda x, k: onednn.conv(x, k, strides, pads))(X, k)
    np.testing.assert_allclose(y, _numpy_conv(X, k, strides, pads), rtol=1e-5, atol=1e-5)
    g = _grads(lambda x, k: onednn.conv(x, k, strides, pads), X, k)
    g_ref = _grads(lambda x, k: _lax_conv(x, k, strides, pads), X, k)
    for a, b in zip(g, g_ref):
        assert a.shape == b.shape
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("fn", [L.conv3d_s1, L.conv3d_s2, L.conv_transpose3d_s2],
                         ids=lambda f: f.__name__)
def test_layer_forms_on_onednn_match_lax(fn):
    np.testing.assert_allclose(fn(X, K, "onednn"), fn(X, K, "lax"), rtol=1e-5, atol=1e-5)
    g = _grads(lambda x, k: fn(x, k, "onednn"), X, K)
    g_ref = _grads(lambda x, k: fn(x, k, "lax"), X, K)
    for a, b in zip(g, g_ref):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-4)


def test_single_output_channel_head_and_module():
    k1 = K[..., :1]
    np.testing.assert_allclose(L.conv3d_s1(X, k1, "onednn"), _numpy_conv(X, k1, (1, 1, 1),
                                                                          (1, 1, 1)), atol=1e-5)
    m_dnnl, m_fast = L.Conv3D(4, impl="onednn"), L.Conv3D(4, impl="fast")
    v = m_fast.init(jax.random.PRNGKey(2), X)
    np.testing.assert_allclose(m_dnnl.apply(v, X), m_fast.apply(v, X), rtol=1e-5, atol=1e-5)
    # Other compute dtypes take the "fast" form (oneDNN's is float32 only).
    bf = L.Conv3D(4, impl="onednn", dtype=jnp.bfloat16).apply(v, X)
    assert bf.dtype == jnp.bfloat16
    np.testing.assert_allclose(np.asarray(bf, np.float32),
                               L.Conv3D(4, impl="fast", dtype=jnp.bfloat16).apply(v, X)
                               .astype(np.float32), rtol=1e-2, atol=1e-2)


def test_bad_inputs_are_named():
    with pytest.raises(TypeError, match="float32 only"):
        onednn.conv(X.astype(jnp.bfloat16), K, (1, 1, 1), (1, 1, 1))
    with pytest.raises(ValueError, match=r"k \[KD, KH, KW, C, O\]"):
        onednn.conv(X, K[..., :2, :], (1, 1, 1), (1, 1, 1))


def test_build_is_cached_and_missing_onednn_is_explained(monkeypatch, tmp_path):
    path = onednn.build()
    assert onednn.build() == path  # the second call finds the cached build
    monkeypatch.setattr(onednn, "_prefixes", lambda: [str(tmp_path)])
    with pytest.raises(RuntimeError, match=r"oneDNN not found.*\.\[onednn\]"):
        onednn.build()


@pytest.mark.parametrize("shape,strides,padding,dilation,on_dnnl", [
    ((2, 9, 12, 5), (1, 1), "SAME", (1, 1), True),
    ((2, 9, 12, 5), (2, 2), ((1, 1), (1, 1)), (1, 1), True),  # right pad unread: oneDNN
    ((2, 8, 12, 5), (2, 2), ((1, 1), (1, 1)), (1, 1), True),
    ((2, 8, 12, 5), (2, 2), "SAME", (1, 1), False),  # SAME pads (0, 1) here: lax
    ((2, 9, 12, 5), (1, 1), ((2, 2), (2, 2)), (2, 2), False),  # dilated: lax
    ((2, 9, 12, 5), (1, 1), ((1, 0), (0, 1)), (1, 1), False),  # asymmetric: lax
])
def test_flax_conv_adapter_matches_lax(shape, strides, padding, dilation, on_dnnl):
    x = jnp.asarray(RNG.normal(size=shape).astype(np.float32))
    k = jnp.asarray((RNG.normal(size=(3, 3, shape[-1], 4)) * 0.3).astype(np.float32))

    def f(conv_fn):
        return lambda x, k: conv_fn(x, k, strides, padding, rhs_dilation=dilation,
                                    dimension_numbers=("NHWC", "HWIO", "NHWC"),
                                    precision=lax.Precision.HIGHEST)

    np.testing.assert_allclose(jax.jit(f(onednn.conv_general_dilated))(x, k),
                               f(lax.conv_general_dilated)(x, k), rtol=1e-5, atol=1e-5)
    for a, b in zip(_grads(f(onednn.conv_general_dilated), x, k),
                    _grads(f(lax.conv_general_dilated), x, k)):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-4)
    hlo = jax.jit(f(onednn.conv_general_dilated)).lower(x, k).as_text()
    assert ("SdConvForward" in hlo) == on_dnnl


def test_feature_extractor_and_unet_on_onednn_match_xla():
    """The 2-D switch changes how the convolutions run, not the parameters or the function."""
    from stereodiff_jax.models.features import FeatureExtractor
    from stereodiff_jax.models.unet import ConditionalUNet

    img = jnp.asarray(RNG.uniform(-1, 1, (1, 32, 64, 3)).astype(np.float32))
    fe = dict(stem_channels=4, channels=(4, 8, 8, 8), blocks=(1, 1, 1, 1), concat_channels=2,
              concat_hidden=8, norm="group")
    # every call compiled: op by op, each operation would compile a program of its own
    v = jax.jit(lambda k: FeatureExtractor(**fe).init(k, img, False))(jax.random.PRNGKey(0))
    v2 = jax.eval_shape(lambda k: FeatureExtractor(**fe, conv2d_impl="onednn").init(
        k, img, False), jax.random.PRNGKey(0))
    assert jax.tree_util.tree_structure(v) == jax.tree_util.tree_structure(v2)
    for a, b in zip(jax.jit(lambda v: FeatureExtractor(**fe).apply(v, img, False))(v),
                    jax.jit(lambda v: FeatureExtractor(**fe, conv2d_impl="onednn").apply(
                        v, img, False))(v)):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-4)

    un = dict(base_channels=4, channel_mults=(1, 2), res_blocks=1, groups=2, time_dim=4,
              time_hidden=8)
    y = jnp.asarray(RNG.uniform(-1, 1, (1, 16, 32)).astype(np.float32))
    cond = jnp.asarray(RNG.normal(size=(1, 16, 32, 3)).astype(np.float32))
    j = jnp.array([88])
    vu = jax.jit(lambda k: ConditionalUNet(**un).init(k, y, j, cond))(jax.random.PRNGKey(1))
    # A non-zero output layer, so the gradients reach every convolution.
    vu = jax.tree_util.tree_map(lambda p: p + 0.05, vu)

    def loss(p, impl):
        return jnp.sum(ConditionalUNet(**un, conv2d_impl=impl).apply(p, y, j, cond) ** 2)

    grad = jax.jit(jax.value_and_grad(loss), static_argnums=1)
    (l, g), (l_ref, g_ref) = grad(vu, "onednn"), grad(vu, "xla")
    np.testing.assert_allclose(l, l_ref, rtol=1e-5)
    for a, b in zip(jax.tree_util.tree_leaves(g), jax.tree_util.tree_leaves(g_ref)):
        np.testing.assert_allclose(a, b, rtol=1e-3, atol=1e-4)
    with pytest.raises(ValueError, match="conv2d_impl"):
        ConditionalUNet(**un, conv2d_impl="cudnn").init(jax.random.PRNGKey(1), y, j, cond)


def _devices_run(n, code):
    import os
    import subprocess
    import sys

    env = dict(os.environ, XLA_FLAGS=f"--xla_force_host_platform_device_count={n}")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    return out.stdout.split()


def test_auto_picks_onednn_on_one_cpu_device_only():
    code = ("import stereodiff_jax, jax; from stereodiff_jax.models import layers as L; "
            "print(jax.device_count(), L.resolve_impl('auto'), L.conv2d_fn('auto') is None)")
    assert _devices_run(1, code) == ["1", "onednn", "False"]
    # Data-parallel runs keep XLA's forms (the partitioner has no rule for the custom calls);
    # this test session has two CPU devices (conftest.py).
    assert jax.device_count() == 2
    assert L.resolve_impl("auto") == "fast" and L.conv2d_fn("auto") is None


def test_model_config_names_a_bad_conv2d_impl():
    from stereodiff_jax.models.stereodiffuer import ModelConfig

    with pytest.raises(ValueError, match="conv2d_impl must be"):
        ModelConfig(conv2d_impl="cudnn")
    assert ModelConfig(conv2d_impl="onednn").conv2d_impl == "onednn"
