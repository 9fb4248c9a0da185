import jax.numpy as jnp
import numpy as np
import optax
import pytest
from configs import default

from stereodiff_jax import training
from stereodiff_jax.losses import masked_mse, stereodiffuer_loss, training_valid_mask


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
    lr = training.learning_rate_schedule(c)
    spe = c.train.steps_per_epoch
    assert float(lr(0)) == pytest.approx(1e-3)
    assert float(lr(14 * spe - 1)) == pytest.approx(1e-3)
    assert float(lr(14 * spe)) == pytest.approx(5e-4)
    assert float(lr(16 * spe)) == pytest.approx(2.5e-4)
    assert float(lr(18 * spe)) == pytest.approx(1.25e-4)
    assert isinstance(training.make_optimizer(c), optax.GradientTransformation)


def test_stage_configs_follow_the_paper_recipe():
    from configs import kitti2012, kitti2015, kitti_mix, sceneflow

    sf = sceneflow.get_config()
    assert sf.train.num_steps == 20 * sf.train.steps_per_epoch
    assert tuple(sf.train.lr_boundaries_epochs) == (14, 16, 18) and sf.train.lr_decay == 0.5
    for mod, epochs in ((kitti_mix, 300), (kitti2015, 500), (kitti2012, 500)):
        c = mod.get_config()
        assert c.train.num_steps == epochs * c.train.steps_per_epoch
        lr = training.learning_rate_schedule(c)
        b = 200 * c.train.steps_per_epoch
        assert float(lr(b - 1)) == pytest.approx(1e-3) and float(lr(b)) == pytest.approx(1e-4)
        assert c.train.batch_size == 6 and tuple(c.train.crop_size) == (256, 512)
        assert c.model.max_disp == 192
