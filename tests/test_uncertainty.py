"""Sparsification, AUSE and Spearman against hand-computed cases."""

import numpy as np
import pytest

from stereodiff_jax.evaluation import uncertainty as unc


def test_sparsification_curve_by_hand():
    err = np.array([4.0, 3.0, 2.0, 1.0])
    f = np.array([0.0, 0.25, 0.5, 0.75])
    # most uncertain first: the oracle removes 4, then 3, then 2
    np.testing.assert_allclose(unc.oracle_curve(err, "epe", f), [2.5, 2.0, 1.5, 1.0])
    # an inverted ranking removes the smallest errors first
    inverted = np.array([1.0, 2.0, 3.0, 4.0])
    np.testing.assert_allclose(unc.sparsification_curve(inverted, err, "epe", f),
                               [2.5, 3.0, 3.5, 4.0])
    # AUSE: trapezoid of the gaps 0, 1, 2, 3 over steps of 0.25
    assert unc.ause(inverted, err, "epe", f) == pytest.approx(0.25 * (0.5 + 1.5 + 2.5))
    # bad-3: pixels with error > 3 px (only the 4)
    np.testing.assert_allclose(unc.oracle_curve(err, "bad_3px", f), [0.25, 0, 0, 0])


def test_oracle_is_zero_random_is_positive_and_curves_reach_one_pixel():
    rng = np.random.default_rng(0)
    err = rng.exponential(2.0, 5000)
    assert unc.ause(err, err, "epe") == 0.0
    assert unc.ause(err, err, "bad_3px") == 0.0
    rnd = rng.uniform(size=err.size)
    assert unc.ause(rnd, err, "epe") > 0.5
    assert unc.ause(rnd, err, "bad_3px") > 0.05
    noisy = err + rng.normal(0, 0.5, err.size)  # informative but imperfect
    assert 0 < unc.ause(noisy, err, "epe") < unc.ause(rnd, err, "epe")
    assert unc.sparsification_curve(rnd, err).shape == (100,)
    assert unc.sparsification_curve(np.zeros(1), np.ones(1))[-1] == 1.0  # never empty


def test_ranks_and_spearman():
    np.testing.assert_array_equal(unc.rank([10, 20, 20, 30]), [1, 2.5, 2.5, 4])
    np.testing.assert_array_equal(unc.rank([3, 1, 2]), [3, 1, 2])
    x = np.arange(10.0)
    assert unc.spearman(x, x**3) == pytest.approx(1.0)
    assert unc.spearman(x, -x) == pytest.approx(-1.0)
    # with ties: Pearson's r of the average ranks, computed by hand
    a, b = [1, 2, 2, 3], [1, 3, 2, 4]
    ra, rb = np.array([1, 2.5, 2.5, 4]), np.array([1, 3, 2, 4.0])
    assert unc.spearman(a, b) == pytest.approx(np.corrcoef(ra, rb)[0, 1])
    assert np.isnan(unc.spearman(np.ones(4), x[:4]))


def test_accumulator_averages_images_and_formats(tmp_path):
    rng = np.random.default_rng(1)
    acc = unc.UncertaintyAccumulator()
    for _ in range(3):
        err = rng.exponential(1.0, (8, 9))
        valid = rng.uniform(size=(8, 9)) > 0.2
        acc.update({"oracle-like": err, "constant": np.zeros((8, 9))}, err, valid)
    acc.update({"oracle-like": np.zeros((2, 2)), "constant": np.zeros((2, 2))}, np.zeros((2, 2)),
               np.zeros((2, 2), bool))  # no valid pixel: skipped
    s = acc.summary()
    assert s["num_images"] == 3
    assert s["maps"]["oracle-like"]["ause_epe"] == pytest.approx(0.0, abs=1e-12)
    assert s["maps"]["constant"]["ause_epe"] > 0
    assert s["maps"]["oracle-like"]["spearman"] == pytest.approx(1.0)
    text = unc.format_table("toy", s, samples=4)
    assert "| oracle-like | 0.000 |" in text and "4 samples" in text
    unc.plot_curves(s, str(tmp_path / "c.png"), "toy")
    assert (tmp_path / "c.png").stat().st_size > 1000
