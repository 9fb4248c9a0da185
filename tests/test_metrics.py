import jax
import jax.numpy as jnp
import numpy as np
import pytest

from stereodiff_jax.evaluation import metrics as M


def test_hand_built_case():
    gt = np.array([[10.0, 100.0, 50.0], [2.0, 80.0, 0.0]])
    pred = np.array([[10.4, 104.5, 53.5], [3.2, 86.0, 7.0]])
    valid = gt > 0
    # |e| on the five valid pixels: 0.4, 4.5, 3.5, 1.2, 6.0 (the last pixel is invalid)
    # epe = 15.6 / 5 = 3.12
    # bad_0.5: 4.5, 3.5, 1.2, 6.0 -> 4/5; bad_1: same 4/5; bad_2: 4.5, 3.5, 6 -> 3/5
    # bad_3: 3/5; bad_4: 4.5, 6 -> 2/5; bad_5: 6 -> 1/5
    # D1 needs |e| > 3 and |e| > 5 % gt: 4.5 vs 5.0 (no), 3.5 vs 2.5 (yes), 6.0 vs 4.0 (yes) -> 2/5
    r = M.disparity_errors(pred, gt, valid)
    expect = {"epe": 3.12, "bad_0.5px": 0.8, "bad_1px": 0.8, "bad_2px": 0.6, "bad_3px": 0.6,
              "bad_4px": 0.4, "bad_5px": 0.2, "d1": 0.4}
    assert set(r) == set(expect)
    for k, v in expect.items():
        assert r[k] == pytest.approx(v), k


def test_thresholds_are_strict():
    gt = np.full((1, 4), 100.0)
    pred = gt + np.array([[0.5, 1.0, 3.0, 5.0]])
    r = M.disparity_errors(pred, gt, np.ones_like(gt, bool))
    # an error of exactly tau is not bad
    assert r["bad_0.5px"] == pytest.approx(0.75)  # 1, 3, 5
    assert r["bad_3px"] == pytest.approx(0.25)  # 5
    assert r["bad_5px"] == 0.0
    # D1 at gt = 100: |e| must exceed both 3 and 5 -> none (5 is not > 5)
    assert r["d1"] == 0.0


def test_empty_mask_is_nan_and_nonfinite_inside_mask_raises():
    gt = np.array([[np.inf, 1.0]])
    r = M.disparity_errors(np.zeros((1, 2)), gt, np.zeros((1, 2), bool))
    assert np.isnan(r["epe"])
    with pytest.raises(ValueError, match="non-finite"):
        M.disparity_errors(np.zeros((1, 2)), gt, np.ones((1, 2), bool))


def test_jit_matches_numpy():
    rng = np.random.default_rng(0)
    gt = rng.uniform(1, 60, (2, 8, 9)).astype(np.float32)
    pred = gt + rng.normal(0, 4, gt.shape).astype(np.float32)
    valid = rng.uniform(size=gt.shape) > 0.3
    ref = M.error_counts(pred, gt, valid, axis=(-2, -1))
    got = jax.jit(lambda p, g, v: M.error_counts(p, g, v, axis=(-2, -1)))(pred, gt, valid)
    for k in M.COUNT_NAMES:
        np.testing.assert_allclose(np.asarray(got[k]), ref[k], rtol=1e-5)
    r = jax.jit(M.disparity_errors)(pred, gt, valid)
    rn = M.disparity_errors(pred, gt, valid)
    for k in M.METRIC_NAMES:
        assert float(r[k]) == pytest.approx(rn[k], rel=1e-5)


def test_edge_region_hand_built():
    # 5 x 5 ground truth with a 10 px step between columns 1 and 2; one invalid pixel (0)
    # and one above max_disp (200) at the bottom-right corner.
    gt = np.array([
        [5, 5, 15, 15, 15],
        [5, 5, 15, 15, 15],
        [5, 5, 15, 15, 15],
        [5, 5, 15, 0, 15],
        [5, 5, 15, 15, 200],
    ], dtype=np.float32)
    edge, non_edge = M.edge_region_masks(gt, max_disp=192)
    # seeds: p = (r, 1) for r = 0..3 (right neighbour jumps by 10 and lower neighbour valid).
    # (4, 1) has no lower neighbour -> no seed. (2, 2): lower neighbour (3,2) valid, right
    # neighbour 15 -> g = 0; (3, 2) has right neighbour invalid -> no g.
    # Dilating column 1 rows 0..3 by 3x3 covers columns 0..2 of rows 0..4.
    # Intersected with V: everything in columns 0..2 (all valid there).
    expect_edge = np.zeros((5, 5), bool)
    expect_edge[:, 0:3] = True
    np.testing.assert_array_equal(edge, expect_edge)
    V = (gt > 0) & (gt < 192)
    np.testing.assert_array_equal(non_edge, V & ~expect_edge)
    assert not non_edge[3, 3] and not non_edge[4, 4]  # invalid and out-of-range pixels
    # jnp path agrees
    e2, n2 = jax.jit(M.edge_region_masks)(jnp.asarray(gt))
    np.testing.assert_array_equal(np.asarray(e2), edge)
    np.testing.assert_array_equal(np.asarray(n2), non_edge)


def test_edge_threshold_is_strict_and_uses_lower_neighbour():
    gt = np.full((4, 4), 10.0, np.float32)
    gt[2:, :] = 11.0  # a 1 px step downward: g = 1, not > 1 -> no edge
    e, _ = M.edge_region_masks(gt)
    assert not e.any()
    gt[2:, :] = 11.5  # 1.5 px vertical step -> seeds in row 1, dilated to rows 0..2
    e, _ = M.edge_region_masks(gt)
    assert e[0:3].all() and not e[3].any()


def test_regions_and_accumulator_pooled_vs_image_mean():
    # image A: 4 valid pixels, errors 0, 0, 0, 4 (bad_3px = 1/4), obj_map marks the last fg
    # image B: 1 valid pixel, error 10 (bad_3px = 1)
    gtA = np.array([[10.0, 10.0, 10.0, 10.0]])
    prA = np.array([[10.0, 10.0, 10.0, 14.0]])
    objA = np.array([[0, 0, 0, 1]])
    gtB = np.array([[20.0, 0.0, 0.0, 0.0]])
    prB = np.array([[30.0, 1.0, 1.0, 1.0]])
    objB = np.array([[0, 0, 0, 0]])
    acc = M.ErrorAccumulator()
    for pr, gt, obj in ((prA, gtA, objA), (prB, gtB, objB)):
        acc.update(pr, gt, M.region_masks(gt, gt > 0, obj_map=obj, edges=False))
    s = acc.summary()
    assert s["num_images"] == 2
    # pooled bad_3px: (1 + 1) / (4 + 1) = 0.4; per-image mean: (0.25 + 1) / 2 = 0.625
    assert s["pooled"]["all"]["bad_3px"] == pytest.approx(0.4)
    assert s["image_mean"]["all"]["bad_3px"] == pytest.approx(0.625)
    # pooled epe: (4 + 10) / 5 = 2.8; image mean: (1 + 10) / 2 = 5.5
    assert s["pooled"]["all"]["epe"] == pytest.approx(2.8)
    assert s["image_mean"]["all"]["epe"] == pytest.approx(5.5)
    # fg exists only in A (one pixel, error 4 at gt 10: D1 since 4 > 3 and 4 > 0.5)
    assert s["pooled"]["fg"]["d1"] == pytest.approx(1.0)
    assert s["image_mean"]["fg"]["d1"] == pytest.approx(1.0)  # image B skipped (no fg)
    # bg: A has 3 exact pixels, B one with error 10 (D1) -> pooled 1/4, image mean (0+1)/2
    assert s["pooled"]["bg"]["d1"] == pytest.approx(0.25)
    assert s["image_mean"]["bg"]["d1"] == pytest.approx(0.5)


def test_accumulator_batched_update_equals_per_image():
    rng = np.random.default_rng(1)
    gt = rng.uniform(1, 50, (3, 6, 7))
    pred = gt + rng.normal(0, 3, gt.shape)
    a1, a2 = M.ErrorAccumulator(), M.ErrorAccumulator()
    a1.update(pred, gt, {"all": gt > 5})
    for i in range(3):
        a2.update(pred[i], gt[i], {"all": gt[i] > 5})
    assert a1.summary() == a2.summary()
