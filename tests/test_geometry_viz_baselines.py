import jax.numpy as jnp
import numpy as np
import pytest
import skimage.data

from stereodiff_jax.evaluation import baselines, metrics, viz
from stereodiff_jax.data import geometry
from stereodiff_jax.data import io


@pytest.mark.parametrize("shape,axes", [((101, 203), None), ((37, 64, 3), None),
                                        ((2, 64, 128, 3), None), ((2, 30, 50), (1, 2))])
def test_pad_unpad_exact(shape, axes):
    x = np.random.default_rng(0).normal(size=shape)
    p, pad = geometry.pad_to_multiple(x, 64, axes=axes)
    ha, wa = (0, 1) if axes is None and len(shape) < 4 else ((1, 2) if axes is None else axes)
    assert p.shape[ha] % 64 == 0 and p.shape[wa] % 64 == 0
    np.testing.assert_array_equal(geometry.unpad(p, pad, axes=axes), x)


def test_pad_goes_top_and_right_with_zero_pad_handled():
    x = np.ones((3, 4))
    p, pad = geometry.pad_to_multiple(x, 4)
    assert pad == geometry.Padding(top=1, bottom=0, left=0, right=0)
    assert (p[0] == 0).all() and (p[1:] == 1).all()
    # zero pad: unpad must return the array itself, not an empty slice
    q, zpad = geometry.pad_to_multiple(np.ones((64, 128)), 64)
    assert zpad.is_zero and geometry.unpad(q, zpad).shape == (64, 128)
    j, jpad = geometry.pad_to_multiple(jnp.ones((1, 5, 7, 3)), 8)
    assert j.shape == (1, 8, 8, 3) and geometry.unpad(j, jpad).shape == (1, 5, 7, 3)


def test_pair_check_and_bad_multiple():
    with pytest.raises(ValueError, match="left is"):
        geometry.check_stereo_pair(np.zeros((4, 5, 3)), np.zeros((4, 6, 3)))
    with pytest.raises(ValueError, match="multiple"):
        geometry.pad_to_multiple(np.zeros((4, 4)), 0)


def test_kitti_colour_nodes():
    d = np.array([[0.0, 0.114, 0.299, 1.0, np.nan]])
    c = viz.disparity_to_color(d, max_disp=1.0)
    np.testing.assert_array_equal(c[0, 0], [0, 0, 0])  # black at 0
    np.testing.assert_array_equal(c[0, 1], [0, 0, 255])  # blue at the first node
    np.testing.assert_array_equal(c[0, 2], [255, 0, 0])  # red at the second
    np.testing.assert_array_equal(c[0, 3], [255, 255, 255])  # white at the maximum
    np.testing.assert_array_equal(c[0, 4], [0, 0, 0])  # non-finite is black


def test_error_colours_follow_d1_bins():
    gt = np.array([[100.0, 100.0, 100.0, 0.0]])
    pred = np.array([[100.0, 102.0, 130.0, 5.0]])
    c = viz.error_to_color(pred, gt, gt > 0)
    # err 0 -> bin 0; err 2 -> min(2/3, 2/5) = 0.4 -> bin [0.25, 0.5);
    # err 30 -> min(30/3, 30/5) = 6 -> bin [4, 8)
    np.testing.assert_array_equal(c[0, 0], [49, 54, 149])
    np.testing.assert_array_equal(c[0, 1], [171, 217, 233])
    np.testing.assert_array_equal(c[0, 2], [244, 109, 67])
    np.testing.assert_array_equal(c[0, 3], [0, 0, 0])


def test_side_by_side_png(tmp_path):
    left = np.full((20, 30, 3), 100, np.uint8)
    disp = np.tile(np.linspace(0, 10, 30), (20, 1))
    img = viz.write_side_by_side(tmp_path / "fig.png", left, disp, gt=disp + 1.0)
    back = io.read_image(tmp_path / "fig.png")
    assert back.shape == img.shape == (20, 3 * 30 + 2 * 4, 3)


def test_fill_holes_background():
    d = np.array([[5.0, -1, -1, 9.0, -1], [-1, 3.0, -1, -1, -1]])
    f = baselines.fill_holes_background(d, d >= 0)
    # row 0: holes between 5 and 9 take min = 5; the right end extends 9
    # row 1: the left end extends 3, the right end extends 3
    np.testing.assert_array_equal(f, [[5, 5, 5, 9, 9], [3, 3, 3, 3, 3]])


def test_sgbm_on_bundled_middlebury_pair_is_sane():
    left, right, gt = skimage.data.stereo_motorcycle()
    disp = baselines.sgbm(left, right, max_disp=64)
    assert disp.shape == gt.shape and np.isfinite(disp).all()
    valid = metrics.finite_mask(gt, max_disp=64)
    r = metrics.disparity_errors(disp, np.where(valid, gt, 0), valid)
    # A working matcher gets most of this well-textured scene within 3 px; a broken one
    # (wrong image order, wrong scale) gets almost nothing right.
    assert r["bad_3px"] < 0.2 and r["epe"] < 3.0, r


def test_reflect_pad_mirrors_rows_and_unpads_exactly():
    x = np.arange(5 * 6, dtype=np.float32).reshape(5, 6)
    p, pad = geometry.pad_to_multiple(x, 8, fill="reflect")
    assert pad == geometry.Padding(top=3, bottom=0, left=0, right=2)
    # top rows are rows 3, 2, 1 of x (mirror about row 0, which is not repeated)
    np.testing.assert_array_equal(p[:3, :6], x[[3, 2, 1]])
    np.testing.assert_array_equal(p[3:, 6:], x[:, [4, 3]])
    np.testing.assert_array_equal(geometry.unpad(p, pad), x)
    # a pad wider than the image falls back to symmetric mirroring
    q, qpad = geometry.pad_to_multiple(np.ones((2, 3, 3)), 8, fill="reflect")
    assert q.shape == (8, 8, 3) and geometry.unpad(q, qpad).shape == (2, 3, 3)
    with pytest.raises(ValueError, match="fill"):
        geometry.pad_to_multiple(x, 8, fill="wrap")


def test_pad_to_a_given_size_unpads_exactly_and_refuses_a_smaller_one():
    x = np.arange(50 * 60, dtype=np.float32).reshape(50, 60)
    p, pad = geometry.pad_to_multiple(x, 64, fill="reflect", size=(128, 192))
    assert p.shape == (128, 192) and pad == geometry.Padding(top=78, bottom=0, left=0, right=132)
    np.testing.assert_array_equal(geometry.unpad(p, pad), x)
    for bad in ((64, 100), (32, 64), (128, 0)):  # not multiples, or below 64 x 64
        with pytest.raises(ValueError, match="own padded size"):
            geometry.pad_to_multiple(x, 64, size=bad)


def test_shape_buckets_minimise_compiles_plus_pixels_within_the_growth_cap():
    from stereodiff_jax.inference import padded_size, shape_buckets

    assert padded_size(50, 65) == (64, 128) and padded_size(64, 64) == (64, 64)
    a, b = (64, 64), (64, 128)  # areas 4096 and 8192: b grows a by 2x
    # merged: 1 compile + 2 x 8192 px; apart: 2 compiles + 4096 + 8192 px
    assert shape_buckets([a, b], compile_cost_px=10_000, max_growth=2.0) == {a: b, b: b}
    assert shape_buckets([a, b], compile_cost_px=1_000, max_growth=2.0) == {a: a, b: b}
    assert shape_buckets([a, b], compile_cost_px=10_000, max_growth=1.5) == {a: a, b: b}
    # the real set's 20 padded sizes at D = 64 (7 distinct) share 4 programs
    real = ([(512, 960), (320, 1088), (384, 1216), (384, 512), (256, 320)]
            + [(384, 448)] * 12 + [(320, 384)] * 3)
    got = shape_buckets(real)
    assert got == {(512, 960): (512, 960), (384, 1216): (384, 1216), (320, 1088): (384, 1216),
                   (384, 512): (384, 512), (384, 448): (384, 512), (320, 384): (320, 384),
                   (256, 320): (320, 384)}
    for s, t in got.items():
        assert t[0] >= s[0] and t[1] >= s[1] and t[0] * t[1] <= 1.5 * s[0] * s[1]
    # a size another set compiles anyway costs no compile: Motorcycle (512 x 768 padded)
    # joins the real set's 512 x 960 (1.25x its area), but not when that grows it too much
    moto, shared = (512, 768), sorted(set(got.values()))
    assert shape_buckets([moto], shared=shared) == {moto: (512, 960)}
    assert shape_buckets([moto]) == {moto: moto}
    assert shape_buckets([moto], shared=shared, max_growth=1.2) == {moto: moto}
    # a shared size wins over a merge that costs a compile: a and b each take the free b
    assert shape_buckets([a, a, b], compile_cost_px=10_000, max_growth=2.0,
                         shared=[b]) == {a: b, b: b}
    many = [(64, 64 * k) for k in range(1, 17)]  # beyond the exhaustive search: unchanged
    assert shape_buckets(many) == {s: s for s in many}
