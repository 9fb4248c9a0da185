"""The whole network on the smoke config: outputs, gradient flow, over-fitting, predict."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from stereodiff_jax import inference
from stereodiff_jax.train import step as step_lib
from stereodiff_jax.config import load_config, model_config
from stereodiff_jax.models.regression import denormalize_disparity, normalize_disparity
from stereodiff_jax.models.stereodiffuer import (
    StereoDiffuer,
    StereoOutputs,
    abstract_variables,
)

# 64 x 64, the smallest size the smoke config takes: the fixture's 28 steps run in 5.6 s
# against 11.8 s at 64 x 128 (one-off script, nothing else running).
H, W = 64, 64


def _pair(seed=0, shift=8):
    """A random texture and its copy shifted left: disparity `shift` except a box at 2 shift."""
    rng = np.random.default_rng(seed)
    tex = rng.integers(0, 256, (H, W + 4 * shift, 3)).astype(np.uint8)
    disp = np.full((H, W), float(shift), np.float32)
    left = tex[:, :W].copy()
    right = tex[:, shift : shift + W].copy()  # right(x) = left(x + shift)
    # a foreground box at twice the disparity, pasted consistently into both views
    box = rng.integers(0, 256, (24, 24, 3)).astype(np.uint8)
    left[20:44, 28:52] = box
    right[20:44, 28 - 2 * shift : 52 - 2 * shift] = box
    disp[20:44, 28:52] = 2.0 * shift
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
    """FIT_STEPS Adam steps on one fixed pair through a step that may be traced only once:
    (state, losses, last metrics, the parameters before and after step MOVED_STEP on the
    host)."""
    config = config.copy_and_resolve_references()
    config.train.num_steps = FIT_STEPS  # the cosine schedule spans the fixture's steps
    settings = step_lib.StepSettings.from_config(config)
    state = step_lib.create_train_state(config, jax.random.PRNGKey(0))

    def step_fn(state, batch, key):
        return step_lib.train_step(state, batch, key, settings=settings)

    step = jax.jit(chex.assert_max_traces(step_fn, n=1), donate_argnums=(0,))
    losses, around = [], []
    key = jax.random.PRNGKey(1)
    for i in range(FIT_STEPS):
        if i in (MOVED_STEP, MOVED_STEP + 1):  # (the step donates its input's buffers)
            around.append(jax.tree_util.tree_map(np.asarray, state.params))
        state, m = step(state, batch, key)
        losses.append(float(m["loss"]))
    return state, losses, m, tuple(around)


FIT_STEPS = 28
MOVED_STEP = 14  # mid-schedule: the learning rate is far from its final value


def test_outputs_have_one_structure_and_the_documented_shapes(config):
    cfg = model_config(config)
    model = StereoDiffuer(cfg)
    x = jnp.zeros((2, H, W, 3))
    variables = abstract_variables(cfg, H, W, batch=2)  # shapes only: nothing compiles
    ev = jax.eval_shape(lambda v: model.apply(v, x, x, train=False), variables)
    tr, _ = jax.eval_shape(lambda v: model.apply(v, x, x, train=True, mutable=["batch_stats"]),
                           variables)
    assert isinstance(ev, StereoOutputs)
    assert jax.tree_util.tree_structure(ev) == jax.tree_util.tree_structure(tr)
    assert ev.disp_init.shape == (3, 2, H, W)
    assert [c.shape for c in ev.confidence] == [(2, 4, 4), (2, 8, 8), (2, 16, 16)]
    assert ev.condition.shape == (3, 2, H, W, cfg.cond_channels + 3 * cfg.cond_image
                                  + len(cfg.detail_radii) * cfg.cond_dini_detail
                                  + cfg.cond_dini_guided + 1)
    assert ev.saliency.shape == (2, H // 4, W // 4, cfg.channels[3])
    assert ev.guided.shape == ev.disp_init.shape if cfg.cond_dini_guided else ev.guided is None
    with pytest.raises(ValueError, match="multiple of 64"):
        jax.eval_shape(lambda v: model.apply(v, x[:, :60], x[:, :60]), variables)


def test_overfits_a_fixed_batch_and_compiles_once(fit):
    _, losses, m, _ = fit
    assert np.all(np.isfinite(losses))
    # loss at the last step at least 5x below the first (measured: 37.4 -> 2.69, 14x, and
    # epe_init 0.89 px on the 64 x 64 pair)
    print(f"loss {losses[0]:.4f} -> {losses[-1]:.4f}, epe_init {float(m['epe_init']):.3f} px")
    assert losses[-1] * 5 <= losses[0], losses
    assert float(m["epe_init"]) < 4.0


def test_gradient_reaches_every_parameter(fit):
    # At initialisation the zero-initialised last U-Net conv blocks the refinement's gradient
    # by design (residual parameterisation); after a few steps every parameter must get one.
    # Adam moves a parameter only where its first moment is non-zero, i.e. where some step
    # gave it a gradient: every parameter must move in the fixture's step MOVED_STEP.
    _, _, _, (before, after) = fit
    flat = jax.tree_util.tree_flatten_with_path(before)[0]
    moved = jax.tree_util.tree_leaves(after)
    dead = [jax.tree_util.keystr(path) for (path, b), a in zip(flat, moved)
            if not np.any(a != b)]
    assert not dead, f"parameters without gradient: {dead}"
    for part in ("sap", "cross_attention", "unet", "features", "gamma0", "gamma2"):
        change = sum(float(np.abs(a - b).sum()) for a, b in zip(
            jax.tree_util.tree_leaves(after[part]), jax.tree_util.tree_leaves(before[part])))
        assert change > 0, part


def test_predict_any_size_and_residual_start(config):
    variables = inference.init_variables(config, jax.random.PRNGKey(0))
    rng = np.random.default_rng(1)
    # odd sizes, padded to the H x W of the fitted model's predict: one program for both
    left = rng.integers(0, 256, (41, 53, 3), dtype=np.uint8)
    right = np.roll(left, -4, axis=1)
    pred = inference.predict(variables, left, right, config=config, num_steps=4)
    for a in (pred.refined, pred.initial, pred.confidence):
        assert a.shape == (41, 53) and a.dtype == np.float32 and np.isfinite(a).all()
    # untrained: the zero-initialised last conv makes y0_hat = norm(D_ini), so the sampler
    # returns D_ini itself (within the clip range)
    np.testing.assert_allclose(pred.refined, pred.initial, atol=1e-3)
    assert (pred.confidence > 0).all() and (pred.confidence <= 1).all()
    with pytest.raises(ValueError, match="stereo pair shapes differ"):
        inference.predict(variables, left, right[:, :-1], config=config)
    # the compiled program's memory estimate is checked before it runs (same program, cached)
    with pytest.raises(inference.InputTooLargeError,
                       match=r"a 53 x 41 pair \(padded 64 x 64\) needs about .* over the "
                             r"budget of 0\.0 MiB"):
        inference.predict(variables, left, right, config=config, num_steps=4, memory_budget=1)


def test_k_samples_one_program_one_stereo_pass(config, fit, monkeypatch):
    """K samplers share one stereo pass and one scan; equal seeds give zero spread; K = 1
    is the single prediction bit for bit."""
    from stereodiff_jax.models import stereodiffuer

    state, _, _, _ = fit
    variables = {"params": state.params, "batch_stats": state.batch_stats}
    l, r, _ = _pair()
    one = inference.predict(variables, l, r, config=config, num_steps=2)
    np.testing.assert_array_equal(one.samples_std, 0.0)
    n0 = len(inference._compiled)
    k4 = inference.predict(variables, l, r, config=config, num_steps=2, num_samples=4)
    again = inference.predict(variables, l, r, config=config, num_steps=2, num_samples=4)
    assert len(inference._compiled) == n0 + 1  # one program for K = 4, compiled once
    inference.predict(variables, l, r, config=config, num_steps=5, num_samples=4)
    assert len(inference._compiled) == n0 + 1  # the step count is data: the same program
    np.testing.assert_array_equal(k4.refined, again.refined)
    sd = k4.samples_std
    assert sd.shape == (H, W) and np.isfinite(sd).all() and (sd >= 0).all()
    print(f"K = 4 spread: max {sd.max():.4f} px")
    assert sd.max() > 1e-3  # the fitted U-Net listens to its start noise
    key = jax.random.PRNGKey(int(config.diffusion.eval_seed))
    same = inference.predict(variables, l, r, config=config, num_steps=2,
                             keys=jnp.stack([key] * 4))  # K = 4's program again
    np.testing.assert_allclose(same.samples_std, 0.0, atol=1e-5)
    np.testing.assert_allclose(same.refined, one.refined, atol=1e-5)
    np.testing.assert_array_equal(k4.initial, one.initial)

    calls = []
    real = stereodiffuer.combined_volume
    monkeypatch.setattr(stereodiffuer, "combined_volume",
                        lambda *a, **k: calls.append(1) or real(*a, **k))
    ss = inference.SamplerSettings.from_config(config, 2)
    x = jnp.zeros((1, H, W, 3))
    counts = {}
    for K in (1, 5):
        calls.clear()
        jaxpr = jax.make_jaxpr(lambda v: inference.predict_padded(
            v, x, x, inference.sample_keys(key, K), settings=ss))(variables)
        counts[K] = (len(calls), str(jaxpr).count(" scan["))
    assert counts[1] == counts[5] and counts[1][0] > 0 and counts[1][1] == 1


@pytest.mark.parametrize("image, message", [
    (np.zeros((8, 8, 3), np.float32) + 0.5, r"dtype float32 with values in \[0\.5, 0\.5\]: scale"),
    (np.zeros((8, 8, 3), np.uint16), r"dtype uint16 .*to_rgb_uint8"),
    (np.full((8, 8, 3), np.nan, np.float32), r"192 NaN or infinite values"),
    (np.zeros((8, 8), np.uint8), r"got shape \(8, 8\) \(.*expands grey"),
    (np.zeros((8, 8, 4), np.uint8), r"got shape \(8, 8, 4\) \(.*drops alpha"),
    (np.zeros((3, 8, 8, 3), np.uint8), r"got shape \(3, 8, 8, 3\)$"),
])
def test_predict_refuses_arrays_that_are_not_rgb_uint8(image, message):
    with pytest.raises(ValueError, match="left image must be RGB uint8|left image has") as e:
        inference.prepare_pair(image, image)
    assert __import__("re").search(message, str(e.value)), str(e.value)


def test_predict_after_fitting_refines_toward_ground_truth(config, fit, batch):
    state, _, _, _ = fit
    variables = {"params": state.params, "batch_stats": state.batch_stats}
    l, r, d = _pair()
    pred = inference.predict(variables, l, r, config=config, num_steps=2)
    assert pred.refined.shape == (H, W)
    epe_init = np.abs(pred.initial - d).mean()
    print(f"predict after fitting: initial EPE {epe_init:.3f} px")
    assert epe_init < 6.0  # the stereo part learned the pair (measured: 0.89 px)


@pytest.mark.parametrize("overrides", [{"refine_stride": 2}, {"remat": True},
                                       {"residual_y0": False},
                                       {"norm": "batch", "cond_norm": "none"},
                                       {"condition": "dini_only"}])
def test_option_variants_trace_with_consistent_shapes(config, batch, overrides):
    c = config.copy_and_resolve_references()
    for k, v in overrides.items():
        c.model[k] = v
    settings = step_lib.StepSettings.from_config(c)
    state = jax.eval_shape(lambda k: step_lib.create_train_state(c, k), jax.random.PRNGKey(0))
    loss, (metrics, _) = jax.eval_shape(
        lambda s, b: step_lib.compute_loss(s.params, s.batch_stats, b, jax.random.PRNGKey(0),
                                           settings), state, batch)
    assert loss.shape == () and metrics["epe_init"].shape == ()
    if overrides.get("condition") == "dini_only":  # no SAP, no cross-attention
        assert not {"sap", "cross_attention"} & set(state.params)
        assert {"sap", "cross_attention"} <= set(
            jax.eval_shape(lambda k: step_lib.create_train_state(config, k),
                           jax.random.PRNGKey(0)).params)
    ss = inference.SamplerSettings.from_config(c, 2)
    x = jnp.zeros((1, H, W, 3))
    refined, initial, conf, spread = jax.eval_shape(
        lambda v: inference.predict_padded(v, x, x, inference.sample_keys(
            jax.random.PRNGKey(0), 3), settings=ss),
        {"params": state.params, "batch_stats": state.batch_stats})
    assert refined.shape == initial.shape == conf.shape == spread.shape == (1, H, W)


def _convs_3d(jaxpr):
    """The window strides of every 3-D convolution in a jaxpr, sub-programs included."""
    found = []
    for e in jaxpr.eqns:
        if e.primitive.name == "conv_general_dilated" and e.invars[0].aval.ndim == 5:
            found.append(tuple(e.params["window_strides"]))
        for p in e.params.values():
            for sub in (p if isinstance(p, (tuple, list)) else (p,)):
                inner = getattr(sub, "jaxpr", None)
                if inner is not None:
                    found += _convs_3d(getattr(inner, "jaxpr", inner))
    return found


def test_conv3d_impl_reaches_every_3d_convolution(config):
    """The switch is wired through the network: with "lax" every 3 x 3 x 3 kernel of the
    regularisation is one of XLA's 3-D convolutions; with "fast" only the stride-2 ones are
    (the hybrid form's forward). That the forms compute the same function, values and
    gradients, is test_layers.py's: a network-level equality could not catch a module that
    ignored the switch. Traced on shapes only."""
    variables = abstract_variables(model_config(config), H, W)
    x = jax.ShapeDtypeStruct((1, H, W, 3), jnp.float32)
    convs = {}
    for impl in ("fast", "lax"):
        c = config.copy_and_resolve_references()
        c.model.conv3d_impl = impl
        m = StereoDiffuer(model_config(c))
        jaxpr = jax.make_jaxpr(lambda v, a, b, m=m: m.apply(v, a, b).disp_init)(variables, x, x)
        convs[impl] = _convs_3d(jaxpr.jaxpr)
    kernels = sum(v.shape[:3] == (3, 3, 3) for k in variables["params"] if k.startswith("gamma")
                  for v in jax.tree_util.tree_leaves(variables["params"][k]) if v.ndim == 5)
    assert len(convs["lax"]) == kernels, (len(convs["lax"]), kernels)
    stride2 = [s for s in convs["lax"] if s == (2, 2, 2)]
    assert stride2 and convs["fast"] == stride2, convs["fast"]


def _denoiser(config, variables, batch):
    cfg = model_config(config)
    model = StereoDiffuer(cfg)
    left = step_lib.normalize_images(batch["left"])
    right = step_lib.normalize_images(batch["right"])
    cond = jax.jit(lambda v: model.apply(v, left, right).condition[-1])(variables)

    @jax.jit
    def f(y, j, c):  # the denoiser's output in px
        y0 = model.apply(variables, y, jnp.full((1,), j, jnp.int32), c,
                         method=StereoDiffuer.denoise)
        return denormalize_disparity(y0, cfg.max_disp)

    gt_n = normalize_disparity(jnp.asarray(batch["disp"]), cfg.max_disp)
    return f, cond, gt_n


def test_refinement_listens_to_y_and_to_the_condition_after_fitting(config, fit, batch):
    """A failure seen before: y and C' did not reach the U-Net's output. After the fixture's
    FIT_STEPS steps, at j = 0 (where training's y is the target itself) the output must follow y,
    and at j = 800 (y mostly noise) it must depend on C'."""
    state, _, _, _ = fit
    f, cond, gt_n = _denoiser(config, {"params": state.params, "batch_stats": state.batch_stats},
                              batch)
    zeros = jnp.zeros_like(gt_n)
    moved = float(jnp.mean(jnp.abs(f(gt_n, 0, cond) - f(zeros, 0, cond))))
    noise = jax.random.normal(jax.random.PRNGKey(0), gt_n.shape)
    no_cprime = cond.at[..., :-1].set(0.0)
    dep = float(jnp.mean(jnp.abs(f(noise, 800, cond) - f(noise, 800, no_cprime))))
    print(f"output moved by y: {moved:.4f} px, by C': {dep:.4f} px")
    assert moved > SENSITIVITY_Y_PX, moved
    assert dep > DEPENDENCE_C_PX, dep


# The failure this guards against moved the output by 4.5e-5 px between y = 0 and y = the
# target. Measured after the fixture (64 x 64 pair): 0.040 px by y, 0.70 px by C'; on the
# 64 x 128 pair used before, 0.022 px by y.
SENSITIVITY_Y_PX = 0.01
DEPENDENCE_C_PX = 0.01


def _condition_stats(config, variables, left, right):
    model = StereoDiffuer(model_config(config))
    out = jax.jit(lambda v: model.apply(v, left, right))(variables)
    cp = np.asarray(out.condition[-1, ..., :-1]).reshape(-1, out.condition.shape[-1] - 1)
    return float(np.median(cp.std(0))), float(np.abs(cp).max())


@pytest.mark.parametrize("scale_by_n,cond_norm,unit_order", [(False, "layer", True),
                                                             (True, "none", False)])
def test_condition_is_unit_order_at_init_on_a_real_pair(config, scale_by_n, cond_norm,
                                                        unit_order):
    """C' next to y in [-1, 1]: at initialisation on the real Motorcycle pair (a 64 x 128
    crop of the quarter-size images, the tests' crop size) every channel is O(1) with the
    defaults, and the old SSB x N setting is caught by the same bounds. Measured: median
    channel std 0.59 and max |C'| 25.3 with the defaults, 2.8 and 59 with SSB x N (0.56 / 24.4
    and 10.0 / 701 on a 128 x 256 crop of the half-size images: N grows with the image)."""
    import cv2
    import skimage.data

    l, r, _ = skimage.data.stereo_motorcycle()
    crop = lambda a: cv2.resize(a, (a.shape[1] // 4, a.shape[0] // 4),  # noqa: E731
                                interpolation=cv2.INTER_AREA)[30:94, 20:148]
    left = step_lib.normalize_images(jnp.asarray(crop(l)[None]))
    right = step_lib.normalize_images(jnp.asarray(crop(r)[None]))
    c = config.copy_and_resolve_references()
    c.model.sap_scale_by_n, c.model.cond_norm = scale_by_n, cond_norm
    # The smoke config's initialiser (one program, shared with the predict test above) serves
    # both: N has no parameters, and without the LayerNorm its parameters are left out. Flax
    # draws each module's parameters from a stream of its own path, so these are the values a
    # fresh initialisation of `c` gives (median std 2.8 and max 59 either way).
    variables = inference.init_variables(config, jax.random.PRNGKey(0))
    if cond_norm == "none":
        variables = {**variables, "params": {k: v for k, v in variables["params"].items()
                                             if k != "cond_norm"}}
    med_std, max_abs = _condition_stats(c, variables, left, right)
    print(f"C' median channel std {med_std:.3f}, max |C'| {max_abs:.2f}")
    ok = 0.05 < med_std < 5.0 and max_abs < 30.0
    assert ok == unit_order, (med_std, max_abs)
