"""The fine stage (models/fine_stage.py): its sampling and correlation against closed forms,
its start as the identity, and the fresh module's learning-rate scale."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from stereodiff_jax.models.fine_stage import FineStage, fine_offsets, local_correlation, sample_row
from stereodiff_jax.models.stereodiffuer import ModelConfig
from stereodiff_jax.train.step import flat_params, scale_module_updates


def test_offsets_span_the_radius_by_the_step():
    np.testing.assert_allclose(fine_offsets(2.0, 0.5), [-2, -1.5, -1, -0.5, 0, 0.5, 1, 1.5, 2])
    with pytest.raises(ValueError, match="fine_step"):
        ModelConfig(fine_stage=True, fine_radius=0.25, fine_step=0.5)


def test_row_sampling_is_linear_and_zero_outside():
    w = 10
    # two channels linear in the column: linear interpolation is exact on them
    cols = np.arange(w, dtype=np.float32)
    feat = jnp.asarray(np.stack([cols, 3 * cols + 1], -1)[None, None])  # [1, 1, w, 2]
    x = jnp.asarray([[[0.0, 2.25, 8.5, 9.0, -0.5, 9.5, 4.75, 1.0, 0.0, 3.0]]])
    v, valid = sample_row(feat, x)
    inside = np.array([1, 1, 1, 1, 0, 0, 1, 1, 1, 1], bool)
    np.testing.assert_array_equal(np.asarray(valid[0, 0]), inside)
    xs = np.asarray(x[0, 0])
    np.testing.assert_allclose(np.asarray(v[0, 0, :, 0]), np.where(inside, xs, 0), atol=1e-6)
    np.testing.assert_allclose(np.asarray(v[0, 0, :, 1]), np.where(inside, 3 * xs + 1, 0),
                               atol=1e-5)


def test_correlation_peaks_at_the_true_disparity():
    # right(x - d) = left(x) for d = 3 px: at the true map the offset-0 channel is the
    # cosine of a feature with itself (1) wherever x - d is inside the image
    rng = np.random.default_rng(0)
    fl = rng.normal(size=(1, 4, 16, 8)).astype(np.float32)
    fr = np.zeros_like(fl)
    fr[:, :, :13] = fl[:, :, 3:]
    offsets = fine_offsets(2.0, 1.0)
    for d0 in (3.0, 2.0):  # the true map, and one a pixel low (the peak moves to o = +1)
        corr = np.asarray(local_correlation(jnp.asarray(fl), jnp.asarray(fr),
                                            jnp.full((1, 4, 16), d0), offsets))
        peak = 2 + int(3.0 - d0)
        inner = corr[:, :, 5:]  # x - d - o inside the image for every offset
        np.testing.assert_allclose(inner[..., peak], 1.0, atol=1e-5)
        assert (np.delete(inner, peak, axis=-1) < 0.99).all()
    corr = np.asarray(local_correlation(jnp.asarray(fl), jnp.asarray(fr),
                                        jnp.full((1, 4, 16), 3.0), offsets))
    np.testing.assert_array_equal(corr[:, :, :1], 0.0)  # x - 3 - o < 0 for every o: no sample


def test_stage_starts_as_the_identity_and_then_reads_the_views():
    rng = np.random.default_rng(1)
    fl = jnp.asarray(rng.normal(size=(1, 8, 16, 4)), jnp.float32)
    fr = jnp.roll(fl, -2, axis=2)
    d = jnp.full((1, 8, 16), 2.0)
    stage = FineStage(radius=1.0, step=0.5, channels=8)
    v = stage.init(jax.random.PRNGKey(0), d, fl, fr)
    np.testing.assert_array_equal(np.asarray(stage.apply(v, d, fl, fr)), 0.0)
    p = jax.tree_util.tree_map(lambda x: x, v["params"])
    p["out"]["kernel"] = jnp.asarray(rng.normal(0, 0.1, p["out"]["kernel"].shape), jnp.float32)
    a = stage.apply({"params": p}, d, fl, fr)
    b = stage.apply({"params": p}, d, fl, jnp.roll(fr, 1, axis=2))
    assert float(jnp.abs(a).mean()) > 0 and float(jnp.abs(a - b).mean()) > 1e-3


def test_fresh_modules_take_the_scaled_update():
    params = {"fine": {"k": jnp.ones((2, 3))}, "unet": {"b": jnp.ones((4,)), "k": jnp.ones((1,))}}
    updates = jnp.arange(1, 12, dtype=jnp.float32)
    got = scale_module_updates(updates, params, ("fine",), 10.0)
    want = flat_params({"fine": {"k": 10 * jnp.ones((2, 3))},
                        "unet": {"b": jnp.ones((4,)), "k": jnp.ones((1,))}}) * updates
    np.testing.assert_array_equal(np.asarray(got), np.asarray(want))


def test_weights_without_the_stage_may_start_it_fresh():
    from stereodiff_jax.config import load_config
    from stereodiff_jax.train.checkpoint import FINE_STAGE_FIELDS, config_differences
    from stereodiff_jax.train.step import StepSettings

    saved = load_config("configs/smoke.py")
    c = load_config("configs/smoke.py")
    c.model.fine_stage, c.model.fine_channels = True, 16
    diffs = config_differences(saved.to_dict(), c.to_dict())
    assert sorted(d.split(":")[0] for d in diffs) == ["model.fine_channels", "model.fine_stage"]
    assert config_differences(saved.to_dict(), c.to_dict(), FINE_STAGE_FIELDS) == []
    c.train.fresh_lr_scale = 10.0
    with pytest.raises(ValueError, match="init_fresh, which names none"):
        StepSettings.from_config(c)
