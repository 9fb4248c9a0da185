"""bfloat16 compute (model.compute_dtype): training follows float32, predict stays close,
and what must stay float32 does (parameters, gradients, optimiser state, the sampler)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import lean_smoke_config
from stereodiff_jax import inference
from stereodiff_jax.train import step as step_lib
from stereodiff_jax.config import load_config
from stereodiff_jax.data.synthetic import SyntheticStereo

STEPS = 10
# Measured on this CPU (20 smoke steps, the same batches and keys, bfloat16 + remat against
# float32): the relative difference of a step's loss grew from 0.09 % at step 1 to at most
# 5.0 % (step 12), mean 1.2 %; the bounds leave room for other backends' rounding. The test
# trains the lean smoke config (conftest.LEAN: one scale, no guided cue, XLA's 3-D
# convolutions; half the compile) with the U-Net's two levels at one width on 64 x 64 crops
# for 10 steps: at most 3.1 %, mean 0.6 %.
LOSS_MAX_REL = 0.10
LOSS_MEAN_REL = 0.03


def _config(dtype, lean=False):
    """The smoke config (`lean`: conftest.lean_smoke_config); "bfloat16" is gpu_check's
    24 GB setting (bfloat16 + remat; remat changes memory, not the arithmetic)."""
    c = lean_smoke_config() if lean else load_config("configs/smoke.py")
    if lean:  # the U-Net's second level at the first one's width: a fifth less compile
        c.model.unet_mults = (1, 1)
    c.model.compute_dtype = dtype
    c.model.remat = dtype == "bfloat16"
    c.train.num_steps = STEPS
    return c


def _batches(n):
    """n synthetic pairs, 64 x 64 crops (the right half of a 64 x 128 pair, so every left
    pixel's match is in view up to 64 px)."""
    src = SyntheticStereo(size=n, height=64, width=128, max_disp=64, seed=3)
    out = []
    for i in range(n):
        s = {k: src[i][k][:, 64:] for k in ("left", "right", "disp")}
        out.append({"left": s["left"][None], "right": s["right"][None],
                    "disp": s["disp"][None].astype(np.float32),
                    "valid": np.isfinite(s["disp"])[None] & (s["disp"][None] > 0)})
    return out


def _curve(dtype):
    """STEPS steps of the lean config in `dtype` on the same batches and keys: (losses, state).
    The initialiser ignores compute dtype and remat, so both curves start from the same
    values and the second one reuses the first one's initialiser (traced and compiled once)."""
    c = _config(dtype, lean=True)
    settings = step_lib.StepSettings.from_config(c)
    state = step_lib.create_train_state(c, jax.random.PRNGKey(0))
    step = step_lib.jit_train_step(settings)
    losses = []
    for b in _batches(STEPS):
        state, m = step(state, b, jax.random.PRNGKey(1))
        losses.append(float(m["loss"]))
    return np.asarray(losses), state


# One fixture per curve: each compiles one training step.
@pytest.fixture(scope="module")
def bfloat16_curve():
    return _curve("bfloat16")


@pytest.fixture(scope="module")
def float32_curve():
    return _curve("float32")


def test_bfloat16_keeps_parameters_and_optimiser_state_float32(bfloat16_curve):
    _, state = bfloat16_curve
    leaves = jax.tree_util.tree_leaves((state.params, state.opt_state, state.ema_params))
    floats = [x for x in leaves if jnp.issubdtype(x.dtype, jnp.floating)]
    assert floats and all(x.dtype == jnp.float32 for x in floats)


def test_bfloat16_training_follows_the_float32_loss_curve(bfloat16_curve, float32_curve):
    bf16, _ = bfloat16_curve
    f32, _ = float32_curve
    assert np.all(np.isfinite(bf16))
    rel = np.abs(bf16 - f32) / np.abs(f32)
    print("relative loss differences", np.round(rel, 4).tolist(), "max", rel.max(), "mean", rel.mean())
    assert rel.max() < LOSS_MAX_REL, rel
    assert rel.mean() < LOSS_MEAN_REL, rel
    # and it learns: the loss falls over the steps as float32's does
    assert bf16[-5:].mean() < bf16[:5].mean()


def test_one_initialiser_for_every_compute_dtype_and_remat():
    """The variables do not depend on the compute dtype or remat (the initialiser's StableHLO
    of the smoke, small and default configs is the same with either: one-off check), so every
    such setting gets the one initialiser, traced and compiled once."""
    from stereodiff_jax.config import model_config
    from stereodiff_jax.models.stereodiffuer import model_initialiser

    inits = {model_initialiser(model_config(_config(dtype)), 64, 64, 1)
             for dtype in ("float32", "bfloat16")}
    c = _config("float32")
    c.model.remat, c.model.remat_policy = True, "dots"
    inits.add(model_initialiser(model_config(c), 64, 64, 1))
    assert len(inits) == 1


def test_bfloat16_runs_convolutions_in_bfloat16_and_the_sampler_in_float32():
    c = _config("bfloat16")
    settings = inference.SamplerSettings.from_config(c, 4)
    variables = jax.eval_shape(lambda k: inference.init_variables(c, k), jax.random.PRNGKey(0))
    x = jax.ShapeDtypeStruct((1, 64, 128, 3), jnp.float32)
    keys = jax.ShapeDtypeStruct((1, 2), jnp.uint32)
    jaxpr = jax.make_jaxpr(lambda v, l, r, k: inference.predict_padded(
        v, l, r, k, settings=settings))(variables, x, x, keys)
    convs = [e for e in jaxpr.eqns if e.primitive.name == "conv_general_dilated"]
    assert convs and all(e.outvars[0].aval.dtype == jnp.bfloat16 for e in convs[:5])
    scans = [e for e in jaxpr.eqns if e.primitive.name == "scan"]
    assert len(scans) == 1
    carry = scans[0].outvars[: scans[0].params["num_carry"]]
    assert carry and all(v.aval.dtype == jnp.float32 for v in carry)
    outs = jax.eval_shape(lambda v, l, r, k: inference.predict_padded(
        v, l, r, k, settings=settings), variables, x, x, keys)
    assert all(o.dtype == jnp.float32 for o in outs)


# predict of the shipped weights on the bundled Motorcycle pair (quarter size, 185 x 125),
# bfloat16 vs float32. Measured on this CPU: mean |bf16 - f32| 0.021 px, EPE 2.509 vs
# 2.514 px (the weights shipped since 2026-12-17; the earlier ones: 0.027 px, 2.080 vs 2.061).
PREDICT_MEAN_ABS_PX = 0.15
PREDICT_EPE_DELTA_PX = 0.1


def test_bfloat16_predict_stays_close_to_float32_on_the_bundled_pair():
    import cv2

    from stereodiff_jax.data.datasets import BundledMiddlebury
    from stereodiff_jax.train.checkpoint import restore_variables

    variables, config = restore_variables("weights/small_synthetic")
    s = BundledMiddlebury()[0]
    quarter = lambda a: cv2.resize(a, (a.shape[1] // 4, a.shape[0] // 4),  # noqa: E731
                                   interpolation=cv2.INTER_AREA)
    left, right = quarter(s["left"]), quarter(s["right"])
    gt = cv2.resize(s["disp"], (left.shape[1], left.shape[0]),
                    interpolation=cv2.INTER_NEAREST) / 4.0
    maps = {}
    for dtype in ("float32", "bfloat16"):
        c = config.copy_and_resolve_references()
        c.model.compute_dtype = dtype
        maps[dtype] = inference.predict(variables, left, right, config=c, num_steps=4).refined
    valid = np.isfinite(gt) & (gt > 0)
    epe = {k: float(np.abs(v - gt)[valid].mean()) for k, v in maps.items()}
    diff = float(np.abs(maps["bfloat16"] - maps["float32"]).mean())
    print("predict bf16 vs f32: mean abs", diff, "EPE", epe)
    assert diff < PREDICT_MEAN_ABS_PX, (diff, epe)
    assert abs(epe["bfloat16"] - epe["float32"]) < PREDICT_EPE_DELTA_PX, epe
