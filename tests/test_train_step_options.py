"""Training-step options: what trains (train.trainable, init_from, init_fresh), what the
forward process noises (diffusion.train_noised) and the condition's extra channels."""

import functools

import jax
import pytest
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

from stereodiff_jax.train import step as step_lib
from stereodiff_jax.config import load_config, model_config
from stereodiff_jax.models.stereodiffuer import StereoDiffuer, init_model_variables

@pytest.mark.parametrize("refinement,attention", [("diffusion", "sap"), ("cnn", "se")])
def test_trainable_refinement_holds_the_stereo_part_exactly(refinement, attention,
                                                             random_smoke_batch, lean_smoke):
    # ("cnn", "se"): the refiner and an attention module in SAP's place train too (they were
    # held fixed by omission from REFINEMENT_MODULES before)
    c = lean_smoke()
    c.model.refinement = refinement
    c.model.attention = attention
    c.train.trainable = "refinement"
    c.train.warmup_steps = 0
    c.train.ema_decay = 0.99  # the next test's settings: one compiled step for both
    settings = step_lib.StepSettings.from_config(c)
    state = step_lib.create_train_state(c, jax.random.PRNGKey(0))
    batch = random_smoke_batch()
    before = jax.tree_util.tree_map(np.asarray, state.params)
    step = jax.jit(lambda s, b: step_lib.train_step(s, b, jax.random.PRNGKey(1),
                                                    settings=settings))
    # two steps: the first moves only the U-Net's zero-initialised last conv, which then
    # passes gradients to everything before it
    new, _ = step(*step(state, batch)[:1], batch)
    moved = {name: max(float(np.abs(np.asarray(a) - b).max()) for a, b in zip(
        jax.tree_util.tree_leaves(tree), jax.tree_util.tree_leaves(before[name])))
        for name, tree in new.params.items()}
    assert moved["refiner" if refinement == "cnn" else "unet"] > 0, moved
    assert moved["attention" if attention == "se" else "sap"] > 0, moved
    for name, m in moved.items():
        if name in step_lib.REFINEMENT_MODULES:
            assert m > 0, name
        else:
            assert m == 0.0, name


def test_refine_lr_scale_scales_the_refinement_modules_updates_and_nothing_else(
        random_smoke_batch, lean_smoke):
    """train.refine_lr_scale = 0.5: from one state and batch, every refinement module's update
    is half the update at 1 (Adam's is linear in the rate); every other module's scale is 1."""
    c = lean_smoke()
    c.train.warmup_steps = 0
    # the first test's settings: its compiled step (rate scale 1) is this test's first
    c.train.trainable = "refinement"
    c.train.ema_decay = 0.99
    state = step_lib.create_train_state(c, jax.random.PRNGKey(0))
    scale = step_lib._refinement_update_scale(state.params, 0.5)
    _, unflatten = ravel_pytree(state.params)
    for name, tree in unflatten(scale).items():
        for leaf in jax.tree_util.tree_leaves(tree):
            assert np.all(np.asarray(leaf) == (0.5 if name in step_lib.REFINEMENT_MODULES
                                               else 1.0)), name
    before = jax.tree_util.tree_map(np.asarray, state.params)
    batch = random_smoke_batch()
    moved = {}
    for s in (1.0, 0.5):
        c.train.refine_lr_scale = s
        settings = step_lib.StepSettings.from_config(c)
        new, _ = jax.jit(lambda st, b: step_lib.train_step(st, b, jax.random.PRNGKey(1),
                                                           settings=settings))(state, batch)
        moved[s] = jax.tree_util.tree_map(lambda a, b: np.asarray(a) - b, new.params, before)
    refined_moved = 0.0
    for name in moved[1.0]:
        half = 0.5 if name in step_lib.REFINEMENT_MODULES else 1.0
        for a, b in zip(jax.tree_util.tree_leaves(moved[0.5][name]),
                        jax.tree_util.tree_leaves(moved[1.0][name])):
            # p + u - p rounds at p's ulp: about 1e-7 of the weights here
            np.testing.assert_allclose(a, half * b, rtol=1e-3, atol=1e-6, err_msg=name)
            if half < 1:
                refined_moved = max(refined_moved, float(np.abs(b).max()))
    assert refined_moved > 1e-4  # the U-Net's last conv moved by about the rate


def test_the_initialisers_level_draws_the_default_levels_values_bit_for_bit():
    """runtime.xla_flags.INITIALISER_OPTIONS (LLVM -O2: a third of the small config's state
    initialiser compile) against XLA's default -O3, on a program of the initialisers the
    network's modules use (truncated normal through erf_inv, normal, uniform variance
    scaling; `benchmarks/compile_effort.py` compares the whole state, max diff 0). Both are
    compiled here explicitly, with the tools' kernel emitters: the suite itself compiles with
    most optimisations off and the older emitters (conftest.py), which took 86 s here at -O2
    and -O3 against 13 s."""
    from stereodiff_jax.runtime import xla_flags

    inits = [jax.nn.initializers.lecun_normal(), jax.nn.initializers.normal(0.02),
             jax.nn.initializers.variance_scaling(1.0, "fan_avg", "uniform")]
    shapes = [(3, 3, 16, 32), (3, 3, 3, 52, 16)]

    def draw(key):
        keys = jax.random.split(key, len(inits) * len(shapes))
        return [f(keys[i * len(shapes) + j], s) for i, f in enumerate(inits)
                for j, s in enumerate(shapes)]

    lowered = jax.jit(draw).lower(jax.random.PRNGKey(3))
    tools = {"xla_cpu_use_fusion_emitters": True}
    default = lowered.compile(compiler_options={**tools, "xla_backend_optimization_level": 3})
    cheap = lowered.compile(compiler_options={**tools, **xla_flags.INITIALISER_OPTIONS})
    for x, y in zip(default(jax.random.PRNGKey(3)), cheap(jax.random.PRNGKey(3))):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_the_tools_initialiser_with_its_options_traces_alone_and_nested(monkeypatch):
    """On the tools' CPU path the network's initialiser is a jit with compile options
    (INITIALISER_OPTIONS), which JAX refuses inside another trace: the restore target
    (`abstract_train_state`, its own top-level trace) and a state traced inside
    `jax.eval_shape` (the memory estimate, a checkpoint's abstract state) must both work
    and agree. The suite compiles without options (conftest.py), so they are put back here;
    shapes only, nothing compiles."""
    from conftest import MACHINERY, smoke_config_with
    from stereodiff_jax.models import stereodiffuer
    from stereodiff_jax.runtime import xla_flags

    monkeypatch.setattr(xla_flags, "initialiser_options",
                        lambda: dict(xla_flags.INITIALISER_OPTIONS))
    c = smoke_config_with(MACHINERY)
    key = jax.random.PRNGKey(0)
    alone = step_lib.abstract_train_state(c, key)
    nested = jax.eval_shape(lambda k: step_lib.create_train_state(c, k), key)
    assert jax.tree_util.tree_structure(alone) == jax.tree_util.tree_structure(nested)
    for a, b in zip(jax.tree_util.tree_leaves(alone), jax.tree_util.tree_leaves(nested)):
        assert (a.shape, a.dtype) == (b.shape, b.dtype)
    cfg = step_lib.parse_run(c).model
    top = stereodiffuer.model_initialiser(cfg, 64, 64)
    assert top is not stereodiffuer.model_initialiser(cfg, 64, 64, nested=True)
    assert top is stereodiffuer.model_initialiser(cfg, 64, 64)  # kept for the process


def test_init_from_starts_the_ema_at_the_loaded_weights(random_smoke_batch, lean_smoke):
    """train.init_from with an EMA: after a refinement-only step the EMA's stereo part is the
    loaded stereo part (up to rounding; an EMA left at the random initialisation mixed 10 % of it in
    after the first step)."""
    c = lean_smoke()
    c.train.trainable = "refinement"
    c.train.ema_decay = 0.99
    c.train.warmup_steps = 0
    settings = step_lib.StepSettings.from_config(c)
    state = step_lib.create_train_state(c, jax.random.PRNGKey(0))
    loaded = init_model_variables(model_config(c), jax.random.PRNGKey(5), 64, 128)
    state = step_lib.start_from(state, loaded)
    for a, b in zip(jax.tree_util.tree_leaves(state.ema_params),
                    jax.tree_util.tree_leaves(loaded["params"])):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    new, _ = jax.jit(lambda s, b: step_lib.train_step(s, b, jax.random.PRNGKey(1),
                                                      settings=settings))(state,
                                                                          random_smoke_batch())
    assert int(new.step) == 1
    for name, tree in new.ema_params.items():
        if name in step_lib.REFINEMENT_MODULES:
            continue
        for a, b in zip(jax.tree_util.tree_leaves(tree),
                        jax.tree_util.tree_leaves(loaded["params"][name])):
            # d e + (1 - d) p with e = p: equal up to rounding
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6, atol=1e-7,
                                       err_msg=name)


def test_init_fresh_keeps_a_new_refinement_and_loads_the_rest(random_smoke_batch, lean_smoke):
    """train.init_fresh = ("unet",): a U-Net with more condition channels (the guided cue) starts
    fresh on a loaded stereo part; the config check lets only refinement fields differ."""
    from stereodiff_jax.train.checkpoint import (REFINEMENT_FIELDS, ConfigMismatchError,
                                           check_compatible)

    old = lean_smoke()
    new = lean_smoke()
    new.model.cond_dini_guided = True  # off in the lean config: one more condition channel
    new.train.ema_decay = 0.99
    new.train.warmup_steps = 0  # (a warm-up's first learning rate is 0)
    with pytest.raises(ConfigMismatchError, match="cond_dini_guided"):
        check_compatible(old.to_dict(), new.to_dict(), "ckpt")
    check_compatible(old.to_dict(), new.to_dict(), "ckpt", REFINEMENT_FIELDS)
    other = lean_smoke()
    other.model.gamma_channels = 2 * other.model.gamma_channels
    with pytest.raises(ConfigMismatchError, match="gamma_channels"):
        check_compatible(old.to_dict(), other.to_dict(), "ckpt", REFINEMENT_FIELDS)

    loaded = init_model_variables(model_config(old), jax.random.PRNGKey(5), 64, 128)
    state = step_lib.create_train_state(new, jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match="module 'unet' has other parameter shapes"):
        step_lib.start_from(state, loaded, fresh=("sap",))
    with pytest.raises(ValueError, match="not top-level modules"):
        step_lib.start_from(state, loaded, fresh=("decoder",))
    got = step_lib.start_from(state, loaded, fresh=("unet",))
    for name in got.params:
        want = state.params[name] if name == "unet" else loaded["params"][name]
        for tree in (got.params[name], got.ema_params[name]):
            for a, b in zip(jax.tree_util.tree_leaves(tree), jax.tree_util.tree_leaves(want)):
                np.testing.assert_array_equal(np.asarray(a), np.asarray(b), err_msg=name)
    # the merged state is a state of the new config: its training step traces on it and
    # returns a state of the same structure, shapes and dtypes (what a refinement-only step
    # then moves, the test above runs)
    new.train.trainable = "refinement"
    settings = step_lib.StepSettings.from_config(new)
    after, _ = jax.eval_shape(lambda s, b: step_lib.train_step(s, b, jax.random.PRNGKey(1),
                                                               settings=settings),
                              got, random_smoke_batch())
    spec = lambda t: jax.tree_util.tree_map(lambda x: (x.shape, x.dtype), t)  # noqa: E731
    assert spec(after.params) == spec(got.params)
    assert spec(after.ema_params) == spec(got.ema_params)


def _numpy_windows(d, r):
    """[(2r + 1)^2, N, h, w]: every shift of the edge-padded d inside the window."""
    h, w = d.shape[1:]
    p = np.pad(d, ((0, 0), (r, r), (r, r)), mode="edge")
    return np.stack([p[:, a:a + h, b:b + w] for a in range(2 * r + 1) for b in range(2 * r + 1)])


@functools.lru_cache(maxsize=None)
def _smoke_condition(shapes_only=False, **model_fields):
    """(model config, outputs) of the smoke config with `model_fields` set, on a random left
    image and its copy shifted by 3 px (as ShapeDtypeStructs with `shapes_only`). The
    guided-upsampling channel (on in the recipe) is off unless asked for, so each test counts
    only the channels it names."""
    c = load_config("configs/smoke.py")
    model_fields.setdefault("cond_dini_guided", False)
    for k, v in model_fields.items():
        setattr(c.model, k, v)
    cfg = model_config(c)
    left = jax.random.uniform(jax.random.PRNGKey(2), (1, 64, 128, 3), minval=-1, maxval=1)
    forward = lambda v: StereoDiffuer(cfg).apply(v, left, jnp.roll(left, -3, axis=2))  # noqa: E731
    if shapes_only:
        return cfg, left, jax.eval_shape(
            lambda k: forward(init_model_variables(cfg, k, 64, 128)), jax.random.PRNGKey(0))
    v = init_model_variables(cfg, jax.random.PRNGKey(0), 64, 128)
    # compiled: op by op, the forward pass compiles a small program per operation
    return cfg, left, jax.jit(forward)(v)


def test_local_detail_matches_numpy_and_the_condition_carries_it_in_pixels():
    from stereodiff_jax.models.stereodiffuer import local_detail

    d = np.random.default_rng(0).normal(size=(2, 9, 11)).astype(np.float32) * 5
    got = np.asarray(local_detail(jnp.asarray(d), (1, 2)))
    assert got.shape == (2, 9, 11, 2)
    for i, r in enumerate((1, 2)):
        np.testing.assert_allclose(got[..., i], d - _numpy_windows(d, r).mean(0), atol=1e-5)
    # a 9 px spike on a flat map: the r = 1 channel holds 9 - 1 = 8 px at the spike
    spike = np.zeros((1, 5, 5), np.float32)
    spike[0, 2, 2] = 9.0
    assert float(local_detail(jnp.asarray(spike), (1,))[0, 2, 2, 0]) == pytest.approx(8.0)

    cfg, _, out = _smoke_condition(cond_dini_guided=True)  # the guided test's network
    cc = cfg.cond_channels + 3 * cfg.cond_image
    nd = len(cfg.detail_radii)
    assert cfg.cond_dini_detail and out.condition.shape[-1] == cc + nd + 1 + 1
    np.testing.assert_allclose(out.condition[-1, ..., cc:cc + nd],
                               local_detail(out.disp_init[-1], cfg.detail_radii), atol=1e-4)


def test_the_condition_carries_the_guided_upsampling_minus_the_initial_map():
    cfg, _, out = _smoke_condition(cond_dini_guided=True)
    cc = (cfg.cond_channels + 3 * cfg.cond_image
          + len(cfg.detail_radii) * cfg.cond_dini_detail)  # the channels before it
    assert out.condition.shape[-1] == cc + 1 + 1 and out.guided.shape == out.disp_init.shape
    np.testing.assert_allclose(out.condition[..., cc], out.guided - out.disp_init, atol=1e-4)
    # a rearrangement of the initial map's own values, not a new map (the unit test of
    # guided_upsample checks the values): same mean within a pixel, and not the same map
    assert float(jnp.abs(out.guided.mean() - out.disp_init.mean())) < 1.0
    assert float(jnp.abs(out.guided - out.disp_init).max()) > 1e-3
    _, _, plain = _smoke_condition(shapes_only=True)
    assert plain.guided is None and plain.condition.shape[-1] == cc + 1


def _refined_epe_of_what_is_noised(c, settings, batch, monkeypatch):
    """(refined, initial) training EPE of the smoke config with the noise removed (q_sample
    returns its y0) and the U-Net replaced by the identity (y0_hat = y): the refined map is
    then whatever the forward process was given."""
    state = step_lib.create_train_state(c, jax.random.PRNGKey(0))
    monkeypatch.setattr(step_lib.sched_lib, "q_sample", lambda sch, y0, j, eps: y0)
    monkeypatch.setattr(StereoDiffuer, "denoise", lambda self, y, j, cond: y)
    _, (m, _) = jax.jit(lambda p: step_lib.compute_loss(
        p, state.batch_stats, batch, jax.random.PRNGKey(1), settings))(state.params)
    return float(m["epe_ref_teacher_forced"]), float(m["epe_init"])


@pytest.mark.parametrize("noised", ["target", "initial"])
def test_train_noised_chooses_what_the_forward_process_noises(noised, random_smoke_batch,
                                                              monkeypatch, lean_smoke):
    # With the noise removed (q_sample returns its y0) and the U-Net replaced by the identity
    # (y0_hat = y), the refined map is whatever was noised: the ground truth ("target", the
    # paper; refined EPE 0) or the initial map ("initial"; refined EPE = the initial EPE).
    c = lean_smoke()
    c.diffusion.train_noised = noised
    c.diffusion.train_refine_scales = (2,)
    settings = step_lib.StepSettings.from_config(c)
    assert settings.noised == noised
    ref, init = _refined_epe_of_what_is_noised(c, settings, random_smoke_batch(), monkeypatch)
    if noised == "target":
        assert ref < 1e-3
    else:
        assert ref == pytest.approx(init, rel=1e-4) and ref > 1.0
    c.diffusion.train_noised = "gt"
    with pytest.raises(ValueError, match="train_noised"):
        step_lib.StepSettings.from_config(c)



def test_refine_windows_cut_the_same_place_from_every_map_and_score_on_it(random_smoke_batch,
                                                                          monkeypatch,
                                                                          lean_smoke):
    # the windows themselves, against NumPy slicing: two rows of two examples, offsets at the
    # refinement's resolution, cut at twice it
    x = jnp.arange(2 * 2 * 8 * 6 * 3, dtype=jnp.float32).reshape(4, 8, 6, 3)
    offsets = jnp.asarray([[1, 0], [0, 2]])
    got = np.asarray(step_lib._take_windows(x, offsets=offsets, size=(4, 2), stride=2, rows=2,
                                            scale=2))
    xs = np.asarray(x)
    want = np.stack([xs[i][2 * o[0]:2 * o[0] + 4, 2 * o[1]:2 * o[1] + 2]
                     for i, o in zip(range(4), [(1, 0), (0, 2)] * 2)])
    np.testing.assert_array_equal(got, want)
    o = np.asarray(step_lib._window_offsets(jax.random.PRNGKey(3), 500, (16, 64), (4, 8)))
    assert o.min() == 0 and o[:, 0].max() == 12 and o[:, 1].max() == 56
    # in the step: with the noise removed, the U-Net the identity and the target noised, the
    # refined window is the ground truth's window exactly only if the target, the condition
    # and the scored ground truth are cut at the same place
    c = lean_smoke()
    c.diffusion.train_noised = "target"
    c.diffusion.train_refine_scales = (2,)
    c.train.crop_size = (64, 64)
    c.diffusion.train_refine_window = (32, 48)
    settings = step_lib.StepSettings.from_config(c)
    assert settings.refine_window == (32, 48)
    ref, init = _refined_epe_of_what_is_noised(c, settings, random_smoke_batch(batch=2),
                                               monkeypatch)
    assert ref < 1e-3 and init > 1.0
    c.diffusion.train_refine_window = (64, 64)  # the whole crop is no window
    assert step_lib.StepSettings.from_config(c).refine_window == ()
    for bad, match in [((96, 32), "larger than train.crop_size"), ((31, 32), "multiple of"),
                       ((32,), "two positive sizes")]:
        c.diffusion.train_refine_window = bad
        with pytest.raises(ValueError, match=match):
            step_lib.StepSettings.from_config(c)
