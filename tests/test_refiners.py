"""The CNN and ConvGRU refinement operators against NumPy versions of their equations, the
multi-update loss, and the operators inside the network and predict."""

import jax
import jax.numpy as jnp
import numpy as np

from stereodiff_jax import inference
from stereodiff_jax.config import load_config
from stereodiff_jax.train.losses import stereodiffuer_loss
from stereodiff_jax.models import refiners as rf


def _conv3(p, x):
    """SAME 3x3 convolution of [N, h, w, C] with a Flax kernel [3, 3, C, O] and bias."""
    k = np.asarray(p["kernel"], np.float64)
    N, h, w, _ = x.shape
    xp = np.pad(x, ((0, 0), (1, 1), (1, 1), (0, 0)))
    out = np.zeros((N, h, w, k.shape[-1]))
    for a in range(3):
        for b in range(3):
            out += np.einsum("nhwc,co->nhwo", xp[:, a:a + h, b:b + w], k[a, b])
    return out + np.asarray(p["bias"], np.float64)


def _sig(x):
    return 1.0 / (1.0 + np.exp(-x))


def _random_params(module, x):
    v = module.init(jax.random.PRNGKey(0), x)
    leaves, tree = jax.tree_util.tree_flatten(v)
    keys = jax.random.split(jax.random.PRNGKey(1), len(leaves))
    v = jax.tree_util.tree_unflatten(tree, [0.3 * jax.random.normal(k, l.shape)
                                            for k, l in zip(keys, leaves)])
    return v, jax.tree_util.tree_map(lambda a: np.asarray(a, np.float64), v)["params"]


COND = jax.random.normal(jax.random.PRNGKey(7), (2, 6, 10, 5))
XN = np.asarray(COND, np.float64)


def test_cnn_refiner_is_one_residual_update():
    m = rf.CNNRefiner(channels=8)
    v, p = _random_params(m, COND)
    h = np.maximum(_conv3(p["conv0"], XN), 0)
    h = np.maximum(_conv3(p["conv1"], h), 0)
    expect = XN[..., -1] + _conv3(p["out"], h)[..., 0]
    np.testing.assert_allclose(m.apply(v, COND), expect, rtol=1e-4, atol=1e-4)
    # as initialised the last conv is zero: refined = initial
    np.testing.assert_allclose(m.apply(m.init(jax.random.PRNGKey(0), COND), COND), COND[..., -1])


def test_convgru_refiner_matches_the_gru_equations_update_by_update():
    m = rf.ConvGRURefiner(hidden=6)
    v, p = _random_params(m, COND)
    out = np.asarray(m.apply(v, COND), np.float64)
    assert out.shape == (rf.CONVGRU_UPDATES, 2, 6, 10)
    h = np.tanh(_conv3(p["init"], XN))
    y = XN[..., -1]
    g = p["gru"]
    for t in range(rf.CONVGRU_UPDATES):
        x = np.concatenate([XN, y[..., None]], -1)
        hx = np.concatenate([h, x], -1)
        z, r = _sig(_conv3(g["convz"], hx)), _sig(_conv3(g["convr"], hx))
        q = np.tanh(_conv3(g["convq"], np.concatenate([r * h, x], -1)))
        h = (1 - z) * h + z * q
        y = y + _conv3(p["head1"], np.maximum(_conv3(p["head0"], h), 0))[..., 0]
        np.testing.assert_allclose(out[t], y, rtol=1e-3, atol=1e-4)


def test_update_weights_and_the_multi_update_loss():
    np.testing.assert_allclose(rf.update_weights(4), [0.729, 0.81, 0.9, 1.0])
    gt = jnp.full((1, 2, 2), 10.0)
    valid = jnp.ones((1, 2, 2), bool)
    init = jnp.full((3, 1, 2, 2), 10.0)  # initial terms 0
    ref = jnp.stack([jnp.full((1, 1, 2, 2), 10.0 + e) for e in (3.0, 2.0)])  # [T=2, K'=1, ...]
    loss, terms = stereodiffuer_loss(init, ref, gt, valid, refine_scales=(2,),
                                     update_weights=(0.5, 1.0))
    # MSE 9 and 4: 0.5 * 9 + 1.0 * 4 = 8.5, times eta_2 = 1
    assert float(terms["ref_2"]) == 8.5 and float(loss) == 8.5


def test_operators_in_the_network_and_predict():
    for kind in ("none", "cnn", "convgru"):
        c = load_config("configs/smoke.py")
        c.model.refinement = kind
        v = jax.eval_shape(lambda k: inference.init_variables(c, k), jax.random.PRNGKey(0))
        assert "unet" not in v["params"]
        assert ("refiner" in v["params"]) == (kind != "none")
        assert ("sap" in v["params"]) == (kind != "none")  # "none" builds no condition
        settings = inference.SamplerSettings.from_config(c, 4)
        x = jax.ShapeDtypeStruct((1, 64, 128, 3), jnp.float32)
        keys = jax.ShapeDtypeStruct((1, 2), jnp.uint32)
        outs = jax.eval_shape(lambda v, l, r, k: inference.predict_padded(
            v, l, r, k, settings=settings), v, x, x, keys)
        assert [o.shape for o in outs] == [(1, 64, 128)] * 4
    # a real call: with the zero-initialised last conv the refined map is the initial one
    v = inference.init_variables(c, jax.random.PRNGKey(0))
    img = np.random.default_rng(0).integers(0, 255, (64, 128, 3), dtype=np.uint8)
    pred = inference.predict(v, img, np.roll(img, -3, axis=1), config=c, num_steps=4)
    np.testing.assert_allclose(pred.refined, pred.initial, atol=1e-5)
