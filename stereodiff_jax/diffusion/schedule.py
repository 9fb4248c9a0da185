"""The paper's cosine noise schedule, sparse index selection and the forward process.

Notation (paper -> code):

    T                       num_timesteps (1000)
    j in {0, ..., T-1}      zero-based schedule index (int32 arrays of shape [B])
    f(u)                    _cosine_f(u) = cos^2(pi (u + s) / (2 (1 + s))), s = 0.008
    beta_j                  Schedule.betas[j]   = clip(1 - f((j+1)/T) / f(j/T), 1e-4, 0.9999)
    alpha_j                 Schedule.alphas[j]  = 1 - beta_j
    alpha~_j (alpha-bar)    Schedule.alpha_bar[j] = prod_{i<=j} alpha_i   (no division by f(0))
    y_0                     the clean target (normalised disparity, roughly in [-1, 1])
    y^[j]                   q_sample(schedule, y0, j, eps) = sqrt(abar_j) y0 + sqrt(1-abar_j) eps
    eps_hat_j               noise_from_y0(schedule, y_j, j, y0_hat) (the paper's implied noise)

The schedule is computed once in float64 NumPy and stored as float32 arrays; the square roots
are taken in float64 too so the sampler never takes sqrt of a rounded float32 value.
Index sets are static Python tuples computed in float64 (never inside jit), so the default
four-step set is exactly (0, 88, 355, 800).
"""

from __future__ import annotations

import math
import warnings
from typing import Sequence

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

BETA_MIN = 1e-4
BETA_MAX = 0.9999


@flax.struct.dataclass
class Schedule:
    """A discrete diffusion schedule; a pytree of float32 arrays, each of shape [T]."""

    betas: jax.Array  # [T]
    alphas: jax.Array  # [T]
    alpha_bar: jax.Array  # [T]
    sqrt_alpha_bar: jax.Array  # [T], sqrt computed in float64
    sqrt_one_minus_alpha_bar: jax.Array  # [T], sqrt computed in float64

    @property
    def num_timesteps(self) -> int:
        return int(self.betas.shape[0])


def _cosine_f(u: np.ndarray, s: float) -> np.ndarray:
    return np.cos(np.pi * (u + s) / (2.0 * (1.0 + s))) ** 2


def cosine_schedule_np(num_timesteps: int = 1000, s: float = 0.008) -> dict[str, np.ndarray]:
    """The paper's schedule in float64 NumPy (the reference the float32 pytree is cast from)."""
    if not isinstance(num_timesteps, (int, np.integer)) or isinstance(num_timesteps, bool):
        raise ValueError(f"num_timesteps must be an int, got {num_timesteps!r}")
    if num_timesteps < 2:
        raise ValueError(f"num_timesteps must be >= 2, got {num_timesteps}")
    if not (math.isfinite(s) and s >= 0.0):
        raise ValueError(f"cosine offset s must be finite and >= 0, got {s!r}")
    T = int(num_timesteps)
    j = np.arange(T, dtype=np.float64)
    betas = np.clip(1.0 - _cosine_f((j + 1.0) / T, s) / _cosine_f(j / T, s), BETA_MIN, BETA_MAX)
    alphas = 1.0 - betas
    alpha_bar = np.cumprod(alphas)
    return {
        "betas": betas,
        "alphas": alphas,
        "alpha_bar": alpha_bar,
        "sqrt_alpha_bar": np.sqrt(alpha_bar),
        "sqrt_one_minus_alpha_bar": np.sqrt(1.0 - alpha_bar),
    }


def cosine_schedule(num_timesteps: int = 1000, s: float = 0.008) -> Schedule:
    """The paper's cosine schedule (zero-based j, betas clipped to [1e-4, 0.9999]).

    Args:
      num_timesteps: T, the number of schedule entries.
      s: the cosine offset (0.008 in the paper).

    Returns:
      A `Schedule` of float32 arrays of length T.
    """
    ref = cosine_schedule_np(num_timesteps, s)
    return Schedule(**{k: jnp.asarray(v, dtype=jnp.float32) for k, v in ref.items()})


def sampling_indices(
    num_steps: int,
    num_timesteps: int = 1000,
    *,
    single_step: str = "formula",
    max_fraction: float = 0.8,
) -> tuple[int, ...]:
    """Ascending schedule indices `floor(linspace(0, sqrt(0.8 T), n)^2)` (the "quad" skip).

    For n = 4 and T = 1000 this is (0, 88, 355, 800), which the sampler traverses from the
    largest down. From n = 30 on the two smallest values collide; duplicates are removed with
    a warning, so fewer than n indices (and fewer than n network calls) come back.

    Args:
      num_steps: n, the number of network evaluations asked for.
      num_timesteps: T.
      single_step: how n = 1 is handled. "formula" (default) implements the formula literally,
        which gives (0,): one evaluation labelled "almost clean" on pure noise. "start" gives
        (floor(0.8 T),) = (800,), the spec's recommendation (architecture.md 2.3): one
        evaluation at the usual start index.
      max_fraction: the top of the range as a fraction of T (0.8 in the paper).

    Returns:
      A tuple of distinct Python ints in ascending order.
    """
    if not isinstance(num_steps, (int, np.integer)) or isinstance(num_steps, bool) or num_steps < 1:
        raise ValueError(f"num_steps must be a positive int, got {num_steps!r}")
    if not isinstance(num_timesteps, (int, np.integer)) or num_timesteps < 2:
        raise ValueError(f"num_timesteps must be an int >= 2, got {num_timesteps!r}")
    if single_step not in ("formula", "start"):
        raise ValueError(f"single_step must be 'formula' or 'start', got {single_step!r}")
    if not 0.0 < max_fraction < 1.0:
        raise ValueError(f"max_fraction must lie in (0, 1), got {max_fraction!r}")
    top = math.sqrt(max_fraction * num_timesteps)
    # Literal float64 arithmetic, as ermongroup/ddim's "quad" skip computes it. Where the exact
    # value is an integer the float result can land a hair below it: n = 16 gives
    # (3 sqrt(800) / 15)^2 = 31.999999999999996, so index 31 (not 32) is the formula's value.
    values = np.floor(np.linspace(0.0, top, int(num_steps), dtype=np.float64) ** 2)
    if num_steps == 1 and single_step == "start":
        values = np.array([math.floor(top**2)], dtype=np.float64)
    unique = sorted({int(v) for v in values})
    if len(unique) < num_steps:
        warnings.warn(
            f"sampling_indices: {num_steps} steps over T={num_timesteps} give only "
            f"{len(unique)} distinct indices (the smallest collide); using {len(unique)} "
            f"network evaluations. Use at most 29 steps for T=1000 to avoid this.",
            stacklevel=2,
        )
    if unique[-1] >= num_timesteps:
        raise ValueError(f"index {unique[-1]} is outside the schedule of length {num_timesteps}")
    return tuple(unique)


def _is_concrete(x) -> bool:
    return not isinstance(x, jax.core.Tracer)


def _gather(table: jax.Array, j, ndim: int) -> jax.Array:
    """table[j] reshaped to broadcast against an array of rank `ndim` with batch first."""
    j = jnp.asarray(j)
    if j.ndim > 1:
        raise ValueError(f"schedule index j must be a scalar or of shape [B], got shape {j.shape}")
    if not jnp.issubdtype(j.dtype, jnp.integer):
        raise ValueError(f"schedule index j must be an integer array, got dtype {j.dtype}")
    if _is_concrete(j):
        jn = np.asarray(j)
        T = table.shape[0]
        if jn.size and (jn.min() < 0 or jn.max() >= T):
            bad = jn[(jn < 0) | (jn >= T)]
            raise ValueError(f"schedule index j={bad.tolist()} is outside [0, {T - 1}]")
    vals = table[j]
    if j.ndim == 1:
        vals = vals.reshape((-1,) + (1,) * (ndim - 1))
    return vals


def _check_batch(name: str, x: jax.Array, j) -> None:
    j = jnp.asarray(j)
    if j.ndim == 1 and (x.ndim == 0 or x.shape[0] != j.shape[0]):
        raise ValueError(
            f"{name} has shape {x.shape} but j has shape {j.shape}: j must hold one index "
            f"per example along the leading axis"
        )


def q_sample(schedule: Schedule, y0: jax.Array, j, noise: jax.Array) -> jax.Array:
    """The closed-form forward process `y^[j] = sqrt(abar_j) y0 + sqrt(1 - abar_j) eps`.

    Args:
      schedule: the noise schedule.
      y0: clean targets, shape [B, ...].
      j: int indices, a scalar or shape [B].
      noise: standard normal noise of the same shape as y0.
    """
    y0 = jnp.asarray(y0)
    noise = jnp.asarray(noise)
    if y0.shape != noise.shape:
        raise ValueError(f"y0 has shape {y0.shape} but noise has shape {noise.shape}")
    _check_batch("y0", y0, j)
    a = _gather(schedule.sqrt_alpha_bar, j, y0.ndim)
    b = _gather(schedule.sqrt_one_minus_alpha_bar, j, y0.ndim)
    return a * y0 + b * noise


def noise_from_y0(schedule: Schedule, y_j: jax.Array, j, y0: jax.Array) -> jax.Array:
    """The implied noise `eps_hat = (y^[j] - sqrt(abar_j) y0_hat) / sqrt(1 - abar_j)`."""
    y_j = jnp.asarray(y_j)
    y0 = jnp.asarray(y0)
    if y_j.shape != y0.shape:
        raise ValueError(f"y_j has shape {y_j.shape} but y0 has shape {y0.shape}")
    _check_batch("y_j", y_j, j)
    a = _gather(schedule.sqrt_alpha_bar, j, y_j.ndim)
    b = _gather(schedule.sqrt_one_minus_alpha_bar, j, y_j.ndim)
    return (y_j - a * y0) / b


def y0_from_noise(schedule: Schedule, y_j: jax.Array, j, noise: jax.Array) -> jax.Array:
    """The inverse converter `y0 = (y^[j] - sqrt(1 - abar_j) eps) / sqrt(abar_j)`."""
    y_j = jnp.asarray(y_j)
    noise = jnp.asarray(noise)
    if y_j.shape != noise.shape:
        raise ValueError(f"y_j has shape {y_j.shape} but noise has shape {noise.shape}")
    _check_batch("y_j", y_j, j)
    a = _gather(schedule.sqrt_alpha_bar, j, y_j.ndim)
    b = _gather(schedule.sqrt_one_minus_alpha_bar, j, y_j.ndim)
    return (y_j - b * noise) / a


def validate_indices(indices: Sequence[int], num_timesteps: int) -> tuple[int, ...]:
    """Checks a static index set: distinct ints in [0, T), returned ascending."""
    try:
        idx = tuple(int(i) for i in indices)
    except TypeError as e:
        raise ValueError(f"indices must be a sequence of ints, got {indices!r}") from e
    if not idx:
        raise ValueError("indices must not be empty")
    if len(set(idx)) != len(idx):
        raise ValueError(f"indices must be distinct, got {idx}")
    if min(idx) < 0 or max(idx) >= num_timesteps:
        raise ValueError(f"indices {idx} must lie in [0, {num_timesteps - 1}]")
    return tuple(sorted(idx))
