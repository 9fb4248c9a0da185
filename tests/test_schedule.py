import math
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from stereodiff_jax.diffusion import schedule as S


def _f(u, s=0.008):
    return math.cos(math.pi * (u + s) / (2 * (1 + s))) ** 2


def test_schedule_matches_closed_form_pointwise():
    sched = S.cosine_schedule()
    T = 1000
    ab = 1.0
    for j in range(T):
        beta = min(max(1 - _f((j + 1) / T) / _f(j / T), 1e-4), 0.9999)
        ab *= 1 - beta
        assert sched.betas[j] == pytest.approx(beta, rel=1e-6, abs=1e-9)
        assert sched.alpha_bar[j] == pytest.approx(ab, rel=2e-6, abs=1e-12)
    assert sched.betas.dtype == jnp.float32 and sched.betas.shape == (T,)


def test_schedule_reference_values():
    # Values of architecture.md section 2.2 (6 significant digits).
    ref = S.cosine_schedule_np()
    expect = {0: 0.999900, 88: 0.977101, 355: 0.711146, 800: 0.0931020}
    for j, v in expect.items():
        assert ref["alpha_bar"][j] == pytest.approx(v, rel=5e-6)
    # first 13 betas sit on the 1e-4 floor, the last is clipped to 0.9999
    assert np.all(ref["betas"][:13] == 1e-4) and ref["betas"][13] > 1e-4
    assert ref["betas"][-1] == 0.9999
    # without the clip, abar telescopes to f((j+1)/T) / f(0)
    j = 500
    unclipped = _f((j + 1) / 1000) / _f(0)
    assert ref["alpha_bar"][j] == pytest.approx(unclipped, rel=1e-3)
    np.testing.assert_allclose(ref["sqrt_alpha_bar"] ** 2, ref["alpha_bar"], rtol=1e-12)


@pytest.mark.parametrize(
    "n,expected",
    [
        (1, (0,)),
        (2, (0, 800)),
        (4, (0, 88, 355, 800)),
        (8, (0, 16, 65, 146, 261, 408, 587, 800)),
        (12, (0, 6, 26, 59, 105, 165, 238, 323, 423, 535, 661, 800)),
    ],
)
def test_sampling_indices_table(n, expected):
    assert S.sampling_indices(n) == expected


def test_single_step_start_option():
    assert S.sampling_indices(1, single_step="start") == (800,)
    assert S.sampling_indices(4, single_step="start") == (0, 88, 355, 800)


def test_indices_are_the_literal_float64_formula():
    # n = 16: (3 sqrt(800) / 15)^2 is 32 exactly but 31.999999999999996 in float64 -> 31.
    assert 31 in S.sampling_indices(16)
    for n in range(1, 200):
        literal = sorted({int(v) for v in np.floor(np.linspace(0, math.sqrt(800), n) ** 2)})
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            assert list(S.sampling_indices(n)) == literal, n


def test_duplicates_warn_and_dedupe():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert len(S.sampling_indices(29)) == 29
    with pytest.warns(UserWarning, match="distinct indices"):
        idx = S.sampling_indices(30)
    assert len(idx) == 29 and list(idx) == sorted(set(idx))


@pytest.mark.parametrize("bad", [0, -1, 2.5, True, "4"])
def test_sampling_indices_rejects_bad_n(bad):
    with pytest.raises(ValueError, match="num_steps"):
        S.sampling_indices(bad)


def test_cosine_schedule_rejects_bad_args():
    with pytest.raises(ValueError, match="num_timesteps"):
        S.cosine_schedule(1)
    with pytest.raises(ValueError, match="offset"):
        S.cosine_schedule(10, s=-1.0)


def test_q_sample_and_converters_round_trip():
    sched = S.cosine_schedule()
    key = jax.random.PRNGKey(0)
    y0 = jax.random.uniform(key, (3, 4, 5), minval=-1, maxval=1)
    eps = jax.random.normal(jax.random.PRNGKey(1), (3, 4, 5))
    j = jnp.array([0, 355, 800], dtype=jnp.int32)
    yj = S.q_sample(sched, y0, j, eps)
    ref = S.cosine_schedule_np()["alpha_bar"]
    for b, jj in enumerate([0, 355, 800]):
        np.testing.assert_allclose(
            yj[b], np.sqrt(ref[jj]) * y0[b] + np.sqrt(1 - ref[jj]) * eps[b], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(S.noise_from_y0(sched, yj, j, y0), eps, atol=2e-5)
    np.testing.assert_allclose(S.y0_from_noise(sched, yj, j, eps), y0, atol=2e-5)
    # scalar j broadcasts over the batch; works under jit
    yj2 = jax.jit(lambda y, e: S.q_sample(sched, y, jnp.int32(88), e))(y0, eps)
    np.testing.assert_allclose(yj2, np.sqrt(ref[88]) * y0 + np.sqrt(1 - ref[88]) * eps, rtol=1e-5, atol=1e-6)


def test_q_sample_argument_checks():
    sched = S.cosine_schedule(10)
    y0 = jnp.zeros((2, 3))
    with pytest.raises(ValueError, match=r"j=\[10\]"):
        S.q_sample(sched, y0, jnp.array([1, 10]), y0)
    with pytest.raises(ValueError, match="noise has shape"):
        S.q_sample(sched, y0, jnp.array([1, 2]), jnp.zeros((2, 4)))
    with pytest.raises(ValueError, match="one index per example"):
        S.q_sample(sched, y0, jnp.array([1, 2, 3]), y0)
    with pytest.raises(ValueError, match="integer"):
        S.q_sample(sched, y0, jnp.array([1.0, 2.0]), y0)
