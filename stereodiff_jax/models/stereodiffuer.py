"""The StereoDiffuer network: stereo part, SAP, cross-attention, condition, denoiser.

Conventions: images NHWC in [-1, 1]; H and W multiples of 64; volumes NDHWC; disparities
positive, left-referenced, in full-resolution pixels. Scale index k = 0, 1, 2 is coarsest
(H/16) to finest (H/4), the order of the paper's loss weights (0.5, 0.7, 1.0).

`StereoDiffuer.__call__` runs the stereo part and builds the collaborative condition for
all three scales; `StereoDiffuer.denoise` is the y0-predicting U-Net call the sampler and
the training step use. Both are methods of one module so they share one variable tree.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, Mapping, Optional

import flax.linen as nn
import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from stereodiff_jax.models.aggregation import Gamma, coarse_to_fine
from stereodiff_jax.models.attention import ConfidenceCrossAttention
from stereodiff_jax.models.attention_modules import ATTENTIONS, make_attention
from stereodiff_jax.models.cost_volume import avg_pool, combined_volume
from stereodiff_jax.models.features import FeatureExtractor
from stereodiff_jax.models.refiners import REFINEMENTS, CNNRefiner, ConvGRURefiner
from stereodiff_jax.models.layers import REMAT_POLICIES
from stereodiff_jax.models.regression import (
    guided_upsample,
    normalize_disparity,
    resize_map,
    soft_argmin,
    upsample_disparity,
)
from stereodiff_jax.models.sap import SAP
from stereodiff_jax.models.unet import ConditionalUNet
from stereodiff_jax.runtime import xla_flags

NUM_SCALES = 3
SIZE_MULTIPLE = 64


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """Architecture hyper-parameters (hashable, so it can be a static jit argument).

    Defaults are the full paper configuration (architecture.md section 1).
    """

    max_disp: int = 192
    # The cost volumes' range in px, when it is to differ from max_disp (0: max_disp). Ours.
    # max_disp fixes the refinement's normalised space norm(D) = 2 D / max_disp - 1 and the
    # training mask; the parameters do not depend on the number of disparity planes, so one
    # set of weights can build wider volumes than it trained with (docs/kitti.md: the
    # soft-argmin near the top of a volume's range reads low).
    volume_max_disp: int = 0
    stem_channels: int = 32
    channels: tuple = (32, 64, 128, 128)
    blocks: tuple = (3, 16, 3, 3)
    concat_hidden: int = 128
    concat_channels: int = 12
    num_groups: int = 40
    gamma_channels: int = 32
    sap_input: str = "l4"  # "l4" (layer4, 128 ch) or "gwc" (the 320-ch concatenation)
    sap_scale_by_n: bool = False
    use_ssb: bool = True
    use_csb: bool = True
    # The module that turns layer4 into S (Table "attention mechanisms"): "sap"
    # (the paper's), "none" (S = F), "se", "cbam", "gc" or "nonlocal" (attention_modules).
    attention: str = "sap"
    # Cost-volume pyramid scales (Table "ablation results"): 3 = H/16, H/8, H/4 (the paper);
    # 2 = H/8, H/4; 1 = the finest (H/4, "Large") only. Loss weights are taken from the finest.
    scales: int = 3
    key_dim: int = 32
    num_heads: int = 4
    cond_channels: int = 32
    attention_residual: bool = True
    cond_norm: str = "layer"
    cond_image: bool = False
    # Ours, off in the paper's config: the initial map's local detail in pixels,
    # D_ini - box_{2r+1}(D_ini) for r in `detail_radii`, one channel each, at the U-Net's
    # resolution. norm(D_ini) alone holds a 1 px error as 2/max_disp units next to O(1)
    # channels of C' and the image: no refiner learned from it (a frozen-stereo probe: a CNN
    # refiner's held-out EPE 1.436 -> 1.436 px without these channels, -> 1.352 with them;
    # benchmarks/refiner_probe.py).
    cond_dini_detail: bool = False
    detail_radii: tuple = (1, 2, 4)
    # Ours, off in the paper's config: the initial map upsampled by joint bilateral
    # upsampling guided by the left image (`regression.guided_upsample`), as one channel
    # guided - D_ini in pixels at the U-Net's resolution. The initial map itself stays the
    # paper's bilinear upsampling; this hands the refinement where each depth step lies
    # within the ramp bilinear upsampling makes of it (the ground truth through H/4 and back
    # loses 6.3 px of edge EPE on held-out crops). sigma_r in the image's [-1, 1] units.
    cond_dini_guided: bool = False
    guided_sigma_r: float = 0.15
    guided_radius: int = 2
    # The diffusion condition (the paper's "diffusion without SAP" row):
    # "dini_and_cprime" (the paper: C' and norm(D_ini)) or "dini_only" (no SAP, no
    # cross-attention: the U-Net sees norm(D_ini), and the image with cond_image).
    condition: str = "dini_and_cprime"
    # The refinement operator (Table "refinement strategies"): "diffusion" (the
    # paper), "none" (the initial map is the output), "cnn" (one feed-forward residual
    # update) or "convgru" (four ConvGRU updates); models/refiners.py.
    refinement: str = "diffusion"
    norm: str = "batch"
    unet_base: int = 32
    unet_mults: tuple = (1, 2, 4, 8)
    unet_res_blocks: int = 2
    unet_groups: int = 16
    time_dim: int = 32
    time_hidden: int = 128
    residual_y0: bool = True
    refine_stride: int = 1
    conv3d_impl: str = "auto"
    # 2-D convolutions (feature extractor, U-Net): "xla" (XLA's own), "onednn" (float32 on
    # oneDNN, stereodiff_jax/runtime/onednn.py; the `onednn` extra) or "auto" (oneDNN on a single CPU
    # device where available, else XLA's). Ours.
    conv2d_impl: str = "auto"
    remat: bool = False
    remat_policy: str = "nothing"  # what a rematerialised block keeps: layers.checkpoint_policy
    # Mixed precision: parameters, optimiser state, normalisation statistics,
    # the cost heads' softmax / soft-argmin, the attention softmaxes, the sampler and the
    # loss stay float32; convolutions and matmuls run in this dtype.
    compute_dtype: str = "float32"

    def __post_init__(self):
        if self.max_disp % SIZE_MULTIPLE:
            raise ValueError(
                f"max_disp={self.max_disp} must be a multiple of 64: the H/16 volume has "
                f"max_disp/16 planes, which its hourglass halves twice"
            )
        if self.volume_max_disp % SIZE_MULTIPLE or 0 < self.volume_max_disp < self.max_disp:
            raise ValueError(
                f"volume_max_disp={self.volume_max_disp} must be 0 (max_disp) or a multiple "
                f"of 64 of at least max_disp={self.max_disp}")
        if self.refine_stride not in (1, 2, 4):
            raise ValueError(f"refine_stride must be 1, 2 or 4, got {self.refine_stride}")
        if self.conv3d_impl not in ("auto", "fast", "lax", "onednn"):
            raise ValueError("conv3d_impl must be 'auto', 'fast', 'lax' or 'onednn', got "
                             f"{self.conv3d_impl!r}")
        if self.conv2d_impl not in ("auto", "xla", "onednn"):
            raise ValueError("conv2d_impl must be 'auto', 'xla' or 'onednn', got "
                             f"{self.conv2d_impl!r}")
        if self.cond_norm not in ("none", "layer"):
            raise ValueError(f"cond_norm must be 'none' or 'layer', got {self.cond_norm!r}")
        if self.condition not in ("dini_and_cprime", "dini_only"):
            raise ValueError(f"condition must be 'dini_and_cprime' or 'dini_only', got "
                             f"{self.condition!r}")
        if not (isinstance(self.guided_sigma_r, (int, float)) and self.guided_sigma_r > 0):
            raise ValueError(f"guided_sigma_r must be a positive number (image units), got "
                             f"{self.guided_sigma_r!r}")
        if not (isinstance(self.guided_radius, int) and self.guided_radius >= 1):
            raise ValueError(f"guided_radius must be an integer >= 1 (low-resolution samples), "
                             f"got {self.guided_radius!r}")
        if self.attention not in ATTENTIONS:
            raise ValueError(f"attention must be one of {ATTENTIONS}, got {self.attention!r}")
        if self.refinement not in REFINEMENTS:
            raise ValueError(f"refinement must be one of {REFINEMENTS}, got {self.refinement!r}")
        if self.scales not in (1, 2, 3):
            raise ValueError(f"scales must be 1, 2 or 3, got {self.scales}")
        if self.remat_policy not in REMAT_POLICIES:
            raise ValueError(f"remat_policy must be one of {REMAT_POLICIES}, got "
                             f"{self.remat_policy!r}")
        if self.compute_dtype not in ("float32", "bfloat16"):
            raise ValueError(f"compute_dtype must be 'float32' or 'bfloat16', got "
                             f"{self.compute_dtype!r}")
        if self.norm not in ("batch", "group"):
            raise ValueError(f"norm must be 'batch' or 'group', got {self.norm!r}")
        if self.sap_input not in ("l4", "gwc"):
            raise ValueError(f"sap_input must be 'l4' or 'gwc', got {self.sap_input!r}")
        gwc = self.channels[1] + self.channels[2] + self.channels[3]
        if gwc % self.num_groups:
            raise ValueError(f"gwc feature of {gwc} channels does not split into "
                             f"{self.num_groups} groups")

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "ModelConfig":
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise ValueError(f"unknown model config fields: {sorted(unknown)}")
        kw = {k: (tuple(v) if isinstance(v, (list, tuple)) else v) for k, v in d.items()}
        return cls(**kw)

    @property
    def sap_channels(self) -> int:
        c = self.channels
        return c[3] if self.sap_input == "l4" else c[1] + c[2] + c[3]


@flax.struct.dataclass
class StereoOutputs:
    """What the network returns, the same structure in training and evaluation."""

    disp_init: jax.Array  # [K, B, H, W] initial disparities (K = model.scales), px, k=0 coarsest
    confidence: tuple  # K arrays [B, H/2^(s+1), W/2^(s+1)]: peak probability per scale
    condition: jax.Array  # [K, B, H/r, W/r, Cc]: Cat(C'^k, [left], [detail],
    # [guided - D_ini], norm(D_ini^k))
    saliency: Optional[jax.Array]  # [B, H/4, W/4, sap_channels]: the SAP map S of the left
    # image (None with condition="dini_only")
    guided: Optional[jax.Array] = None  # [K, B, H, W] px: the initial maps through guided
    # upsampling (model.cond_dini_guided), else None


class StereoDiffuer(nn.Module):
    cfg: ModelConfig

    def setup(self):
        c = self.cfg
        dt = jnp.dtype(c.compute_dtype)
        self.features = FeatureExtractor(c.stem_channels, c.channels, c.blocks,
                                         c.concat_channels, c.concat_hidden, c.norm, dt,
                                         c.remat, c.conv2d_impl)
        self.gammas = [Gamma(c.gamma_channels, c.conv3d_impl, c.remat, c.norm, dt,
                             c.remat_policy, name=f"gamma{k}") for k in range(c.scales)]
        if c.attention == "sap":
            self.sap = SAP(c.sap_channels, c.sap_scale_by_n, c.use_ssb, c.use_csb, dt)
        elif c.attention != "none":
            self.attention = make_attention(c.attention, dt)
        self.cross_attention = ConfidenceCrossAttention(c.key_dim, c.num_heads, c.cond_channels,
                                                        c.attention_residual, dt)
        # C' has no prescribed scale in the paper; its raw magnitude follows S, which grows
        # with training (hundreds to thousands when SSB's output was multiplied by N) and then
        # drowns y after the U-Net's stem. A per-pixel LayerNorm keeps every channel O(1).
        self.cond_layer_norm = nn.LayerNorm(name="cond_norm") if c.cond_norm == "layer" else None
        if c.refinement == "diffusion":
            self.unet = ConditionalUNet(c.unet_base, c.unet_mults, c.unet_res_blocks,
                                        c.unet_groups, c.time_dim, c.time_hidden, c.remat, dt,
                                        c.remat_policy, c.conv2d_impl)
        elif c.refinement == "cnn":
            self.refiner = CNNRefiner(c.unet_base, dt)
        elif c.refinement == "convgru":
            self.refiner = ConvGRURefiner(c.unet_base, dtype=dt)

    def __call__(self, left, right, train: bool = False) -> StereoOutputs:
        """left, right [B, H, W, 3] in [-1, 1] -> StereoOutputs."""
        c = self.cfg
        if left.shape != right.shape:
            raise ValueError(f"left {left.shape} and right {right.shape} differ")
        B, H, W, _ = left.shape
        if H % SIZE_MULTIPLE or W % SIZE_MULTIPLE:
            raise ValueError(f"input {H} x {W} is not a multiple of 64: pad with "
                             f"geometry.pad_to_multiple(x, 64)")
        # Both views through the shared extractor in one batch (BatchNorm sees 2B images).
        g, cf, l4 = self.features(jnp.concatenate([left, right], axis=0), train)
        gl, gr = g[:B], g[B:]
        cl, cr = cf[:B], cf[B:]

        K = c.scales
        volumes = []
        for k in range(K):  # k = 0 coarsest (pool 2^(K-1)) ... K - 1 finest (pool 1)
            f = 2 ** (K - 1 - k)
            dk = (c.volume_max_disp or c.max_disp) // (4 * f)
            volumes.append(combined_volume(avg_pool(gl, f), avg_pool(gr, f), avg_pool(cl, f),
                                           avg_pool(cr, f), dk, c.num_groups))
        costs = coarse_to_fine(self.gammas, volumes, train)

        disp_init, conf, guided = [], [], []
        for k, cost in enumerate(costs):
            d, p = soft_argmin(cost)
            disp_init.append(upsample_disparity(d, H, W))
            conf.append(p)
            if c.cond_dini_guided:  # scale k is H / (4 2^(K-1-k)); the factor is static
                guided.append(guided_upsample(d, left, c.guided_sigma_r, c.guided_radius,
                                              factor=4 * 2 ** (K - 1 - k)))
        disp_init = jnp.stack(disp_init)  # [K, B, H, W]
        guided = jnp.stack(guided) if guided else None

        hr, wr = H // c.refine_stride, W // c.refine_stride
        parts, s = [], None
        if c.condition == "dini_and_cprime" and c.refinement != "none":
            feat = l4[:B] if c.sap_input == "l4" else gl
            if c.attention == "sap":
                s = self.sap(feat)  # [B, H/4, W/4, C]
            elif c.attention == "none":
                s = feat
            else:
                s = self.attention(feat)
            h4, w4 = s.shape[1], s.shape[2]
            # One cross-attention call for the three confidence maps (scales stacked on batch).
            conf_q = jnp.concatenate([resize_map(p, h4, w4) for p in conf], axis=0)
            s_rep = jnp.concatenate([s] * K, axis=0)
            cprime = self.cross_attention(s_rep, conf_q)  # [K B, h4, w4, cond]
            if self.cond_layer_norm is not None:
                cprime = self.cond_layer_norm(cprime.astype(jnp.float32))
            cprime = cprime.astype(jnp.float32)  # the condition is float32 (small; see denoise)
            parts.append(resize_map(cprime, hr, wr).reshape(K, B, hr, wr, -1))
        dini = disp_init
        dnorm = normalize_disparity(dini, c.max_disp).reshape(K * B, H, W)
        dnorm = resize_map(dnorm, hr, wr).reshape(K, B, hr, wr, 1)
        if c.cond_image:
            # Ours, off in the paper's config: the left image at the U-Net's resolution in the
            # condition, the only full-resolution cue of where edges are (C' is H/4 upsampled).
            img = resize_map(left.astype(jnp.float32), hr, wr)
            parts.append(jnp.broadcast_to(img[None], (K,) + img.shape))
        if c.cond_dini_detail:
            d_px = resize_map(dini.reshape(K * B, H, W), hr, wr)
            parts.append(local_detail(d_px, c.detail_radii).reshape(K, B, hr, wr, -1))
        if c.cond_dini_guided:
            diff = resize_map((guided - dini).reshape(K * B, H, W), hr, wr)
            parts.append(diff.reshape(K, B, hr, wr, 1))
        condition = jnp.concatenate(parts + [dnorm], axis=-1)  # norm(D_ini) stays last
        return StereoOutputs(disp_init=disp_init, confidence=tuple(conf), condition=condition,
                             saliency=s, guided=guided)

    def init_all(self, left, right, train: bool = False):
        """Runs both methods once, so `init` creates every variable."""
        out = self(left, right, train)
        cond = out.condition[-1]
        if self.cfg.refinement != "diffusion":
            return out, self.refine(cond)
        y = jnp.zeros(cond.shape[:-1], cond.dtype)
        j = jnp.zeros((cond.shape[0],), jnp.int32)
        return out, self.denoise(y, j, cond)

    def refine(self, cond):
        """The non-diffusion operators: cond [N, h, w, Cc + 1] -> [T, N, h, w], the map in
        norm(D) space after each of the operator's T updates ("none": T = 1, norm(D_ini))."""
        if self.cfg.refinement == "none":
            return cond[None, ..., -1]
        if self.cfg.refinement == "cnn":
            return self.refiner(cond)[None]
        if self.cfg.refinement == "convgru":
            return self.refiner(cond)
        raise ValueError("refine() is for refinement 'none', 'cnn' or 'convgru'; the diffusion "
                         "refines through denoise() and the sampler")

    def denoise(self, y, j, cond):
        """y0_hat = f_theta(y^[j], j, x): y [N, h, w], j [N] int32, cond [N, h, w, Cc + 1].

        With `residual_y0` the U-Net predicts a correction to norm(D_ini), the condition's
        last channel (architecture.md 1.10); the model still outputs y0_hat.
        """
        out = self.unet(y, j, cond)
        if self.cfg.residual_y0:
            out = cond[..., -1] + out
        return out


def _window(d: jax.Array, r: int, init, op) -> jax.Array:
    """op-reduction of d [N, h, w] over the (2r + 1)^2 window centred on each pixel
    (edge-replicated borders)."""
    k = 2 * int(r) + 1
    p = jnp.pad(d, ((0, 0), (r, r), (r, r)), mode="edge")
    return jax.lax.reduce_window(p, init, op, (1, k, k), (1, 1, 1), "VALID")


def local_detail(d: jax.Array, radii: tuple) -> jax.Array:
    """d [N, h, w] -> [N, h, w, len(radii)]: d minus its mean over the (2r + 1)^2 window
    centred on each pixel, for each r (edge-replicated borders)."""
    return jnp.stack([d - _window(d, r, 0.0, jax.lax.add) / (2 * int(r) + 1) ** 2
                      for r in radii], axis=-1)


def _init_inputs(cfg: ModelConfig, height: int, width: int, batch: int):
    if height % SIZE_MULTIPLE or width % SIZE_MULTIPLE:
        raise ValueError(f"init size {height} x {width} must be a multiple of 64")
    x = jax.ShapeDtypeStruct((batch, height, width, 3), jnp.float32)
    return x, x


def init_model_variables(cfg: ModelConfig, key: jax.Array, height: int, width: int,
                         batch: int = 1) -> dict:
    """Initialises every variable (stereo part, SAP, attention, U-Net) at the given size."""
    nested = isinstance(key, jax.core.Tracer)  # inside jax.eval_shape or an outer jit
    return flax.core.unfreeze(model_initialiser(cfg, height, width, batch, nested=nested)(key))


def init_model_variables_abstract(cfg: ModelConfig, key: jax.Array, height: int, width: int,
                                  batch: int = 1) -> dict:
    """`init_model_variables`' value as ShapeDtypeStructs, from the trace of the same program
    (`model_initialiser(...).trace`), which a later `init_model_variables` call reuses."""
    return flax.core.unfreeze(model_initialiser(cfg, height, width, batch).trace(key).out_info)


@functools.lru_cache(maxsize=32)
def _jit_model_initialiser(cfg: ModelConfig, height: int, width: int, batch: int,
                           options: tuple):
    return jax.jit(model_init_fn(cfg, height, width, batch),
                   compiler_options=dict(options) or None)


def model_initialiser(cfg: ModelConfig, height: int, width: int, batch: int = 1, *,
                      nested: bool = False):
    """The jitted initialiser `key -> variables` of one network at one input size, kept for
    the process: a second state of the same network (another run's optimiser settings, a
    fresh module of `init_fresh`, an evaluation beside a run) neither traces nor compiles it
    again. Its program holds only the initialisers, the same whatever the input size, so the
    persistent compilation cache shares it across crop sizes and batches too.

    `nested`: for a call inside a trace (`jax.eval_shape`, an outer jit), which JAX refuses
    for a jit with compile options: the same function without them (on the tools' CPU path
    they are `runtime.xla_flags.INITIALISER_OPTIONS`; in the tests none, so both are one)."""
    options = () if nested else tuple(sorted((xla_flags.initialiser_options() or {}).items()))
    return _jit_model_initialiser(_initialiser_config(cfg), height, width, batch, options)


def _initialiser_config(cfg: ModelConfig) -> ModelConfig:
    """`cfg` with the fields the variables do not depend on at their defaults: remat (what
    the backward pass keeps) and the compute dtype (parameters are float32 either way) give
    the same initialiser program, so they share one, traced and compiled once."""
    return dataclasses.replace(cfg, remat=False, remat_policy=ModelConfig.remat_policy,
                               compute_dtype=ModelConfig.compute_dtype)


def model_init_fn(cfg: ModelConfig, height: int, width: int, batch: int = 1):
    """The initialiser `key -> variables` as a plain function (to jit or lower with other
    options: `benchmarks/compile_effort.py`)."""
    # Remat and the compute dtype change the forward and backward passes, not the
    # variables: initialised without them, the values are the same, and the initialiser is
    # one program (one compile, one cache entry) whatever a run uses.
    model = StereoDiffuer(_initialiser_config(cfg))
    left, right = _init_inputs(cfg, height, width, batch)
    # lazy_init traces the forward pass on shapes only and keeps just the initialisers: the
    # same values as `init` (same random streams), a quarter of its compile (smoke config:
    # 3.6 s against 12.4 s). Compiled, because the initialisers op by op take tens of seconds,
    # at the initialisers' optimisation level (runtime.xla_flags.INITIALISER_OPTIONS).

    def initialise(key):
        return model.lazy_init(key, left, right, method=StereoDiffuer.init_all)

    return initialise


def abstract_variables(cfg: ModelConfig, height: int = 256, width: int = 512, batch: int = 1):
    """The variable tree as ShapeDtypeStructs (`jax.eval_shape`; nothing is allocated)."""
    return jax.eval_shape(lambda k: init_model_variables(cfg, k, height, width, batch),
                          jax.random.PRNGKey(0))


def count_params(tree) -> int:
    """Number of scalars in a (possibly abstract) pytree."""
    return int(sum(int(np.prod(x.shape)) for x in jax.tree_util.tree_leaves(tree)))


COMPONENTS = {
    "backbone": ("features",),
    "regularization": tuple(f"gamma{k}" for k in range(NUM_SCALES)),
    "sap_attention": ("sap", "attention", "cross_attention", "cond_norm"),
    "unet": ("unet", "refiner"),  # the refinement operator: the U-Net, or a CNN / ConvGRU
}


def param_breakdown(params: Mapping) -> dict:
    """Parameter counts per component (backbone, regularization, sap_attention, unet, total)."""
    out = {}
    for name, keys in COMPONENTS.items():
        out[name] = sum(count_params(params[k]) for k in keys if k in params)
    out["total"] = count_params(params)
    if out["total"] != sum(out[n] for n in COMPONENTS):
        raise AssertionError(f"unassigned parameters: top-level keys {sorted(params)}")
    return out
