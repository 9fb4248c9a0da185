"""The ablation switches of the paper's tables: attention modules against NumPy versions of their
papers' equations (and their gradients), the pyramid switch's scales and loss terms, every
switch tracing the training loss, and one combination of switches taking a real step."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from stereodiff_jax.train import step as step_lib
from stereodiff_jax.config import config_to_json, load_config
from stereodiff_jax.models import attention_modules as am


def _np_sigmoid(x):
    return 1.0 / (1.0 + np.exp(-x))


def _np_softmax(x, axis):
    e = np.exp(x - x.max(axis=axis, keepdims=True))
    return e / e.sum(axis=axis, keepdims=True)


def _dense(p, x):
    return x @ np.asarray(p["kernel"], np.float64) + np.asarray(p["bias"], np.float64)


def _conv1x1(p, x):
    return np.einsum("bhwc,co->bhwo", x, np.asarray(p["kernel"], np.float64)[0, 0]) + np.asarray(
        p["bias"], np.float64)


def _randomised(module, f):
    v = module.init(jax.random.PRNGKey(0), f)
    # every parameter random (the non-local output conv starts at zero)
    leaves, tree = jax.tree_util.tree_flatten(v)
    keys = jax.random.split(jax.random.PRNGKey(1), len(leaves))
    leaves = [0.3 * jax.random.normal(k, x.shape) for k, x in zip(keys, leaves)]
    v = jax.tree_util.tree_unflatten(tree, leaves)
    _assert_differentiable(module, v, f)
    return v, np.asarray(module.apply(v, f), np.float64), jax.tree_util.tree_map(np.asarray, v)[
        "params"]


def _assert_differentiable(module, v, f):
    """The module's backward pass: finite gradients that reach the input and every
    parameter (what a training step of the switch that selects it needs; the switches'
    whole-network test below traces the loss's forward pass only)."""
    gv, gf = jax.jit(jax.grad(lambda v, f: jnp.sum(jnp.sin(module.apply(v, f))),
                              argnums=(0, 1)))(v, f)
    assert np.isfinite(np.asarray(gf)).all() and np.abs(np.asarray(gf)).max() > 0
    for path, g in jax.tree_util.tree_leaves_with_path(gv):
        g = np.asarray(g)
        assert np.isfinite(g).all() and np.abs(g).max() > 0, jax.tree_util.keystr(path)


F = jax.random.normal(jax.random.PRNGKey(5), (2, 6, 10, 32))
FN = np.asarray(F, np.float64)


def test_se_matches_squeeze_and_excitation():
    _, out, p = _randomised(am.SE(), F)
    z = FN.mean(axis=(1, 2))
    s = _np_sigmoid(_dense(p["fc2"], np.maximum(_dense(p["fc1"], z), 0)))
    np.testing.assert_allclose(out, FN * s[:, None, None, :], rtol=1e-4, atol=1e-5)


def test_cbam_matches_channel_then_spatial_attention():
    _, out, p = _randomised(am.CBAM(), F)
    mlp = lambda v: _dense(p["fc2"], np.maximum(_dense(p["fc1"], v), 0))  # noqa: E731
    mc = _np_sigmoid(mlp(FN.mean(axis=(1, 2))) + mlp(FN.max(axis=(1, 2))))
    f1 = FN * mc[:, None, None, :]
    pooled = np.stack([f1.mean(-1), f1.max(-1)], -1)  # [B, h, w, 2]
    k = np.asarray(p["spatial"]["kernel"], np.float64)  # [7, 7, 2, 1]
    padded = np.pad(pooled, ((0, 0), (3, 3), (3, 3), (0, 0)))
    B, h, w, _ = pooled.shape
    conv = np.zeros((B, h, w))
    for a in range(7):
        for b in range(7):
            conv += np.einsum("bhwc,c->bhw", padded[:, a:a + h, b:b + w], k[a, b, :, 0])
    ms = _np_sigmoid(conv + float(p["spatial"]["bias"][0]))
    np.testing.assert_allclose(out, f1 * ms[..., None], rtol=1e-4, atol=1e-5)


def test_gc_block_matches_global_context():
    _, out, p = _randomised(am.GCBlock(), F)
    B, h, w, C = FN.shape
    a = _np_softmax(_conv1x1(p["key"], FN).reshape(B, h * w), axis=1)
    ctx = np.einsum("bnc,bn->bc", FN.reshape(B, h * w, C), a)
    t = _dense(p["transform1"], ctx)
    mu, var = t.mean(-1, keepdims=True), t.var(-1, keepdims=True)
    t = (t - mu) / np.sqrt(var + 1e-6) * p["ln"]["scale"] + p["ln"]["bias"]
    t = _dense(p["transform2"], np.maximum(t, 0))
    np.testing.assert_allclose(out, FN + t[:, None, None, :], rtol=1e-4, atol=1e-4)


def test_non_local_matches_the_embedded_gaussian_block():
    _, out, p = _randomised(am.NonLocal(), F)
    B, h, w, C = FN.shape
    th = _conv1x1(p["theta"], FN).reshape(B, h * w, -1)
    ph = _conv1x1(p["phi"], FN).reshape(B, h * w, -1)
    g = _conv1x1(p["g"], FN).reshape(B, h * w, -1)
    att = _np_softmax(np.einsum("bnc,bmc->bnm", th, ph), axis=-1)
    y = np.einsum("bnm,bmc->bnc", att, g).reshape(B, h, w, -1)
    np.testing.assert_allclose(out, FN + _conv1x1(p["out"], y), rtol=1e-4, atol=1e-4)
    # as initialised (zero output conv) the block is the identity
    m = am.NonLocal()
    np.testing.assert_allclose(m.apply(m.init(jax.random.PRNGKey(0), F), F), F, atol=0)


# Abstract training states by model config, shared by the tests below: the pyramid test's
# configs differ from the switch test's only in `diffusion.train_refine_scales`, which
# shapes no parameter (an initialiser's trace is about 4 s of a switch's 9).
_STATES = {}


def _abstract_state(c):
    k = (config_to_json(c.model), tuple(c.train.crop_size))
    if k not in _STATES:
        _STATES[k] = jax.eval_shape(lambda key: step_lib.create_train_state(c, key),
                                    jax.random.PRNGKey(0))
    return _STATES[k]


def _abstract_batch(c):
    h, w = c.train.crop_size
    return {"left": jax.ShapeDtypeStruct((1, h, w, 3), jnp.uint8),
            "right": jax.ShapeDtypeStruct((1, h, w, 3), jnp.uint8),
            "disp": jax.ShapeDtypeStruct((1, h, w), jnp.float32),
            "valid": jax.ShapeDtypeStruct((1, h, w), jnp.bool_)}


def _abstract_loss_metrics(c, settings):
    """The training loss's metrics, traced on shapes (its forward pass: a fifth of tracing
    the whole step, 2.4 s against 11.9 s for the smoke config)."""
    state = _abstract_state(c)
    _, (metrics, _) = jax.eval_shape(lambda p, st, b: step_lib.compute_loss(
        p, st, b, jax.random.PRNGKey(0), settings), state.params, state.batch_stats,
        _abstract_batch(c))
    return state, metrics


# Each switch's backward pass is checked where it adds code: the attention modules' gradients
# above, and real training steps of the smoke network with SAP (test_model.py's fit), of the
# CNN refiner with SE (test_train_step_options.py), of ConvGRU with the non-local block on two
# scales (below) and of one scale without SAP or cross-attention (MACHINERY, the loop's tests).
# The other switches only leave modules out.
@pytest.mark.parametrize("field,value", [("attention", a) for a in am.ATTENTIONS]
                         + [("refinement", r) for r in ("none", "cnn", "convgru")]
                         + [("scales", 1), ("scales", 2), ("condition", "dini_only"),
                            ("use_ssb", False), ("use_csb", False)])
def test_every_switch_traces_the_training_loss(field, value):
    c = load_config("configs/smoke.py")
    c.model[field] = value
    state, metrics = _abstract_loss_metrics(c, step_lib.StepSettings.from_config(c))
    names = set(state.params)
    K = c.model.scales
    assert {f"gamma{k}" for k in range(K)} <= names and f"gamma{K}" not in names
    assert ("attention" in names) == (c.model.attention not in ("sap", "none")
                                      and c.model.condition == "dini_and_cprime")
    refine = {k for k in metrics if k.startswith("ref_")}
    assert (refine == set()) == (c.model.refinement == "none")
    assert {k for k in metrics if k.startswith("init_")} == {f"init_{k}" for k in range(K)}


@pytest.mark.parametrize("scales,refine,expect_scales,expect_weights", [
    (3, (0, 1, 2), (0, 1, 2), (0.5, 0.7, 1.0)),
    (2, (0, 1, 2), (0, 1), (0.7, 1.0)),
    (2, (2,), (1,), (0.7, 1.0)),
    (1, (0, 1, 2), (0,), (1.0,)),
])
def test_pyramid_switch_reindexes_the_loss_from_the_finest(scales, refine, expect_scales,
                                                           expect_weights):
    c = load_config("configs/smoke.py")
    c.model.scales = scales
    c.diffusion.train_refine_scales = refine
    s = step_lib.StepSettings.from_config(c)
    assert s.refine_scales == expect_scales and s.loss_weights == expect_weights
    # the loss's forward pass names the terms
    _, metrics = _abstract_loss_metrics(c, s)
    assert {k for k in metrics if k.startswith("ref_")} == {f"ref_{k}" for k in expect_scales}


def test_no_existing_refined_scale_is_an_error():
    c = load_config("configs/smoke.py")
    c.model.scales = 1
    c.diffusion.train_refine_scales = (0,)
    with pytest.raises(ValueError, match="names none of the 1 scales"):
        step_lib.StepSettings.from_config(c)


# (The SE module with the CNN refiner on one scale takes its real steps in
# test_train_step_options.py::test_trainable_refinement_holds_the_stereo_part_exactly.)
@pytest.mark.parametrize("overrides", [{"attention": "nonlocal", "scales": 2,
                                        "refinement": "convgru"}])
def test_switches_take_a_real_training_step(overrides, random_smoke_batch):
    c = load_config("configs/smoke.py")
    for k, v in overrides.items():
        c.model[k] = v
    c.train.warmup_steps = 0
    settings = step_lib.StepSettings.from_config(c)
    state = step_lib.create_train_state(c, jax.random.PRNGKey(0))
    batch = random_smoke_batch()
    before = np.asarray(jax.tree_util.tree_leaves(state.params["features"])[0])
    new, m = step_lib.jit_train_step(settings)(state, batch, jax.random.PRNGKey(1))
    assert bool(m["finite"]) and np.isfinite(float(m["loss"]))
    assert np.abs(np.asarray(jax.tree_util.tree_leaves(new.params["features"])[0]) - before).max() > 0
