"""Model pieces against direct NumPy implementations of the paper's equations."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from stereodiff_jax.models import cost_volume as CV
from stereodiff_jax.models import regression as R
from stereodiff_jax.models.aggregation import Gamma
from stereodiff_jax.models.attention import ConfidenceCrossAttention
from stereodiff_jax.models.features import FeatureExtractor
from stereodiff_jax.models.sap import SAP
from stereodiff_jax.models.stereodiffuer import (ModelConfig, StereoDiffuer, abstract_variables,
                                                param_breakdown)
from stereodiff_jax.models.unet import ConditionalUNet

RNG = np.random.default_rng(0)


def test_cost_volumes_match_slow_reference():
    B, H, W, C, G, D, Cc = 2, 3, 7, 12, 3, 5, 2
    fl, fr = RNG.normal(size=(2, B, H, W, C)).astype(np.float32)
    cl, cr = RNG.normal(size=(2, B, H, W, Cc)).astype(np.float32)
    gwc = np.zeros((B, D, H, W, G))
    cat = np.zeros((B, D, H, W, 2 * Cc))
    for d in range(D):
        for w in range(d, W):  # zeros where w < d
            prod = fl[:, :, w] * fr[:, :, w - d]  # [B, H, C]
            gwc[:, d, :, w] = prod.reshape(B, H, G, C // G).mean(-1)
            cat[:, d, :, w, :Cc] = cl[:, :, w]
            cat[:, d, :, w, Cc:] = cr[:, :, w - d]
    np.testing.assert_allclose(CV.gwc_volume(fl, fr, D, G), gwc, atol=1e-6)
    np.testing.assert_allclose(CV.concat_volume(cl, cr, D), cat, atol=1e-6)
    comb = CV.combined_volume(fl, fr, cl, cr, D, G)
    assert comb.shape == (B, D, H, W, G + 2 * Cc)


def test_avg_pool_is_block_mean():
    x = RNG.normal(size=(1, 4, 8, 2)).astype(np.float32)
    p = CV.avg_pool(x, 2)
    np.testing.assert_allclose(p[0, 1, 2], x[0, 2:4, 4:6].mean(axis=(0, 1)), atol=1e-6)
    with pytest.raises(ValueError, match="divisible"):
        CV.avg_pool(x[:, :3], 2)


def test_soft_argmin_on_one_hot_and_confidence():
    D = 12
    cost = np.full((1, D, 2, 3), -50.0, np.float32)
    target = np.array([[3, 0, 11], [7, 5, 1]])
    for h in range(2):
        for w in range(3):
            cost[0, target[h, w], h, w] = 50.0
    d, conf = R.soft_argmin(jnp.asarray(cost))
    np.testing.assert_allclose(d[0], target, atol=1e-5)
    np.testing.assert_allclose(conf[0], 1.0, atol=1e-6)
    # a uniform cost gives the mean plane and the minimum confidence 1 / D
    d, conf = R.soft_argmin(jnp.zeros((1, D, 1, 1)))
    assert float(d[0, 0, 0]) == pytest.approx((D - 1) / 2) and float(conf[0, 0, 0]) == pytest.approx(1 / D)


def test_upsampled_disparity_is_in_full_resolution_pixels():
    d = jnp.full((1, 4, 8), 3.0)
    up = R.upsample_disparity(d, 16, 32)
    np.testing.assert_allclose(up, 12.0, atol=1e-6)
    y = R.normalize_disparity(jnp.array([0.0, 96.0, 192.0]), 192)
    np.testing.assert_allclose(y, [-1, 0, 1])
    np.testing.assert_allclose(R.denormalize_disparity(y, 192), [0, 96, 192], atol=1e-5)


def test_guided_upsampling_keeps_a_depth_step_that_bilinear_ramps():
    # one program per input shape (op by op: about 70 small ones)
    guided = jax.jit(R.guided_upsample, static_argnums=(2,), static_argnames=("sigma_r",))
    # Low resolution (f = 4): two sample columns at 0 planes, two at 2 planes (8 px at full
    # resolution); the left image changes colour exactly where the depth steps (column 8).
    d = jnp.array([[[0.0, 0.0, 2.0, 2.0]] * 2])  # [1, 2, 4]
    img = jnp.where(jnp.arange(16)[None, None, :, None] < 8, -0.5, 0.5) * jnp.ones((1, 8, 16, 3))
    g = guided(d, img, sigma_r=0.15)
    step = np.where(np.arange(16) < 8, 0.0, 8.0)
    np.testing.assert_allclose(g[0], np.broadcast_to(step, (8, 16)), atol=1e-3)
    bil = R.upsample_disparity(d, 8, 16)
    assert float(bil[0, 0, 7]) > 1.0 and float(bil[0, 0, 8]) < 7.0  # the ramp it replaces
    # a constant map stays constant (in full-resolution px) whatever the image
    noisy = jax.random.uniform(jax.random.PRNGKey(0), (1, 8, 16, 3), minval=-1, maxval=1)
    np.testing.assert_allclose(guided(jnp.full((1, 2, 4), 3.0), noisy, 0.15), 12.0,
                               atol=1e-4)
    # a pixel whose colour matches no sample falls back to the bilinear value (no NaN)
    odd = img.at[0, 3, 5].set(40.0)
    got = guided(d, odd, sigma_r=0.15)
    assert bool(jnp.all(jnp.isfinite(got)))
    assert float(got[0, 3, 5]) == pytest.approx(float(bil[0, 3, 5]), abs=1e-4)
    # the gradient reaches the disparities, not the image
    gd, gi = jax.grad(lambda a, b: guided(a, b, 0.15).sum(), argnums=(0, 1))(d, img)
    assert float(jnp.abs(gd).sum()) > 0 and float(jnp.abs(gi).sum()) == 0.0
    with pytest.raises(ValueError, match="one integer factor"):
        guided(d, jnp.zeros((1, 8, 12, 3)), 0.15)


@pytest.mark.parametrize("B, h, w, f", [(2, 8, 16, 4), (1, 3, 5, 16), (2, 4, 6, 8)])
def test_guided_upsampling_block_form_equals_the_indexed_form(B, h, w, f):
    # The block form (for symbolic sizes in jax.export) against the indexed one (concrete
    # sizes, every measured run), borders included: float32 round-off apart.
    key = jax.random.PRNGKey(h * w + f)
    d = jax.random.uniform(key, (B, h, w)) * 16.0
    img = jax.random.uniform(jax.random.fold_in(key, 1), (B, h * f, w * f, 3), minval=-1,
                             maxval=1)
    # each form as one program (op by op, each case compiled about 100 small ones: 7-19 s)
    a = jax.jit(lambda d, i: R._guided_indexed(d, i, 0.15, 2, 1.0))(d, img)
    b = jax.jit(lambda d, i: R._guided_blocks(d, i, 0.15, 2, 1.0, f))(d, img)
    np.testing.assert_allclose(a, b, atol=1e-4 * f, rtol=1e-5)


def _conv(x, kernel, bias):
    """NumPy 'SAME' conv of NHWC x with an HWIO kernel (odd size)."""
    kh, kw = kernel.shape[:2]
    ph, pw = kh // 2, kw // 2
    xp = np.pad(x, ((0, 0), (ph, ph), (pw, pw), (0, 0)))
    H, W = x.shape[1:3]
    out = np.zeros(x.shape[:3] + (kernel.shape[-1],))
    for a in range(kh):
        for b in range(kw):
            out += xp[:, a : a + H, b : b + W] @ kernel[a, b]
    return out + bias


def _softmax(x, axis):
    e = np.exp(x - x.max(axis=axis, keepdims=True))
    return e / e.sum(axis=axis, keepdims=True)


@pytest.mark.parametrize("scale_by_n", [False, True])
def test_sap_matches_numpy_equations(scale_by_n):
    B, h, w, C = 2, 3, 5, 6
    f = RNG.normal(size=(B, h, w, C)).astype(np.float32)
    mod = SAP(C, scale_by_n=scale_by_n)
    v = mod.init(jax.random.PRNGKey(0), f)
    p = jax.tree_util.tree_map(np.asarray, v["params"])
    conv = lambda name, x: _conv(x, p[name]["kernel"], p[name]["bias"])  # noqa: E731
    N = h * w
    fs1, fs2, fc1, fc2 = conv("s1", f), conv("s2", f), conv("c1", f), conv("c2", f)
    pooled = fs1.mean(axis=(1, 2))  # [B, C]: R1(P_avg(F_s1)), a 1 x C row
    A = _softmax(fs2.reshape(B, N, C).transpose(0, 2, 1), axis=2)  # C x HW, softmax over HW
    o_s = np.einsum("bc,bcn->bn", pooled, A) * (N if scale_by_n else 1)  # 1 x C times C x HW
    wts = _softmax(fc2.reshape(B, N), axis=1)  # HW x 1
    o_c = np.einsum("bcn,bn->bc", fc1.reshape(B, N, C).transpose(0, 2, 1), wts)  # C x HW . HW x 1
    fused = o_s.reshape(B, h, w, 1) + o_c[:, None, None, :]
    expect = conv("fuse", fused) + f
    np.testing.assert_allclose(mod.apply(v, f), expect, rtol=1e-4, atol=1e-4)


def test_cross_attention_matches_numpy_equations():
    B, h, w, C, dk, H, out_c = 2, 3, 4, 8, 4, 2, 5
    s = RNG.normal(size=(B, h, w, C)).astype(np.float32)
    conf = RNG.uniform(size=(B, h, w)).astype(np.float32)
    mod = ConfidenceCrossAttention(dk, H, out_c)
    v = mod.init(jax.random.PRNGKey(1), s, conf)
    p = jax.tree_util.tree_map(np.asarray, v["params"])
    conv = lambda name, x: _conv(x, p[name]["kernel"], p[name]["bias"])  # noqa: E731
    N = h * w
    q = conv("q1", np.maximum(conv("q0", conf[..., None]), 0)).reshape(B, N, H, dk // H)
    k = conv("k", s).reshape(B, N, H, dk // H)
    val = conv("v", s).reshape(B, N, H, C // H)
    out = np.zeros((B, N, H, C // H))
    for b in range(B):
        for hd in range(H):
            phi_q = _softmax(q[b, :, hd], axis=1)  # rows: each query's features
            phi_k = _softmax(k[b, :, hd], axis=0)  # columns: over positions
            out[b, :, hd] = phi_q @ (phi_k.T @ val[b, :, hd])
    y = s + conv("proj", out.reshape(B, h, w, C))
    np.testing.assert_allclose(mod.apply(v, s, conf), conv("out", y), rtol=1e-4, atol=1e-4)


def test_module_shapes_non_square_both_views():
    # Both views of a batch of 2 go through the extractor together: 4 images, 64 x 128.
    # (shapes only: traced with jax.eval_shape, nothing is computed)
    key = jax.random.PRNGKey(0)
    x = jnp.zeros((4, 64, 128, 3))
    fe = FeatureExtractor(8, (8, 16, 16, 16), (1, 1, 1, 1), 4, 16)
    (g, c, l4), _ = jax.eval_shape(lambda k: fe.init_with_output(k, x, False), key)
    assert g.shape == (4, 16, 32, 48) and c.shape == (4, 16, 32, 4) and l4.shape == (4, 16, 32, 16)
    vol = jnp.zeros((2, 16, 16, 32, 20))
    (feat, cost), _ = jax.eval_shape(lambda k: Gamma(8).init_with_output(k, vol, False), key)
    assert feat.shape == (2, 16, 16, 32, 8) and cost.shape == (2, 16, 16, 32)
    unet = ConditionalUNet(8, (1, 2), 1, 4, 8, 32)
    out, _ = jax.eval_shape(lambda k: unet.init_with_output(
        k, jnp.zeros((3, 64, 128)), jnp.zeros((3,), jnp.int32), jnp.zeros((3, 64, 128, 9))), key)
    assert out.shape == (3, 64, 128)
    with pytest.raises(ValueError, match="divisible by 2"):
        unet.init(jax.random.PRNGKey(0), jnp.zeros((1, 63, 128)), jnp.zeros((1,), jnp.int32),
                  jnp.zeros((1, 63, 128, 9)))


def test_full_config_parameter_counts_match_spec():
    params = abstract_variables(ModelConfig(), 256, 512)["params"]
    counts = param_breakdown(params)
    spec = {"backbone": 3.32e6, "regularization": 3.89e6, "unet": 14.2e6, "total": 21.6e6,
            "sap_attention": 0.24e6}
    for k, v in spec.items():
        assert abs(counts[k] - v) / v < 0.10, (k, counts[k], v)


def test_small_config_parameter_counts_match_spec():
    from configs import small
    from stereodiff_jax.config import model_config

    cfg = model_config(small.get_config())
    variables = abstract_variables(cfg, 128, 256)
    counts = param_breakdown(variables["params"])
    spec = {"backbone": 0.379e6, "regularization": 0.980e6, "sap_attention": 0.060e6,
            "unet": 0.639e6, "total": 2.06e6}
    for k, v in spec.items():
        assert abs(counts[k] - v) / v < 0.10, (k, counts[k], v)
    # The same variables build volumes of twice the range (model.volume_max_disp): no
    # parameter depends on the number of disparity planes.
    wide = dataclasses.replace(cfg, volume_max_disp=2 * cfg.max_disp)
    x = jax.ShapeDtypeStruct((1, 64, 128, 3), jnp.float32)
    out = jax.eval_shape(lambda v, l, r: StereoDiffuer(wide).apply(v, l, r), variables, x, x)
    assert out.disp_init.shape == (cfg.scales, 1, 64, 128)


def test_config_rejects_bad_values():
    with pytest.raises(ValueError, match="multiple of 64"):
        ModelConfig(max_disp=48)
    with pytest.raises(ValueError, match="refine_stride"):
        ModelConfig(refine_stride=3)
    for bad in (96, 64):  # not a multiple of 64; below max_disp
        with pytest.raises(ValueError, match="volume_max_disp"):
            ModelConfig(max_disp=128, volume_max_disp=bad)
    with pytest.raises(ValueError, match="unknown model config fields"):
        ModelConfig.from_dict({"max_disparity": 192})
    with pytest.raises(ValueError, match="guided_sigma_r"):
        ModelConfig(guided_sigma_r=0.0)
    with pytest.raises(ValueError, match="guided_radius"):
        ModelConfig(guided_radius=0)
