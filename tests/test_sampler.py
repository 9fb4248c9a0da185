import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from stereodiff_jax.diffusion import schedule as S
from stereodiff_jax.diffusion.sampler import index_table, reverse_sample, reverse_sample_table

SCHED = S.cosine_schedule()
REF = S.cosine_schedule_np()


def _index_sets():
    sets = [S.sampling_indices(n) for n in range(1, 13)]
    return sets + [S.sampling_indices(1, single_step="start")]


@pytest.mark.parametrize("indices", _index_sets(), ids=str)
def test_noise_oracle_recovers_y0_along_the_forward_marginals(indices):
    # Start at y^[j_max] = q_sample(y0, j_max, eps). A denoiser that knows eps returns the
    # y0 implied by the current state; it returns the true y0 only if every intermediate
    # state equals q_sample(y0, j, eps), i.e. the deterministic update is exact.
    y0 = jax.random.uniform(jax.random.PRNGKey(0), (2, 6, 5), minval=-1, maxval=1)
    eps = jax.random.normal(jax.random.PRNGKey(1), y0.shape)
    y_init = S.q_sample(SCHED, y0, jnp.full((2,), max(indices), jnp.int32), eps)

    def oracle(y, j, cond):
        return S.y0_from_noise(SCHED, y, j, cond)

    out = reverse_sample(oracle, SCHED, indices, y_init, eps)
    np.testing.assert_allclose(out, y0, atol=1e-4)


@pytest.mark.parametrize("indices", _index_sets(), ids=str)
def test_y0_oracle_returns_y0(indices):
    y0 = jax.random.uniform(jax.random.PRNGKey(2), (3, 4, 4), minval=-1, maxval=1)
    y_init = jax.random.normal(jax.random.PRNGKey(3), y0.shape)
    out = reverse_sample(lambda y, j, c: c, SCHED, indices, y_init, y0)
    np.testing.assert_allclose(out, y0, atol=1e-6)


def _numpy_reference(indices, y, cond, coef, clip):
    a, b, c = coef
    ab = REF["alpha_bar"]
    desc = sorted(indices, reverse=True)
    y = np.asarray(y, np.float64)
    cond = np.asarray(cond, np.float64)
    for t, j in enumerate(desc):
        y0 = a * y + b * cond + c * j / 1000.0
        if clip is not None:
            y0 = np.clip(y0, *clip)
        if t == len(desc) - 1:
            return y0
        jn = desc[t + 1]
        eps = (y - np.sqrt(ab[j]) * y0) / np.sqrt(1 - ab[j])
        y = np.sqrt(ab[jn]) * y0 + np.sqrt(1 - ab[jn]) * eps


@pytest.mark.parametrize("n", [1, 2, 4, 8, 12])
@pytest.mark.parametrize("clip", [None, (-1.0, 1.0)])
def test_scan_matches_float64_python_loop(n, clip):
    coef = (0.4, 0.7, -0.3)
    indices = S.sampling_indices(n, single_step="start")
    y = jax.random.normal(jax.random.PRNGKey(4), (2, 3, 7))
    cond = jax.random.uniform(jax.random.PRNGKey(5), (2, 3, 7), minval=-1.5, maxval=1.5)

    def denoise(y, j, cond):
        assert j.shape == (2,) and j.dtype == jnp.int32
        return coef[0] * y + coef[1] * cond + coef[2] * j[:, None, None].astype(jnp.float32) / 1000.0

    out = jax.jit(functools.partial(reverse_sample, denoise, SCHED, indices, clip_y0=clip))(y, cond)
    ref = _numpy_reference(indices, y, cond, coef, clip)
    np.testing.assert_allclose(out, ref, rtol=2e-5, atol=2e-5)
    if clip is not None:
        assert float(jnp.max(jnp.abs(out))) <= 1.0


@pytest.mark.parametrize("n", [1, 4, 12])
def test_calls_denoiser_exactly_n_times_in_descending_order(n):
    seen = []

    def denoise(y, j, cond):
        jax.debug.callback(lambda jj: seen.append(int(jj[0])), j)
        return 0.5 * y

    indices = S.sampling_indices(n)
    y = jnp.ones((1, 2, 2))
    jax.block_until_ready(jax.jit(lambda y: reverse_sample(denoise, SCHED, indices, y, None))(y))
    jax.effects_barrier()
    assert seen == sorted(indices, reverse=True)


def test_compiles_once_per_index_set_and_shape():
    traces = []

    def denoise(y, j, cond):
        traces.append(1)
        return y * 0.9

    @functools.partial(jax.jit, static_argnums=0)
    def run(indices, y):
        return reverse_sample(denoise, SCHED, indices, y, None)

    idx4 = S.sampling_indices(4)
    run(idx4, jnp.ones((2, 3, 3)))
    run(idx4, jnp.zeros((2, 3, 3)))
    assert len(traces) == 1  # one scan body trace, reused for all four calls and both runs
    run(S.sampling_indices(8), jnp.ones((2, 3, 3)))
    assert len(traces) == 2


@pytest.mark.parametrize("shape", [(1, 5, 7), (3, 4, 6, 1), (2, 8)])
def test_any_batch_and_spatial_shape(shape):
    y = jax.random.normal(jax.random.PRNGKey(6), shape)
    out = reverse_sample(lambda y, j, c: jnp.tanh(y), SCHED, (0, 88, 355, 800), y, None)
    assert out.shape == shape and bool(jnp.all(jnp.isfinite(out)))


def test_bad_arguments():
    y = jnp.ones((1, 2))
    with pytest.raises(ValueError, match="distinct"):
        reverse_sample(lambda y, j, c: y, SCHED, (0, 0, 5), y, None)
    with pytest.raises(ValueError, match=r"\[0, 999\]"):
        reverse_sample(lambda y, j, c: y, SCHED, (0, 1000), y, None)
    with pytest.raises(ValueError, match="lo < hi"):
        reverse_sample(lambda y, j, c: y, SCHED, (0, 5), y, None, clip_y0=(1.0, -1.0))
    with pytest.raises(ValueError, match="denoise_fn returned shape"):
        reverse_sample(lambda y, j, c: y[:, :1], SCHED, (0, 5), y, None)


def test_return_all_gives_every_evaluation_largest_index_first():
    idx = S.sampling_indices(4)

    def den(y, j, cond):  # y0_hat = j / 1000 everywhere: each evaluation is identifiable
        return jnp.broadcast_to((j.astype(jnp.float32) / 1000.0)[:, None], y.shape)

    final, traj = reverse_sample(den, SCHED, idx, jnp.zeros((2, 5)), None, return_all=True)
    assert traj.shape == (4, 2, 5)
    np.testing.assert_allclose(traj[:, 0, 0], [0.8, 0.355, 0.088, 0.0], atol=1e-6)
    np.testing.assert_array_equal(final, traj[-1])
    np.testing.assert_array_equal(reverse_sample(den, SCHED, idx, jnp.zeros((2, 5)), None), final)


def test_index_table_runs_every_step_count_in_one_program_as_the_static_sampler_does():
    """The indices as data (`index_table`): one traced program for 1..12 steps and a table
    longer than the indices, each equal to `reverse_sample` over the same static indices."""
    traces = []

    def den(y, j, cond):  # depends on y, j and the condition, so every step shows
        return jnp.tanh(0.7 * y + cond + (j.astype(jnp.float32) / 1000.0)[:, None])

    @jax.jit
    def table_fn(table, y, cond):
        traces.append(1)
        return reverse_sample_table(den, SCHED, table, y, cond, clip_y0=(-0.9, 0.9))

    y = jax.random.normal(jax.random.PRNGKey(7), (2, 5))
    cond = jax.random.uniform(jax.random.PRNGKey(8), (2, 5), minval=-0.5, maxval=0.5)
    for indices in _index_sets():
        table = index_table(indices, 12, 1000)
        assert (table[0] >= 0).sum() == len(indices)
        want = reverse_sample(den, SCHED, indices, y, cond, clip_y0=(-0.9, 0.9))
        np.testing.assert_allclose(table_fn(table, y, cond), want, rtol=0, atol=1e-6)
    assert len(traces) == 1
    np.testing.assert_array_equal(index_table((0, 88, 355, 800), 6, 1000),
                                  [[800, 355, 88, 0, -1, -1], [355, 88, 0, 0, -1, -1]])
    with pytest.raises(ValueError, match="4 indices do not fit a table of length 3"):
        index_table((0, 88, 355, 800), 3, 1000)
