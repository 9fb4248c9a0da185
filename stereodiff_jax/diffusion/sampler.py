"""Deterministic sparse reverse sampler (DDIM with eta = 0, rewritten for y0 prediction).

Notation (paper -> code):

    indices {j_1 < ... < j_n}     the static index set, traversed from j_n down to j_1
    y^[j]                         y, the current state (shape [B, ...])
    x                             cond, the collaborative condition (any pytree)
    f_theta(y^[j], j, x)          denoise_fn(y, j, cond) -> y0_hat, with j int32 of shape [B]
    eps_hat_j                     (y - sqrt(abar_j) y0_hat) / sqrt(1 - abar_j)
    y^[j']                        sqrt(abar_j') y0_hat + sqrt(1 - abar_j') eps_hat_j

One `lax.scan` runs over the n indices. Step t evaluates the network at index j_t and moves
to j_{t+1} (the next smaller index). The last step's move is computed against a dummy next
index and discarded; only its y0_hat is returned. So the network is traced once, compiled
once, and called exactly n times. No previous index is derived from a stride and
`alpha_bar[j - 1]` is never read, so nothing wraps around.

`reverse_sample_table` takes the indices as data instead (`index_table`: a fixed-length
table, unused columns -1 and skipped), so `predict` compiles one program per image shape for
every step count up to the table's length.
"""

from __future__ import annotations

from typing import Any, Callable, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from stereodiff_jax.diffusion.schedule import Schedule, validate_indices

DenoiseFn = Callable[[jax.Array, jax.Array, Any], jax.Array]


def reverse_sample(
    denoise_fn: DenoiseFn,
    schedule: Schedule,
    indices: Sequence[int],
    y_init: jax.Array,
    cond: Any,
    *,
    clip_y0: Optional[tuple[float, float]] = None,
    return_all: bool = False,
) -> jax.Array:
    """Runs the deterministic reverse process over `indices` and returns the final y0_hat.

    Args:
      denoise_fn: `denoise_fn(y, j, cond) -> y0_hat`; `j` is an int32 array of shape [B].
      schedule: the noise schedule the network was trained with.
      indices: static schedule indices (any order, distinct); traversed largest first.
      y_init: the start state y^[j_max], shape [B, ...] (usually standard normal noise).
      cond: the condition, passed to every call unchanged.
      clip_y0: optional (lo, hi). Each y0_hat is clipped to it and the implied noise is
        recomputed from the clipped value (architecture.md 1.15). None disables clipping.

      return_all: also return every evaluation's y0_hat (diagnostics).

    Returns:
      y0_hat of the evaluation at the smallest index, with the shape of `y_init`; with
      `return_all`, (that, [n, ...] the y0_hat of every evaluation, largest index first).
    """
    asc = validate_indices(indices, schedule.num_timesteps)
    desc = asc[::-1]
    clip = _check_clip(clip_y0)
    y_init = _check_y_init(y_init)
    j_cur = jnp.asarray(desc, dtype=jnp.int32)
    # The last step's "next" index is a dummy (its own index); its move is discarded.
    j_next = jnp.asarray(desc[1:] + desc[-1:], dtype=jnp.int32)
    step = _step_fn(denoise_fn, schedule, y_init, cond, clip, return_all)
    init = (y_init, jnp.zeros_like(y_init))
    (_, y0_final), all_y0 = jax.lax.scan(step, init, (j_cur, j_next))
    return (y0_final, all_y0) if return_all else y0_final


def index_table(indices: Sequence[int], length: int, num_timesteps: int) -> np.ndarray:
    """The sampler's indices as data: int32 [2, length], row 0 the indices largest first,
    row 1 each one's successor (the last its own, a dummy), the columns after the last
    index -1. `reverse_sample_table` runs any table of one length in one compiled program."""
    desc = validate_indices(indices, num_timesteps)[::-1]
    if len(desc) > length:
        raise ValueError(f"{len(desc)} indices do not fit a table of length {length}")
    table = np.full((2, length), -1, np.int32)
    table[0, :len(desc)] = desc
    table[1, :len(desc)] = list(desc[1:]) + [desc[-1]]
    return table


def reverse_sample_table(
    denoise_fn: DenoiseFn,
    schedule: Schedule,
    table: jax.Array,
    y_init: jax.Array,
    cond: Any,
    *,
    clip_y0: Optional[tuple[float, float]] = None,
) -> jax.Array:
    """`reverse_sample` over indices given as data (`index_table`), so one compiled program
    serves every step count up to the table's length: the scan runs over all columns and a
    column of -1 skips its step (`lax.cond`: the network is not evaluated there). With
    the same indices it computes what `reverse_sample` computes, step for step."""
    clip = _check_clip(clip_y0)
    y_init = _check_y_init(y_init)
    table = jnp.asarray(table, jnp.int32)
    if table.ndim != 2 or table.shape[0] != 2:
        raise ValueError(f"table must be int32 [2, length], got shape {table.shape}")
    step = _step_fn(denoise_fn, schedule, y_init, cond, clip, False)

    def maybe_step(carry, js):
        return jax.lax.cond(js[0] >= 0, lambda c: step(c, js)[0], lambda c: c, carry), None

    init = (y_init, jnp.zeros_like(y_init))
    (_, y0_final), _ = jax.lax.scan(maybe_step, init, (table[0], table[1]))
    return y0_final


def _check_clip(clip_y0):
    if clip_y0 is None:
        return None
    lo, hi = (float(v) for v in clip_y0)
    if not lo < hi:
        raise ValueError(f"clip_y0 must be (lo, hi) with lo < hi, got {clip_y0}")
    return lo, hi


def _check_y_init(y_init):
    y_init = jnp.asarray(y_init)
    if y_init.ndim < 1:
        raise ValueError(f"y_init must have a leading batch axis, got shape {y_init.shape}")
    return y_init


def _step_fn(denoise_fn, schedule, y_init, cond, clip, return_all):
    """One reverse step: (y, last y0_hat), (j, j') -> (y^[j'], y0_hat at j)."""
    batch = y_init.shape[0]

    def step(carry, js):
        y, _ = carry
        jc, jn = js
        j_vec = jnp.full((batch,), jc, dtype=jnp.int32)
        y0_hat = denoise_fn(y, j_vec, cond).astype(y.dtype)
        if y0_hat.shape != y.shape:
            raise ValueError(f"denoise_fn returned shape {y0_hat.shape}, expected {y.shape}")
        if clip is not None:
            y0_hat = jnp.clip(y0_hat, *clip)
        a_c = schedule.sqrt_alpha_bar[jc]
        b_c = schedule.sqrt_one_minus_alpha_bar[jc]
        eps_hat = (y - a_c * y0_hat) / b_c
        y_next = schedule.sqrt_alpha_bar[jn] * y0_hat + schedule.sqrt_one_minus_alpha_bar[jn] * eps_hat
        return (y_next.astype(y.dtype), y0_hat), (y0_hat if return_all else None)

    return step
