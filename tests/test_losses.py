import jax.numpy as jnp
import numpy as np
import optax
import pytest
from configs import default

from stereodiff_jax.train import step as step_lib
from stereodiff_jax.train.losses import masked_mse, stereodiffuer_loss, training_valid_mask


def test_valid_mask_excludes_zero_max_and_nonfinite():
    gt = jnp.array([[0.0, 5.0, 192.0, 191.9, jnp.inf, jnp.nan]])
    np.testing.assert_array_equal(training_valid_mask(gt, 192), [[0, 1, 0, 1, 0, 0]])


def test_loss_hand_computed():
    gt = jnp.array([[[10.0, 20.0, 0.0]]])  # [B=1, H=1, W=3]; the last pixel is invalid
    valid = training_valid_mask(gt, 192)
    init = jnp.stack([gt + 1.0, gt + 2.0, gt + 3.0])  # errors 1, 2, 3 px -> MSE 1, 4, 9
    init = init.at[:, 0, 0, 2].set(1000.0)  # garbage on the invalid pixel is ignored
    ref = jnp.stack([gt, gt, gt + 0.5])  # MSE 0, 0, 0.25
    loss, terms = stereodiffuer_loss(init, ref, gt, valid)
    # 0.5 (1 + 0) + 0.7 (4 + 0) + 1.0 (9 + 0.25) = 0.5 + 2.8 + 9.25 = 12.55
    assert float(loss) == pytest.approx(12.55, rel=1e-6)
    assert float(terms["init_1"]) == pytest.approx(4.0)
    # only the finest refined: 0.5 + 2.8 + 9 + 0.25
    loss2, terms2 = stereodiffuer_loss(init, ref[2:], gt, valid, refine_scales=(2,))
    assert float(loss2) == pytest.approx(12.55) and "ref_0" not in terms2
    assert float(masked_mse(gt, gt, jnp.zeros_like(valid))) == 0.0


def test_paper_learning_rate_schedule():
    c = default.get_config()
    lr = step_lib.learning_rate_schedule(c)
    spe = c.train.steps_per_epoch
    assert float(lr(0)) == pytest.approx(1e-3)
    assert float(lr(14 * spe - 1)) == pytest.approx(1e-3)
    assert float(lr(14 * spe)) == pytest.approx(5e-4)
    assert float(lr(16 * spe)) == pytest.approx(2.5e-4)
    assert float(lr(18 * spe)) == pytest.approx(1.25e-4)
    assert isinstance(step_lib.make_optimizer(c), optax.GradientTransformation)


def test_stage_configs_follow_the_paper_recipe():
    from configs import kitti2012, kitti2015, kitti_mix, sceneflow

    sf = sceneflow.get_config()
    assert sf.train.num_steps == 20 * sf.train.steps_per_epoch
    assert tuple(sf.train.lr_boundaries_epochs) == (14, 16, 18) and sf.train.lr_decay == 0.5
    for mod, epochs in ((kitti_mix, 300), (kitti2015, 500), (kitti2012, 500)):
        c = mod.get_config()
        assert c.train.num_steps == epochs * c.train.steps_per_epoch
        lr = step_lib.learning_rate_schedule(c)
        b = 200 * c.train.steps_per_epoch
        assert float(lr(b - 1)) == pytest.approx(1e-3) and float(lr(b)) == pytest.approx(1e-4)
        assert c.train.batch_size == 6 and tuple(c.train.crop_size) == (256, 512)
        assert c.model.max_disp == 192


def test_smooth_l1_hand_computed():
    from stereodiff_jax.train.losses import masked_loss

    gt = jnp.array([[10.0, 10.0, 10.0, 0.0]])
    pred = jnp.array([[10.5, 12.0, 6.0, 99.0]])  # errors 0.5, 2, -4; the last is invalid
    valid = gt > 0
    # 0.5 * 0.25 = 0.125; 2 - 0.5 = 1.5; 4 - 0.5 = 3.5 -> mean 5.125 / 3
    assert float(masked_loss(pred, gt, valid, "smooth_l1")) == pytest.approx(5.125 / 3)
    assert float(masked_loss(pred, gt, valid, "mse")) == pytest.approx((0.25 + 4 + 16) / 3)
    with pytest.raises(ValueError, match="smooth_l1"):
        masked_loss(pred, gt, valid, "l3")


def test_cosine_schedule_with_warmup():
    from configs import small

    c = small.get_config()
    lr = step_lib.learning_rate_schedule(c)
    t = c.train
    assert float(lr(0)) == 0.0
    assert float(lr(t.warmup_steps // 2)) == pytest.approx(t.learning_rate / 2, rel=1e-5)
    assert float(lr(t.warmup_steps)) == pytest.approx(t.learning_rate, rel=1e-6)
    # half-way through the decay: (1 + cos(pi / 2)) / 2 = 0.5 of the way to the end value
    mid = t.warmup_steps + (t.num_steps - t.warmup_steps) // 2
    end = t.learning_rate * t.lr_final_fraction
    assert float(lr(mid)) == pytest.approx(end + 0.5 * (t.learning_rate - end), rel=1e-3)
    assert float(lr(t.num_steps)) == pytest.approx(end, rel=1e-5)
    c.train.warmup_steps = t.num_steps
    with pytest.raises(ValueError, match="warmup_steps"):
        step_lib.learning_rate_schedule(c)
    c.train.lr_schedule = "linear"
    with pytest.raises(ValueError, match="lr_schedule"):
        step_lib.learning_rate_schedule(c)


def test_ema_update_with_warmed_up_decay():
    ema = {"w": jnp.array([0.0, 1.0])}
    params = {"w": jnp.array([10.0, 1.0])}
    # step 0: d = min(0.999, 1 / 10) = 0.1 -> 0.1 * 0 + 0.9 * 10 = 9
    np.testing.assert_allclose(step_lib.ema_update(ema, params, 0, 0.999)["w"], [9.0, 1.0])
    # late: d = decay
    np.testing.assert_allclose(step_lib.ema_update(ema, params, 10**6, 0.99)["w"], [0.1, 1.0],
                               rtol=1e-5)

