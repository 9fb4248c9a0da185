"""`predict`: a stereo pair of any size -> refined disparity, initial disparity, confidence.

Pipeline: normalise to [-1, 1], pad (top and right, reflected) to multiples of 64,
run the stereo part once, take the finest scale's condition, run the deterministic sparse
sampler over `sampling_indices(num_steps)` (exactly num_steps U-Net calls), denormalise,
resize to the input resolution when the U-Net ran at a stride, and crop the pad away.
One compiled program per (input shape, settings): the step count is data (the sampler's
index table, `SHARED_STEPS` columns), so 1 to 12 steps share a program.
"""

from __future__ import annotations

import dataclasses
import os
from typing import Optional

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from stereodiff_jax.diffusion import schedule as sched_lib
from stereodiff_jax.config import SamplerSettings, model_config  # noqa: F401  (also read from here)
from stereodiff_jax.data.geometry import check_stereo_pair, pad_to_multiple, unpad
from stereodiff_jax.models.regression import denormalize_disparity, resize_map
from stereodiff_jax.models.stereodiffuer import (
    SIZE_MULTIPLE,
    StereoDiffuer,
    init_model_variables,
)
from stereodiff_jax.diffusion.sampler import index_table, reverse_sample, reverse_sample_table
from stereodiff_jax.runtime import host_memory


@dataclasses.dataclass
class Prediction:
    refined: np.ndarray  # [H, W] float32, px: the diffusion-refined finest-scale map
    initial: np.ndarray  # [H, W] float32, px: the finest initial (soft-argmin) map
    confidence: np.ndarray  # [H, W] float32: finest-scale peak probability, upsampled
    samples_std: Optional[np.ndarray] = None  # [H, W] float32, px: spread over the samples
    # [H, W] float32, px: the initial map through guided upsampling (model.cond_dini_guided),
    # the refinement's non-learned cue, scored on its own by the evaluation; else None
    guided: Optional[np.ndarray] = None


def init_variables(config: ml_collections.ConfigDict, key: jax.Array) -> dict:
    """Random initialisation of all variables at the config's training crop size."""
    h, w = config.train.crop_size
    return init_model_variables(model_config(config), key, int(h), int(w))


# Step counts up to this many share one compiled predict program per shape (the paper's
# runtime table ends at 12); a larger count compiles a table of its own length.
SHARED_STEPS = 12


def start_state(settings: SamplerSettings, schedule, cond, noise, j_max=None):
    """The sampler's start y^[j_max]: pure noise ("noise", the paper) or the initial map in
    the diffusion's space (norm(D_ini), the condition's last channel) noised to j_max in
    closed form ("dini", SDEdit-style: the signal fraction training saw there).
    j_max: the largest index when the indices are data (a traced scalar); else
    max(settings.indices)."""
    if settings.start == "dini":
        j = max(settings.indices) if j_max is None else j_max
        j0 = jnp.full((noise.shape[0],), j, jnp.int32)
        return sched_lib.q_sample(schedule, cond[..., -1], j0, noise)
    return noise


def step_table(settings: SamplerSettings) -> np.ndarray:
    """settings.indices as the sampler's index table (`sampler.index_table`), at least
    `SHARED_STEPS` columns long."""
    n = max(SHARED_STEPS, len(settings.indices))
    return index_table(settings.indices, n, settings.num_timesteps)


def sample_keys(key: jax.Array, num_samples: int) -> jax.Array:
    """[K] keys of the K samplers: the first is `key` itself (so K = 1 is the single
    prediction), the others fold 1..K-1 into it."""
    if num_samples < 1:
        raise ValueError(f"num_samples must be at least 1, got {num_samples}")
    return jnp.stack([key] + [jax.random.fold_in(key, k) for k in range(1, num_samples)])


def predict_padded(variables, left, right, keys, table=None, *, settings: SamplerSettings,
                   with_guided: bool = False):
    """The jit-able core. left/right float [-1, 1], [B, H, W, 3] with H, W multiples of 64;
    keys [K, 2]: one start-noise key per sample.
    table: the sampler's indices as data (`step_table`; settings.indices then None), so
    one program serves every step count; None: settings.indices, fixed in the program.

    The stereo part and the condition run once; the K samplers run as ONE batch of K x B
    on the leading axis (a single scan). Returns (refined [B, H, W], initial [B, H, W],
    confidence [B, H, W], samples_std [B, H, W]) in pixels: `refined` is the mean of the K
    refined maps (the Monte-Carlo estimate of the posterior mean; with K = 1 it is that one
    sample, bit for bit the single prediction) and `samples_std` their standard deviation.
    with_guided (needs model.cond_dini_guided): a fifth output, the finest initial map
    through guided upsampling [B, H, W].
    """
    if with_guided and not settings.model.cond_dini_guided:
        raise ValueError("with_guided needs a model with cond_dini_guided")
    cfg = settings.model
    model = StereoDiffuer(cfg)
    out = model.apply(variables, left, right, train=False)
    B, H, W, _ = left.shape
    K = keys.shape[0]
    cond = out.condition[-1]  # the finest scale, built once
    hr, wr = cond.shape[1], cond.shape[2]
    schedule = sched_lib.cosine_schedule(settings.num_timesteps, settings.cosine_s)
    # One draw per key, shared by the batch: a pair starts from the same noise whether it
    # is predicted alone or in a batch (the exported program relies on it).
    noise = jax.vmap(lambda k: jax.random.normal(k, (1, hr, wr), jnp.float32))(keys)
    noise = jnp.broadcast_to(noise, (K, B, hr, wr))
    cond_k = jnp.broadcast_to(cond[None], (K,) + cond.shape).reshape((K * B,) + cond.shape[1:])
    if cfg.refinement != "diffusion":
        # The other refinement operators are deterministic: one call, no samples to spread.
        last = model.apply(variables, cond, method=StereoDiffuer.refine)[-1]
        refined = denormalize_disparity(resize_map(last, H, W), cfg.max_disp)
        outs = (refined, out.disp_init[-1], resize_map(out.confidence[-1], H, W),
                jnp.zeros_like(refined))
        return outs + (out.guided[-1],) if with_guided else outs
    if (table is None) == (settings.indices is None):
        raise ValueError("give the sampler's indices either in settings or as a table")
    y_init = start_state(settings, schedule, cond_k, noise.reshape(K * B, hr, wr),
                         j_max=None if table is None else table[0, 0])

    def denoise_fn(y, j, c):
        return model.apply(variables, y, j, c, method=StereoDiffuer.denoise)

    clip = (-1.0, 1.0) if settings.clip_y0 else None
    if table is None:
        y0 = reverse_sample(denoise_fn, schedule, settings.indices, y_init, cond_k, clip_y0=clip)
    else:
        y0 = reverse_sample_table(denoise_fn, schedule, table, y_init, cond_k, clip_y0=clip)
    maps = denormalize_disparity(resize_map(y0, H, W), cfg.max_disp).reshape(K, B, H, W)
    refined = maps[0] if K == 1 else jnp.mean(maps, axis=0)
    spread = jnp.std(maps, axis=0)
    initial = out.disp_init[-1]
    conf = resize_map(out.confidence[-1], H, W)
    if with_guided:
        return refined, initial, conf, spread, out.guided[-1]
    return refined, initial, conf, spread


_predict_jit = jax.jit(predict_padded, static_argnames=("settings", "with_guided"))


class InputTooLargeError(ValueError):
    """The pair's compiled program would not fit the memory budget."""


def check_image_array(img, name: str) -> np.ndarray:
    """An RGB uint8 [H, W, 3] array, or a ValueError saying what was given instead."""
    a = np.asarray(img)
    if a.dtype != np.uint8:
        what = f"dtype {a.dtype}"
        if a.size and np.issubdtype(a.dtype, np.number):
            finite = np.isfinite(a) if np.issubdtype(a.dtype, np.floating) else np.ones(a.shape, bool)
            if not finite.all():
                raise ValueError(f"{name} image has {int((~finite).sum())} NaN or infinite "
                                 f"values ({what}, shape {a.shape}); predict takes RGB uint8")
            lo, hi = float(a.min()), float(a.max())
            what += f" with values in [{lo:g}, {hi:g}]"
            if np.issubdtype(a.dtype, np.floating) and hi <= 1.0:
                what += ": scale it with (img * 255).round().astype(np.uint8)"
            elif a.dtype == np.uint16:
                what += ": stereodiff_jax.data.io.to_rgb_uint8 scales 16-bit images"
        raise ValueError(f"{name} image must be RGB uint8 [H, W, 3], got {what}")
    if a.ndim != 3 or a.shape[2] != 3:
        hint = (" (stereodiff_jax.data.io.to_rgb_uint8 expands grey and drops alpha)"
                if a.ndim == 2 or (a.ndim == 3 and a.shape[2] in (1, 4)) else "")
        raise ValueError(f"{name} image must be RGB uint8 [H, W, 3], got shape {a.shape}{hint}")
    return a


def available_memory_bytes(device=None) -> Optional[int]:
    """Free memory of `device`: the allocator's limit minus use on accelerators, the host's
    available RAM plus what this process's malloc holds free on CPU; None when unknown."""
    device = device or jax.devices()[0]
    try:
        stats = device.memory_stats()
    except Exception:  # not every backend implements it
        stats = None
    if stats and "bytes_limit" in stats:
        return int(stats["bytes_limit"]) - int(stats.get("bytes_in_use", 0))
    if device.platform == "cpu":
        # what malloc holds free in this process (runtime/host_memory.py keeps freed XLA
        # buffers there) is taken before the host's memory: it counts as available too
        retained = host_memory.retained_free_bytes()
        try:  # MemAvailable counts reclaimable page cache, which free pages do not
            with open("/proc/meminfo") as f:
                for line in f:
                    if line.startswith("MemAvailable:"):
                        return int(line.split()[1]) * 1024 + retained
        except (OSError, ValueError, IndexError):
            pass
        try:
            return int(os.sysconf("SC_AVPHYS_PAGES")) * int(os.sysconf("SC_PAGE_SIZE")) + retained
        except (ValueError, OSError, AttributeError):
            return None
    return None


def _size(n: int) -> str:
    return f"{n / 2**30:.1f} GiB" if n >= 2**30 else f"{n / 2**20:.1f} MiB"


_compiled: dict = {}
_needs: dict = {}  # bytes XLA estimates each compiled program needs (None: no estimate)


def _compiled_predict(variables, lp, rp, key, table, settings: SamplerSettings, size: tuple,
                      memory_budget: Optional[int], with_guided: bool = False):
    """The compiled predict for these shapes, refused before it runs when XLA's own memory
    estimate of the program exceeds `memory_budget` bytes (never an out-of-memory crash)."""
    tree = jax.tree_util.tree_structure(variables)
    k = (tree, lp.shape, key.shape, table.shape, settings, with_guided)
    if k not in _compiled:
        _compiled[k] = _predict_jit.lower(variables, lp, rp, key, table, settings=settings,
                                          with_guided=with_guided).compile()
    exe = _compiled[k]
    if memory_budget is not None:
        if k not in _needs:  # about 0.1 s a call on the CPU: asked once per program
            m = exe.memory_analysis()
            _needs[k] = None if m is None else int(m.temp_size_in_bytes
                                                   + m.argument_size_in_bytes
                                                   + m.output_size_in_bytes)
        need = _needs[k]
        if need is not None and need > memory_budget:
            h, w = size
            raise InputTooLargeError(
                f"a {w} x {h} pair (padded {lp.shape[2]} x {lp.shape[1]}) needs about "
                f"{_size(need)} for {settings.model.volume_max_disp or settings.model.max_disp}"
                f"-px disparities, over the budget "
                f"of {_size(memory_budget)}; downscale the pair (and its "
                f"disparities) or pass a larger memory_budget")
    return exe


PAD_FILL = "reflect"


def padded_size(height: int, width: int) -> tuple[int, int]:
    """(H, W) of a height x width pair after `predict`'s pad to multiples of 64."""
    return (int(height) + (-int(height)) % SIZE_MULTIPLE,
            int(width) + (-int(width)) % SIZE_MULTIPLE)


def shape_buckets(sizes, *, compile_cost_px: float = 750_000, max_growth: float = 1.5,
                  max_search: int = 14, shared=()) -> dict:
    """{padded (H, W): (H, W) to pad it to}: which of the padded sizes in `sizes` (one entry
    per pair, repeats counted) share a compiled program, the smaller padded up to a larger.

    Each distinct size is one program to compile, which on a CPU weighs like a whole
    prediction of about `compile_cost_px` pixels (here about 15 s against 2e-5 s per pixel
    for 4 steps of the small config); padding a pair up costs its extra pixels every time.
    Among the subsets of the distinct sizes that can serve as buckets, the one of least
    total cost (compiles + the pixels predicted) is chosen, every size going to the
    smallest bucket that holds it and grows its area at most `max_growth` times (so no pair
    is mostly padding). Exhaustive up to `max_search` distinct sizes; beyond that every
    size keeps its own program. `shared`: padded sizes whose programs another set compiles
    anyway, buckets at no compile cost.
    """
    counts: dict = {}
    for hw in sizes:
        hw = (int(hw[0]), int(hw[1]))
        counts[hw] = counts.get(hw, 0) + 1
    distinct = sorted(counts)
    identity = {hw: hw for hw in distinct}
    free = {(int(h), int(w)) for h, w in shared}
    if len(distinct) > max_search or (len(distinct) <= 1 and not free):
        return identity

    def area(hw):
        return hw[0] * hw[1]

    fits = {s: [b for b in set(distinct) | free if b[0] >= s[0] and b[1] >= s[1]
                and area(b) <= max_growth * area(s)] for s in distinct}
    best_cost, best = None, identity
    for mask in range(2 ** len(distinct)):
        chosen = {b for i, b in enumerate(distinct) if mask >> i & 1}
        cost, assign = compile_cost_px * len(chosen - free), {}
        chosen |= free
        for s in distinct:
            options = [b for b in fits[s] if b in chosen]
            if not options:
                break
            assign[s] = min(options, key=lambda b: (area(b), b))
            cost += counts[s] * area(assign[s])
        else:
            if best_cost is None or cost < best_cost:
                best_cost, best = cost, assign
    return best


def prepare_pair(left: np.ndarray, right: np.ndarray, pad_fill: Optional[str] = None,
                 pad_size: Optional[tuple] = None):
    """uint8 RGB pair -> padded float [-1, 1] batch of one, plus the Padding.

    pad_fill: "reflect" (default) or "constant" (zeros = mid grey).
    pad_size: pad up to this (H, W) (multiples of 64) instead of the next multiples of 64.
    """
    left, right = check_image_array(left, "left"), check_image_array(right, "right")
    check_stereo_pair(left, right)
    l = np.asarray(left, np.float32) / 127.5 - 1.0
    r = np.asarray(right, np.float32) / 127.5 - 1.0
    # Reflected, not grey, padding: training never sees constant rows, and a constant band
    # shifts GroupNorm's per-image statistics; the pad is cropped away after.
    lp, pad = pad_to_multiple(l, SIZE_MULTIPLE, fill=pad_fill or PAD_FILL, size=pad_size)
    rp, _ = pad_to_multiple(r, SIZE_MULTIPLE, fill=pad_fill or PAD_FILL, size=pad_size)
    return lp[None], rp[None], pad


def predict(variables, left: np.ndarray, right: np.ndarray, *,
            config: ml_collections.ConfigDict, num_steps: int = 4,
            key: Optional[jax.Array] = None, pad_fill: Optional[str] = None,
            memory_budget: Optional[int] = -1, num_samples: int = 1,
            keys: Optional[jax.Array] = None, with_guided: bool = False,
            pad_size: Optional[tuple] = None) -> Prediction:
    """Predicts the disparity of a rectified pair of any size.

    Args:
      variables: the model variables ({"params", "batch_stats"}).
      left, right: RGB uint8 [H, W, 3] NumPy arrays of the same size.
      config: the config the variables belong to.
      num_steps: reverse diffusion steps (U-Net calls).
      key: PRNG key of the start noise; `config.diffusion.eval_seed` when None.
      pad_fill: how the pair is padded to multiples of 64: "reflect" or "constant" (grey);
        `inference.PAD_FILL` ("reflect") when None.
      memory_budget: bytes the compiled program may use (XLA's estimate, checked before it
        runs; `InputTooLargeError` beyond it); -1: the device's free memory
        (`available_memory_bytes`); None: no check. Large pairs are refused, not tiled.
      num_samples: K reverse processes from K start noises (`sample_keys(key, K)`), run in
        one compiled program next to a single stereo pass; `refined` is then their mean and
        `samples_std` their spread (zeros for K = 1).
      keys: [K, 2] start-noise keys, overriding `key` / `num_samples` (tests: equal keys
        must give zero spread).
      with_guided: also return the finest initial map through guided upsampling
        (`Prediction.guided`; needs model.cond_dini_guided). Off, the program computes
        what `export`'s serialised one does (which fixes the step count in the program).
      pad_size: pad to this (H, W), multiples of 64 no smaller than the pair's own padded
        size, so pairs of several sizes run one compiled program (`shape_buckets`); the
        pad is cropped away as usual.

    Returns:
      A `Prediction` with `refined`, `initial` and `confidence`, each [H, W] float32.
    """
    settings = SamplerSettings.from_config(config, num_steps)
    # the indices travel as data: every step count up to SHARED_STEPS runs one program
    table = jnp.asarray(step_table(settings))
    settings = dataclasses.replace(settings, indices=None)
    if key is None:
        key = jax.random.PRNGKey(int(config.diffusion.eval_seed))
    lp, rp, pad = prepare_pair(left, right, pad_fill or PAD_FILL, pad_size)
    lp, rp = jnp.asarray(lp), jnp.asarray(rp)
    keys = sample_keys(key, int(num_samples)) if keys is None else jnp.asarray(keys)
    budget = available_memory_bytes() if memory_budget == -1 else memory_budget
    exe = _compiled_predict(variables, lp, rp, keys, table, settings, np.shape(left)[:2],
                            budget, with_guided=with_guided)
    outs = exe(variables, lp, rp, keys, table)
    r, i, c, sd, *g = [np.asarray(unpad(np.asarray(x)[0], pad), np.float32) for x in outs]
    return Prediction(refined=r, initial=i, confidence=c, samples_std=sd,
                      guided=g[0] if g else None)

