"""The 3-D conv forms compute the same function and the same gradients."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from stereodiff_jax.runtime import onednn
from stereodiff_jax.models import layers as L

# Every form; "onednn" only where its extension builds (tests/test_onednn.py says why not).
IMPL_PARAMS = [pytest.param(i, marks=pytest.mark.skipif(
    i == "onednn" and not onednn.available(), reason="oneDNN extension unavailable"))
    for i in L.IMPLS]

X = jax.random.normal(jax.random.PRNGKey(0), (2, 4, 6, 8, 3))
K = jax.random.normal(jax.random.PRNGKey(1), (3, 3, 3, 3, 5)) * 0.3


def _numpy_conv3d(x, k, stride):
    B, D, H, W, C = x.shape
    O = k.shape[-1]
    xp = np.pad(x, ((0, 0), (1, 1), (1, 1), (1, 1), (0, 0)))
    Do, Ho, Wo = (D - 1) // stride + 1, (H - 1) // stride + 1, (W - 1) // stride + 1
    out = np.zeros((B, Do, Ho, Wo, O))
    for a in range(3):
        for b in range(3):
            for c in range(3):
                patch = xp[:, a : a + stride * Do : stride, b : b + stride * Ho : stride,
                           c : c + stride * Wo : stride]
                out += patch @ k[a, b, c]
    return out


def _numpy_conv_transpose(x, k):
    # PyTorch ConvTranspose3d(k=3, s=2, p=1, output_padding=1): input m, tap t -> 2m + t - 1.
    B, D, H, W, C = x.shape
    out = np.zeros((B, 2 * D + 2, 2 * H + 2, 2 * W + 2, k.shape[-1]))
    for a in range(3):
        for b in range(3):
            for c in range(3):
                out[:, a : a + 2 * D : 2, b : b + 2 * H : 2, c : c + 2 * W : 2] += x @ k[a, b, c]
    return out[:, 1 : 2 * D + 1, 1 : 2 * H + 1, 1 : 2 * W + 1]


@pytest.mark.parametrize("impl", IMPL_PARAMS)
def test_forms_match_numpy_definitions(impl):
    x, k = np.asarray(X, np.float64), np.asarray(K, np.float64)
    np.testing.assert_allclose(L.conv3d_s1(X, K, impl), _numpy_conv3d(x, k, 1), atol=2e-4)
    np.testing.assert_allclose(L.conv3d_s2(X, K, impl), _numpy_conv3d(x, k, 2), atol=2e-4)
    np.testing.assert_allclose(L.conv_transpose3d_s2(X, K, impl), _numpy_conv_transpose(x, k),
                               atol=2e-4)


@pytest.mark.parametrize("fn", [L.conv3d_s1, L.conv3d_s2, L.conv_transpose3d_s2],
                         ids=lambda f: f.__name__)
def test_fast_and_lax_gradients_agree(fn):
    def loss(x, k, impl):
        return jnp.sum(jnp.sin(fn(x, k, impl)))

    g_lax = jax.grad(loss, argnums=(0, 1))(X, K, "lax")
    g_fast = jax.grad(loss, argnums=(0, 1))(X, K, "fast")
    for a, b in zip(g_lax, g_fast):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("impl", IMPL_PARAMS)
def test_single_output_channel_head_form(impl):
    k1 = K[..., :1]
    ref = _numpy_conv3d(np.asarray(X, np.float64), np.asarray(k1, np.float64), 1)
    np.testing.assert_allclose(L.conv3d_s1(X, k1, impl), ref, atol=2e-4)
    g = jax.grad(lambda x, k: jnp.sum(jnp.sin(L.conv3d_s1(x, k, impl))), argnums=(0, 1))(X, k1)
    g_ref = jax.grad(lambda x, k: jnp.sum(jnp.sin(L.conv3d_s1(x, k, "lax"))), argnums=(0, 1))(X, k1)
    for a, b in zip(g, g_ref):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-4)


def test_stride2_needs_even_sizes_and_impl_is_checked():
    with pytest.raises(ValueError, match="multiple of 64"):
        L.conv3d_s2(jnp.zeros((1, 3, 4, 4, 1)), jnp.zeros((3, 3, 3, 1, 1)))
    with pytest.raises(ValueError, match="conv3d_impl"):
        L.conv3d_s1(X, K, "cudnn")


def test_auto_impl_is_fast_on_cpu():
    cpu = "onednn" if onednn.preferred() else "fast"
    assert L.resolve_impl("auto") == (cpu if jax.default_backend() == "cpu" else "lax")
    with pytest.raises(ValueError, match="conv3d_impl"):
        L.resolve_impl("cudnn")


def test_conv3d_module_same_params_for_both_impls():
    m_fast, m_lax = L.Conv3D(4, impl="fast"), L.Conv3D(4, impl="lax")
    v = m_fast.init(jax.random.PRNGKey(2), X)
    assert v["params"]["kernel"].shape == (3, 3, 3, 3, 4)
    np.testing.assert_allclose(m_fast.apply(v, X), m_lax.apply(v, X), atol=1e-4)


@pytest.mark.parametrize("train", [True, False])
def test_batchnorm_matches_flax_values_statistics_and_gradients(train):
    # Our BatchNorm (custom VJP, row-folded sums) against Flax's nn.BatchNorm with the same
    # variables: output, updated running averages and every gradient.
    import flax.linen as nn

    from stereodiff_jax.models.layers import _BatchNormF32, sum_rows

    x = jax.random.normal(jax.random.PRNGKey(0), (2, 3, 5, 8, 6)) * 3.0 + 1.0
    C = x.shape[-1]
    variables = {"params": {"scale": jnp.linspace(0.5, 2.0, C), "bias": jnp.linspace(-1, 1, C)},
                 "batch_stats": {"mean": jnp.linspace(0, 1, C), "var": jnp.linspace(1, 2, C)}}
    ours, ref = _BatchNormF32(not train), nn.BatchNorm(not train, momentum=0.9, epsilon=1e-5)
    assert (jax.tree_util.tree_structure(ours.init(jax.random.PRNGKey(1), x))
            == jax.tree_util.tree_structure(ref.init(jax.random.PRNGKey(1), x)))

    def run(mod):
        def f(p, x):
            y, upd = mod.apply({"params": p, "batch_stats": variables["batch_stats"]}, x,
                               mutable=["batch_stats"])
            return jnp.sum(y * jnp.cos(x)), (y, upd["batch_stats"])
        (_, aux), grads = jax.jit(jax.value_and_grad(f, argnums=(0, 1), has_aux=True))(
            variables["params"], x)  # one program (op by op: about 45 small ones)
        return aux, grads

    (y0, st0), (gp0, gx0) = run(ref)
    (y1, st1), (gp1, gx1) = run(ours)
    np.testing.assert_allclose(y1, y0, rtol=1e-5, atol=1e-5)
    for k in ("mean", "var"):
        np.testing.assert_allclose(st1[k], st0[k], rtol=1e-5, atol=1e-6)
    for k in ("scale", "bias"):
        np.testing.assert_allclose(gp1[k], gp0[k], rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(gx1, gx0, rtol=1e-4, atol=1e-5)
    # The folded row sums equal plain sums, for a row count with and without a power of 2.
    for shape in ((2, 3, 5, 8, 6), (1, 7, 3)):
        z = jax.random.normal(jax.random.PRNGKey(2), shape)
        np.testing.assert_allclose(sum_rows(z)[0], z.reshape(-1, shape[-1]).sum(0), rtol=1e-5,
                                   atol=1e-5)


def test_package_xla_cpu_flags_respect_the_user():
    from stereodiff_jax.runtime import xla_flags

    env = {}
    assert xla_flags.apply_defaults(env) == ["--xla_cpu_experimental_ynn_fusion_type=individual_dot"]
    assert env["XLA_FLAGS"] == "--xla_cpu_experimental_ynn_fusion_type=individual_dot"
    env = {"XLA_FLAGS": "--xla_force_host_platform_device_count=2"}
    xla_flags.apply_defaults(env)
    assert env["XLA_FLAGS"].split() == ["--xla_force_host_platform_device_count=2",
                                        "--xla_cpu_experimental_ynn_fusion_type=individual_dot"]
    env = {"XLA_FLAGS": "--xla_cpu_experimental_ynn_fusion_type=individual_convolution"}
    assert xla_flags.apply_defaults(env) == [] and "individual_dot" not in env["XLA_FLAGS"]
    env = {"STEREODIFF_XLA_DEFAULTS": "0"}
    assert xla_flags.apply_defaults(env) == [] and "XLA_FLAGS" not in env


def test_groupnorm_matches_flax_values_and_gradients():
    import flax.linen as nn

    from stereodiff_jax.models.layers import _GroupNormF32

    x = jax.random.normal(jax.random.PRNGKey(0), (2, 3, 5, 7, 8)) * 2.0 + 0.5
    C = x.shape[-1]
    p = {"scale": jnp.linspace(0.5, 2.0, C), "bias": jnp.linspace(-1, 1, C)}
    ours = _GroupNormF32(4)
    ref = nn.GroupNorm(4, epsilon=1e-5, use_fast_variance=False)
    assert (jax.tree_util.tree_structure(ours.init(jax.random.PRNGKey(1), x))
            == jax.tree_util.tree_structure(ref.init(jax.random.PRNGKey(1), x)))

    def run(mod):
        f = lambda p, x: jnp.sum(mod.apply({"params": p}, x) * jnp.cos(x))
        # one program each (op by op: about 50 small ones)
        return jax.jit(mod.apply)({"params": p}, x), jax.jit(jax.grad(f, argnums=(0, 1)))(p, x)

    y0, (gp0, gx0) = run(ref)
    y1, (gp1, gx1) = run(ours)
    np.testing.assert_allclose(y1, y0, rtol=1e-5, atol=1e-5)
    for k in ("scale", "bias"):
        np.testing.assert_allclose(gp1[k], gp0[k], rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(gx1, gx0, rtol=1e-4, atol=1e-5)
