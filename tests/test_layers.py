"""The 3-D conv forms compute the same function and the same gradients."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from stereodiff_jax.models import layers as L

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


@pytest.mark.parametrize("impl", L.IMPLS)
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


@pytest.mark.parametrize("impl", L.IMPLS)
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
    assert L.resolve_impl("auto") == ("fast" if jax.default_backend() == "cpu" else "lax")
    with pytest.raises(ValueError, match="conv3d_impl"):
        L.resolve_impl("cudnn")


def test_conv3d_module_same_params_for_both_impls():
    m_fast, m_lax = L.Conv3D(4, impl="fast"), L.Conv3D(4, impl="lax")
    v = m_fast.init(jax.random.PRNGKey(2), X)
    assert v["params"]["kernel"].shape == (3, 3, 3, 3, 4)
    np.testing.assert_allclose(m_fast.apply(v, X), m_lax.apply(v, X), atol=1e-4)
