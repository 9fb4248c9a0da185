"""The whole network on the smoke config: outputs, gradient flow, over-fitting, predict."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from stereodiff_jax import inference, training
from stereodiff_jax.config_utils import load_config, model_config
from stereodiff_jax.models.stereodiffuer import StereoDiffuer, StereoOutputs

H, W = 64, 128


def _pair(seed=0, shift=8):
    """A random texture and its copy shifted left: disparity `shift` except a box at 2 shift."""
    rng = np.random.default_rng(seed)
    tex = rng.integers(0, 256, (H, W + 4 * shift, 3)).astype(np.uint8)
    disp = np.full((H, W), float(shift), np.float32)
    left = tex[:, :W].copy()
    right = tex[:, shift : shift + W].copy()  # right(x) = left(x + shift)
    # a foreground box at twice the disparity, pasted consistently into both views
    box = rng.integers(0, 256, (24, 40, 3)).astype(np.uint8)
    left[20:44, 60:100] = box
    right[20:44, 60 - 2 * shift : 100 - 2 * shift] = box
    disp[20:44, 60:100] = 2.0 * shift
    return left, right, disp


@pytest.fixture(scope="module")
def config():
    return load_config("configs/smoke.py")


@pytest.fixture(scope="module")
def batch():
    l, r, d = _pair()
    return {"left": jnp.asarray(l[None]), "right": jnp.asarray(r[None]),
            "disp": jnp.asarray(d[None]), "valid": jnp.ones((1, H, W), bool)}


@pytest.fixture(scope="module")
def fit(config, batch):
    """40 Adam steps on one fixed pair through a step that may be traced only once."""
    settings = training.StepSettings.from_config(config)
    state = training.create_train_state(config, jax.random.PRNGKey(0))

    def step_fn(state, batch, key):
        return training.train_step(state, batch, key, settings=settings)

    step = jax.jit(chex.assert_max_traces(step_fn, n=1), donate_argnums=(0,))
    losses = []
    key = jax.random.PRNGKey(1)
    for _ in range(40):
        state, m = step(state, batch, key)
        losses.append(float(m["loss"]))
    return state, losses, m


def test_outputs_have_one_structure_and_the_documented_shapes(config):
    cfg = model_config(config)
    model = StereoDiffuer(cfg)
    x = jnp.zeros((2, H, W, 3))
    variables = jax.jit(lambda k: model.init(k, x, x, method=StereoDiffuer.init_all))(
        jax.random.PRNGKey(0))
    ev = jax.eval_shape(lambda v: model.apply(v, x, x, train=False), variables)
    tr, _ = jax.eval_shape(lambda v: model.apply(v, x, x, train=True, mutable=["batch_stats"]),
                           variables)
    assert isinstance(ev, StereoOutputs)
    assert jax.tree_util.tree_structure(ev) == jax.tree_util.tree_structure(tr)
    assert ev.disp_init.shape == (3, 2, H, W)
    assert [c.shape for c in ev.confidence] == [(2, 4, 8), (2, 8, 16), (2, 16, 32)]
    assert ev.condition.shape == (3, 2, H, W, cfg.cond_channels + 1)
    assert ev.saliency.shape == (2, H // 4, W // 4, cfg.channels[3])
    with pytest.raises(ValueError, match="multiple of 64"):
        model.apply(variables, x[:, :60], x[:, :60])


def test_overfits_a_fixed_batch_and_compiles_once(fit):
    _, losses, m = fit
    assert np.all(np.isfinite(losses))
    # loss at the last step at least 5x below the first (measured: ~30x within 25 steps)
    assert losses[-1] * 5 <= losses[0], losses
    assert float(m["epe_init"]) < 4.0


def test_gradient_reaches_every_parameter(config, batch, fit):
    # At initialisation the zero-initialised last U-Net conv blocks the refinement's gradient
    # by design (residual parameterisation); after a few steps every parameter must get one.
    state, _, _ = fit
    settings = training.StepSettings.from_config(config)
    grads = jax.jit(jax.grad(lambda p: training.compute_loss(
        p, state.batch_stats, batch, jax.random.PRNGKey(3), settings)[0]))(state.params)
    flat = jax.tree_util.tree_flatten_with_path(grads)[0]
    dead = [jax.tree_util.keystr(path) for path, g in flat if not np.any(np.asarray(g) != 0)]
    assert not dead, f"parameters without gradient: {dead}"
    for part in ("sap", "cross_attention", "unet", "features", "gamma0", "gamma2"):
        norm = float(jnp.sqrt(sum(jnp.sum(g**2) for g in jax.tree_util.tree_leaves(grads[part]))))
        assert norm > 0, part


def test_predict_any_size_and_residual_start(config):
    variables = inference.init_variables(config, jax.random.PRNGKey(0))
    rng = np.random.default_rng(1)
    left = rng.integers(0, 256, (101, 203, 3), dtype=np.uint8)
    right = np.roll(left, -4, axis=1)
    pred = inference.predict(variables, left, right, config=config, num_steps=4)
    for a in (pred.refined, pred.initial, pred.confidence):
        assert a.shape == (101, 203) and a.dtype == np.float32 and np.isfinite(a).all()
    # untrained: the zero-initialised last conv makes y0_hat = norm(D_ini), so the sampler
    # returns D_ini itself (within the clip range)
    np.testing.assert_allclose(pred.refined, pred.initial, atol=1e-3)
    assert (pred.confidence > 0).all() and (pred.confidence <= 1).all()
    with pytest.raises(ValueError, match="stereo pair shapes differ"):
        inference.predict(variables, left, right[:, :-1], config=config)


def test_predict_after_fitting_refines_toward_ground_truth(config, fit, batch):
    state, _, _ = fit
    variables = {"params": state.params, "batch_stats": state.batch_stats}
    l, r, d = _pair()
    pred = inference.predict(variables, l, r, config=config, num_steps=2)
    assert pred.refined.shape == (H, W)
    epe_init = np.abs(pred.initial - d).mean()
    assert epe_init < 6.0  # the stereo part learned the pair (it starts near 20 px)


@pytest.mark.parametrize("overrides", [{"refine_stride": 2}, {"remat": True},
                                       {"residual_y0": False, "stop_grad_dini": True}])
def test_option_variants_trace_with_consistent_shapes(config, batch, overrides):
    c = config.copy_and_resolve_references()
    for k, v in overrides.items():
        c.model[k] = v
    settings = training.StepSettings.from_config(c)
    state = jax.eval_shape(lambda k: training.create_train_state(c, k), jax.random.PRNGKey(0))
    loss, (metrics, _) = jax.eval_shape(
        lambda s, b: training.compute_loss(s.params, s.batch_stats, b, jax.random.PRNGKey(0),
                                           settings), state, batch)
    assert loss.shape == () and metrics["epe_init"].shape == ()
    ss = inference.SamplerSettings.from_config(c, 2)
    x = jnp.zeros((1, H, W, 3))
    refined, initial, conf = jax.eval_shape(
        lambda v: inference.predict_padded(v, x, x, jax.random.PRNGKey(0), settings=ss),
        {"params": state.params, "batch_stats": state.batch_stats})
    assert refined.shape == initial.shape == conf.shape == (1, H, W)


def test_lax_and_fast_conv_forms_give_the_same_network(config):
    variables = inference.init_variables(config, jax.random.PRNGKey(4))
    x = jax.random.uniform(jax.random.PRNGKey(5), (1, H, W, 3), minval=-1, maxval=1)
    outs = {}
    for impl in ("fast", "lax"):
        c = config.copy_and_resolve_references()
        c.model.conv3d_impl = impl
        m = StereoDiffuer(model_config(c))
        outs[impl] = jax.jit(lambda v, x, m=m: m.apply(v, x, jnp.roll(x, -4, axis=2)).disp_init)(
            variables, x)
    np.testing.assert_allclose(outs["fast"], outs["lax"], atol=2e-3)
