"""`predict`: a stereo pair of any size -> refined disparity, initial disparity, confidence.

Pipeline: normalise to [-1, 1], pad (top and right, reflected) to multiples of 64,
run the stereo part once, take the finest scale's condition, run the deterministic sparse
sampler over `sampling_indices(num_steps)` (exactly num_steps U-Net calls), denormalise,
resize to the input resolution when the U-Net ran at a stride, and crop the pad away.
One compiled program per (input shape, step count, settings).
"""

from __future__ import annotations

import dataclasses
from typing import Optional

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from stereodiff_jax import schedule as sched_lib
from stereodiff_jax.config_utils import model_config
from stereodiff_jax.geometry import check_stereo_pair, pad_to_multiple, unpad
from stereodiff_jax.models.regression import denormalize_disparity, resize_map
from stereodiff_jax.models.stereodiffuer import (
    SIZE_MULTIPLE,
    ModelConfig,
    StereoDiffuer,
    init_model_variables,
)
from stereodiff_jax.sampler import reverse_sample


@dataclasses.dataclass
class Prediction:
    refined: np.ndarray  # [H, W] float32, px: the diffusion-refined finest-scale map
    initial: np.ndarray  # [H, W] float32, px: the finest initial (soft-argmin) map
    confidence: np.ndarray  # [H, W] float32: finest-scale peak probability, upsampled


@dataclasses.dataclass(frozen=True)
class SamplerSettings:
    model: ModelConfig
    indices: tuple
    num_timesteps: int = 1000
    cosine_s: float = 0.008
    clip_y0: bool = True
    start: str = "noise"

    @classmethod
    def from_config(cls, config: ml_collections.ConfigDict, num_steps: int) -> "SamplerSettings":
        d = config.diffusion
        if d.start not in ("noise", "dini"):
            raise ValueError(f"diffusion.start must be 'noise' or 'dini', got {d.start!r}")
        idx = sched_lib.sampling_indices(int(num_steps), int(d.num_timesteps),
                                         single_step=str(d.single_step))
        return cls(model=model_config(config), indices=idx, num_timesteps=int(d.num_timesteps),
                   cosine_s=float(d.cosine_s), clip_y0=bool(d.clip_y0), start=str(d.start))


def init_variables(config: ml_collections.ConfigDict, key: jax.Array) -> dict:
    """Random initialisation of all variables at the config's training crop size."""
    h, w = config.train.crop_size
    return init_model_variables(model_config(config), key, int(h), int(w))


def start_state(settings: SamplerSettings, schedule, cond, noise):
    """The sampler's start y^[j_max]: pure noise ("noise", the paper) or norm(D_ini) noised
    to j_max in closed form ("dini", SDEdit-style: the signal fraction training saw there)."""
    if settings.start == "dini":
        j0 = jnp.full((noise.shape[0],), max(settings.indices), jnp.int32)
        return sched_lib.q_sample(schedule, cond[..., -1], j0, noise)
    return noise


def predict_padded(variables, left, right, key, *, settings: SamplerSettings):
    """The jit-able core. left/right float [-1, 1], [B, H, W, 3] with H, W multiples of 64.

    Returns (refined [B, H, W], initial [B, H, W], confidence [B, H, W]) in pixels.
    """
    cfg = settings.model
    model = StereoDiffuer(cfg)
    out = model.apply(variables, left, right, train=False)
    B, H, W, _ = left.shape
    cond = out.condition[-1]  # the finest scale, built once
    hr, wr = cond.shape[1], cond.shape[2]
    schedule = sched_lib.cosine_schedule(settings.num_timesteps, settings.cosine_s)
    noise = jax.random.normal(key, (B, hr, wr), jnp.float32)
    y_init = start_state(settings, schedule, cond, noise)

    def denoise_fn(y, j, c):
        return model.apply(variables, y, j, c, method=StereoDiffuer.denoise)

    y0 = reverse_sample(denoise_fn, schedule, settings.indices, y_init, cond,
                        clip_y0=(-1.0, 1.0) if settings.clip_y0 else None)
    refined = denormalize_disparity(resize_map(y0, H, W), cfg.max_disp)
    initial = out.disp_init[-1]
    conf = resize_map(out.confidence[-1], H, W)
    return refined, initial, conf


_predict_jit = jax.jit(predict_padded, static_argnames=("settings",))


PAD_FILL = "reflect"


def prepare_pair(left: np.ndarray, right: np.ndarray, pad_fill: Optional[str] = None):
    """uint8 RGB pair -> padded float [-1, 1] batch of one, plus the Padding.

    pad_fill: "reflect" (default) or "constant" (zeros = mid grey).
    """
    check_stereo_pair(left, right)
    for name, img in (("left", left), ("right", right)):
        a = np.asarray(img)
        if a.ndim != 3 or a.shape[2] != 3:
            raise ValueError(f"{name} image must be [H, W, 3] RGB, got shape {a.shape}")
    l = np.asarray(left, np.float32) / 127.5 - 1.0
    r = np.asarray(right, np.float32) / 127.5 - 1.0
    # Reflected, not grey, padding: training never sees constant rows, and a constant band
    # shifts GroupNorm's per-image statistics (issue 7 (b)); the pad is cropped away after.
    lp, pad = pad_to_multiple(l, SIZE_MULTIPLE, fill=pad_fill or PAD_FILL)
    rp, _ = pad_to_multiple(r, SIZE_MULTIPLE, fill=pad_fill or PAD_FILL)
    return lp[None], rp[None], pad


def predict(variables, left: np.ndarray, right: np.ndarray, *,
            config: ml_collections.ConfigDict, num_steps: int = 4,
            key: Optional[jax.Array] = None, pad_fill: Optional[str] = None) -> Prediction:
    """Predicts the disparity of a rectified pair of any size.

    Args:
      variables: the model variables ({"params", "batch_stats"}).
      left, right: RGB uint8 [H, W, 3] NumPy arrays of the same size.
      config: the config the variables belong to.
      num_steps: reverse diffusion steps (U-Net calls).
      key: PRNG key of the start noise; `config.diffusion.eval_seed` when None.
      pad_fill: how the pair is padded to multiples of 64: "reflect" or "constant" (grey);
        `inference.PAD_FILL` ("reflect") when None.

    Returns:
      A `Prediction` with `refined`, `initial` and `confidence`, each [H, W] float32.
    """
    settings = SamplerSettings.from_config(config, num_steps)
    if key is None:
        key = jax.random.PRNGKey(int(config.diffusion.eval_seed))
    lp, rp, pad = prepare_pair(left, right, pad_fill or PAD_FILL)
    refined, initial, conf = _predict_jit(variables, jnp.asarray(lp), jnp.asarray(rp), key,
                                          settings=settings)
    out = [np.asarray(unpad(np.asarray(x)[0], pad), np.float32) for x in (refined, initial, conf)]
    return Prediction(refined=out[0], initial=out[1], confidence=out[2])

