"""The diffusion's structured training degradations (stereodiff_jax/perturbation.py)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from stereodiff_jax.perturbation import perturb_disparity, ramp, shift_columns, smooth_field


def _step(n=1, h=4, w=8):
    """A depth step of 8 px between columns 3 and 4, every row alike."""
    row = jnp.array([0, 0, 0, 0, 8, 8, 8, 8], jnp.float32)
    return jnp.broadcast_to(row, (n, h, w))


def test_ramp_of_a_step_hand_computed():
    # Blocks of 4: [0, 8]. Output column x reads the coarse map at (x + 0.5) / 4 - 0.5:
    # x = 2 -> 0.125 (1 px), 3 -> 0.375 (3), 4 -> 0.625 (5), 5 -> 0.875 (7); the outer
    # columns sit beyond the coarse centres and keep the block values.
    r = ramp(_step())
    np.testing.assert_allclose(r[0, 0], [0, 0, 1, 3, 5, 7, 8, 8], atol=1e-5)
    np.testing.assert_allclose(r, jnp.broadcast_to(r[:, :1], r.shape), atol=1e-6)  # rows alike
    np.testing.assert_allclose(ramp(jnp.full((2, 8, 8), 5.0)), 5.0, atol=1e-6)


def test_ramp_refuses_sizes_the_pool_does_not_divide():
    with pytest.raises(ValueError, match="6 x 8 is not divisible"):
        ramp(jnp.zeros((1, 6, 8)))


def test_shift_columns_hand_computed():
    d = jnp.array([[[0.0, 1.0, 2.0, 3.0]], [[0.0, 1.0, 2.0, 3.0]], [[0.0, 1.0, 2.0, 3.0]]])
    out = shift_columns(d, jnp.array([1, -1, 0]))
    np.testing.assert_array_equal(out[:, 0], [[0, 0, 1, 2], [1, 2, 3, 3], [0, 1, 2, 3]])


def test_perturb_is_the_identity_at_zero_strength():
    d = _step(2)
    out = perturb_disparity(jax.random.PRNGKey(0), d, ramp_max=0.0, shift_px=0, offset_px=0.0)
    np.testing.assert_array_equal(out, d)


def test_perturb_components():
    key = jax.random.PRNGKey(3)
    d = _step(64)
    # The ramp alone: a per-example blend between d and ramp(d), never outside them.
    only_ramp = perturb_disparity(key, d, ramp_max=1.0, shift_px=0, offset_px=0.0)
    r = ramp(d)
    lo, hi = jnp.minimum(d, r), jnp.maximum(d, r)
    assert bool(jnp.all((only_ramp >= lo - 1e-5) & (only_ramp <= hi + 1e-5)))
    u = (only_ramp[:, 0, 3] - d[:, 0, 3]) / (r[:, 0, 3] - d[:, 0, 3])  # the blend weight
    assert 0.0 <= float(u.min()) and float(u.max()) <= 1.0 and float(u.std()) > 0.1
    # The shift alone moves the step by a whole number of columns in [-2, 2], all of them seen.
    only_shift = perturb_disparity(key, d, ramp_max=0.0, shift_px=2, offset_px=0.0)
    first_high = jnp.argmax(only_shift[:, 0] > 4.0, axis=1)
    assert set(np.asarray(first_high - 4).tolist()) == {-2, -1, 0, 1, 2}
    # The offset alone: smooth (neighbouring columns differ far less than the field's spread).
    only_off = perturb_disparity(key, jnp.zeros((64, 64, 64)), ramp_max=0.0, shift_px=0,
                                 offset_px=2.0)
    assert float(jnp.abs(only_off).max()) > 0.5
    assert float(jnp.abs(jnp.diff(only_off, axis=2)).mean()) < 0.2 * float(only_off.std())


def test_smooth_field_has_unit_scale():
    f = smooth_field(jax.random.PRNGKey(1), (32, 64, 128))
    assert f.shape == (32, 64, 128)
    assert 0.5 < float(f[:, ::16, ::16].std()) < 1.5  # the grid values are N(0, 1)


@pytest.mark.parametrize("kw, msg", [(dict(ramp_max=1.5), "ramp_max"),
                                     (dict(shift_px=-1), "shift_px"),
                                     (dict(offset_px=-0.5), "offset_px")])
def test_perturb_refuses_bad_strengths(kw, msg):
    with pytest.raises(ValueError, match=msg):
        perturb_disparity(jax.random.PRNGKey(0), _step(), **kw)
