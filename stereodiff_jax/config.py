"""Loading `configs/*.py` files and turning them into the typed pieces the code uses.

A ConfigDict is read here and nowhere below the entry points: `parse_run(config)` checks a
training run's config once and returns `RunSettings` (the model, the training step, the
optimiser, the loop and its data, the evaluation sampler), which the training loop passes
down; `StepSettings.from_config` and `SamplerSettings.from_config` are the same parsers for
the tools that need only one piece (evaluation, export, memory estimates).
"""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import os
import sys
from typing import TYPE_CHECKING, Optional

import ml_collections

from stereodiff_jax.diffusion import schedule as sched_lib
from stereodiff_jax.models.stereodiffuer import ModelConfig

if TYPE_CHECKING:
    from stereodiff_jax.data.pipeline import Augment


def packaged_configs_dir() -> str:
    """The folder of the `configs` package installed with stereodiff-jax."""
    import configs

    return os.path.dirname(os.path.abspath(configs.__file__))


def resolve_config_path(value: str) -> str:
    """A config argument -> a file: an existing path as given, else a packaged config named
    by its file name ("small", "small.py" or "configs/small.py"), so the command-line tools
    work from any folder after `pip install`."""
    if os.path.isfile(value):
        return os.path.abspath(value)
    name = os.path.basename(value)
    if not name.endswith(".py"):
        name += ".py"
    try:
        candidate = os.path.join(packaged_configs_dir(), name)
    except ImportError:
        candidate = None
    if candidate and os.path.isfile(candidate) and os.path.dirname(value) in ("", "configs"):
        return candidate
    known = ""
    if candidate:
        known = ", ".join(sorted(os.path.splitext(f)[0] for f in os.listdir(
            os.path.dirname(candidate)) if f.endswith(".py") and not f.startswith("_")))
    raise FileNotFoundError(f"config file {os.path.abspath(value)} does not exist"
                            + (f"; packaged configs: {known}" if known else ""))


def load_config(path: str) -> ml_collections.ConfigDict:
    """Imports a config file (a path, or a packaged config's name) and returns its
    `get_config()`.

    The folder above the file's folder goes on sys.path, so a config may import its parent
    config as `from configs import default`.
    """
    path = resolve_config_path(path)
    root = os.path.dirname(os.path.dirname(path))
    if root not in sys.path:
        sys.path.insert(0, root)
    name = "_stereodiff_config_" + os.path.splitext(os.path.basename(path))[0]
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    if not hasattr(module, "get_config"):
        raise ValueError(f"config file {path} defines no get_config()")
    config = module.get_config()
    kept = drop_removed_options(config.to_dict(), f"config file {path}")
    for section, fields in config.items():
        if isinstance(fields, ml_collections.ConfigDict):
            for field in [f for f in fields if f not in kept[section]]:
                del fields[field]
    return config


# Options that were measured, not adopted and then removed from the code (each is described,
# with what it measured, in docs/experiments.md; commit 4385027 is the last that has them).
# A config, checkpoint or weights folder written before still reads when it holds the value
# that is the code's behaviour now; any other value is refused by name. `ANY`: the option
# only parametrised a removed one, so every value reads.
ANY = object()
REMOVED_OPTIONS = {
    ("model", "cond_warp"): False,
    ("model", "cond_dini_extremes"): False,
    ("model", "extreme_radii"): ANY,
    ("model", "residual_base"): "initial",
    ("model", "target"): "disparity",
    ("model", "residual_scale"): ANY,
    ("model", "stop_grad_dini"): False,
    ("model", "condition_grad_scale"): 1.0,
    ("diffusion", "train_sampler_index_fraction"): 0.0,
    ("diffusion", "train_sampler_inputs"): False,
    ("diffusion", "train_sampler_chain"): False,
    ("diffusion", "train_perturb"): ANY,
    ("diffusion", "train_perturb_initial_fraction"): 0.0,
    ("train", "refine_edge_weight"): 0.0,
    ("train", "refine_mse_weight"): 0.0,
    ("train", "refine_stage_steps"): 0,
    ("model", "fine_stage"): False,
    ("model", "fine_radius"): ANY,
    ("model", "fine_step"): ANY,
    ("model", "fine_channels"): ANY,
    ("train", "fresh_lr_scale"): 1.0,
    ("data", "natural_plain_background"): 0.0,
    ("data", "natural_plain_objects"): 0.0,
}
REMOVED_IN = "4385027"
# The options removed after REMOVED_IN, and the last commit that has each.
REMOVED_LATER = {("model", f): "5200a88" for f in ("fine_stage", "fine_radius", "fine_step",
                                                    "fine_channels")}
REMOVED_LATER[("train", "fresh_lr_scale")] = "5200a88"
# both plain-wall runs (configs/small_plain.py, small_plain2.py) are in 64b2e25
REMOVED_LATER.update({("data", f): "64b2e25" for f in ("natural_plain_background",
                                                       "natural_plain_objects")})


def drop_removed_options(config: dict, where: str) -> dict:
    """A config as a dict, without the removed options it names at the kept behaviour's value
    (a copy); a removed option at another value raises ValueError naming it and `where`."""
    out = {k: (dict(v) if isinstance(v, dict) else v) for k, v in config.items()}
    for (section, field), keep in REMOVED_OPTIONS.items():
        sec = out.get(section)
        if not isinstance(sec, dict) or field not in sec:
            continue
        value = sec.pop(field)
        if keep is not ANY and value != keep:
            raise ValueError(
                f"{where}: {section}.{field} = {value!r} is an option that was removed from "
                f"stereodiff-jax (only {keep!r}, the behaviour kept, reads); commit "
                f"{REMOVED_LATER.get((section, field), REMOVED_IN)} is the last that has it "
                f"(docs/experiments.md)")
    return out


def model_config(config: ml_collections.ConfigDict) -> ModelConfig:
    """The hashable architecture description of a config."""
    return ModelConfig.from_dict(config.model.to_dict())


def config_to_json(config: ml_collections.ConfigDict) -> str:
    return json.dumps(config.to_dict(), sort_keys=True, default=list)


def parse_overrides(items) -> tuple:
    """["a.b=VALUE", ...] -> (("a.b", value), ...); VALUE is a Python literal when it parses
    as one (3, 1e-3, (64, 128), False), else the string itself."""
    import ast

    out = []
    for item in items:
        field, sep, value = item.partition("=")
        if not sep or not field:
            raise ValueError(f"override {item!r} is not FIELD=VALUE")
        try:
            v = ast.literal_eval(value)
        except (ValueError, SyntaxError):
            v = value
        out.append((field, v))
    return tuple(out)


def apply_overrides(config: ml_collections.ConfigDict, overrides) -> None:
    """Sets each ("a.b.c", value) of `overrides` on the config; an unknown field is an error."""
    for field, value in overrides:
        node = config
        *parents, leaf = field.split(".")
        for p in parents:
            node = node[p]
        if leaf not in node:
            raise KeyError(f"override {field}: the config has no such field")
        node[leaf] = value


# ---------------------------------------------------------------------------------------------
# Typed settings

LOSSES = ("mse", "smooth_l1")
# What the training step noises into y^[j] (diffusion.train_noised): "target" (the paper's
# forward process, q(y^[j] | y0)) or "initial" (ours: the initial map in the diffusion's
# space, norm(D_ini) without gradient; the U-Net still predicts y0).
NOISED = ("target", "initial")
TRAINABLE = ("all", "refinement")
LR_SCHEDULES = ("piecewise", "cosine")


def _refine_window(config: ml_collections.ConfigDict) -> tuple:
    """diffusion.train_refine_window checked against the crop, the refinement stride and
    the U-Net's depth: () for the whole crop, else (h, w) in pixels."""
    window = tuple(int(v) for v in config.diffusion.get("train_refine_window", ()) or ())
    if not window:
        return ()
    name = f"diffusion.train_refine_window {window}"
    crop = tuple(int(v) for v in config.train.crop_size)
    if len(window) != 2 or min(window) <= 0:
        raise ValueError(f"{name} must be () or two positive sizes (h, w)")
    if window[0] > crop[0] or window[1] > crop[1]:
        raise ValueError(f"{name} is larger than train.crop_size {crop}")
    if str(config.model.get("refinement", "diffusion")) != "diffusion":
        raise ValueError(f"{name} needs model.refinement = 'diffusion'")
    r = int(config.model.get("refine_stride", 1))
    multiple = r * 2 ** (len(tuple(config.model.unet_mults)) - 1)
    if window[0] % multiple or window[1] % multiple:
        raise ValueError(f"{name} must be a multiple of {multiple} (model.refine_stride {r} "
                         f"times the U-Net's downsampling)")
    return window if window != crop else ()


@dataclasses.dataclass(frozen=True)
class StepSettings:
    """The static part of a training step (hashable)."""

    model: ModelConfig
    num_timesteps: int = 1000
    cosine_s: float = 0.008
    refine_scales: tuple = (0, 1, 2)
    loss_weights: tuple = (0.5, 0.7, 1.0)
    init_loss: str = "mse"
    refine_loss: str = "mse"
    ema_decay: float = 0.0
    noised: str = "target"
    start: str = "noise"
    clip_y0: bool = True
    trainable: str = "all"
    refine_window: tuple = ()  # (h, w) px: the U-Net trains on a random window of the crop
    refine_lr_scale: float = 1.0  # the refinement modules' learning rate over the stereo part's

    @classmethod
    def from_config(cls, config: ml_collections.ConfigDict) -> "StepSettings":
        scales = tuple(int(k) for k in config.diffusion.train_refine_scales)
        if not scales or any(k not in (0, 1, 2) for k in scales) or len(set(scales)) != len(scales):
            raise ValueError(f"diffusion.train_refine_scales must be distinct values of (0, 1, 2), "
                             f"got {scales}")
        t = config.train
        # With fewer pyramid scales (model.scales = K < 3) the config's indices and weights
        # (written for three scales, 0 coarsest) are re-indexed from the finest: scale k of
        # the three is k - (3 - K) of the K that exist; scales that do not exist are dropped.
        n_scales = int(config.model.get("scales", 3))
        drop = 3 - n_scales
        scales = tuple(k - drop for k in scales if k >= drop)
        if str(config.model.get("refinement", "diffusion")) == "none":
            scales = ()  # the initial maps are the output: no refined loss terms
        elif not scales:
            raise ValueError(f"diffusion.train_refine_scales {tuple(config.diffusion.train_refine_scales)} "
                             f"names none of the {n_scales} scales that exist (model.scales)")
        weights = tuple(float(w) for w in t.loss_weights)[drop:]
        for field in ("init_loss", "refine_loss"):
            if t.get(field, "mse") not in LOSSES:
                raise ValueError(f"train.{field} must be one of {LOSSES}, got {t.get(field)!r}")
        decay = float(t.get("ema_decay", 0.0))
        if not 0.0 <= decay < 1.0:
            raise ValueError(f"train.ema_decay must be in [0, 1), got {decay}")
        d = config.diffusion
        noised = str(d.get("train_noised", "target"))
        if noised not in NOISED:
            raise ValueError(f"diffusion.train_noised must be one of {NOISED}, got {noised!r}")
        trainable = str(t.get("trainable", "all"))
        if trainable not in TRAINABLE:
            raise ValueError(f"train.trainable must be one of {TRAINABLE}, got {trainable!r}")
        window = _refine_window(config)
        lr_scale = float(t.get("refine_lr_scale", 1.0))
        if not 0.0 <= lr_scale < float("inf"):
            raise ValueError(f"train.refine_lr_scale must be a finite number >= 0, got "
                             f"{t.get('refine_lr_scale')!r}")
        return cls(model=model_config(config),
                   num_timesteps=int(config.diffusion.num_timesteps),
                   cosine_s=float(config.diffusion.cosine_s),
                   refine_scales=scales,
                   loss_weights=weights,
                   init_loss=str(t.get("init_loss", "mse")),
                   refine_loss=str(t.get("refine_loss", "mse")),
                   ema_decay=decay,
                   noised=noised, start=str(d.start), clip_y0=bool(d.clip_y0),
                   trainable=trainable, refine_window=window, refine_lr_scale=lr_scale)


@dataclasses.dataclass(frozen=True)
class SamplerSettings:
    """The static part of `inference.predict_padded` (hashable)."""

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


@dataclasses.dataclass(frozen=True)
class OptimizerSettings:
    """Adam and its learning-rate schedule (config.train's optimiser fields)."""

    schedule: str = "piecewise"
    learning_rate: float = 1e-3
    num_steps: int = 1
    warmup_steps: int = 0
    lr_final_fraction: float = 0.0
    steps_per_epoch: int = 1
    lr_decay: float = 0.5
    lr_boundaries_epochs: tuple = ()
    adam_b1: float = 0.9
    adam_b2: float = 0.999

    @classmethod
    def from_config(cls, config: ml_collections.ConfigDict) -> "OptimizerSettings":
        t = config.train
        kind = str(t.get("lr_schedule", "piecewise"))
        if kind not in LR_SCHEDULES:
            raise ValueError(f"train.lr_schedule must be one of {LR_SCHEDULES}, got {kind!r}")
        out = cls(schedule=kind, learning_rate=float(t.learning_rate),
                  num_steps=int(t.num_steps), warmup_steps=int(t.get("warmup_steps", 0)),
                  lr_final_fraction=float(t.get("lr_final_fraction", 0.0)),
                  steps_per_epoch=int(t.get("steps_per_epoch", 1)),
                  lr_decay=float(t.get("lr_decay", 0.5)),
                  lr_boundaries_epochs=tuple(int(e) for e in t.get("lr_boundaries_epochs", ())),
                  adam_b1=float(t.adam_b1), adam_b2=float(t.adam_b2))
        if kind == "cosine" and not 0 <= out.warmup_steps < out.num_steps:
            raise ValueError(f"train.warmup_steps={out.warmup_steps} must be in "
                             f"[0, num_steps={out.num_steps})")
        return out


@dataclasses.dataclass(frozen=True)
class LoopSettings:
    """What the training loop itself reads: sizes, intervals, where it starts, its loader."""

    batch_size: int
    crop_size: tuple
    num_steps: int
    log_every_steps: int
    checkpoint_every_steps: int
    eval_every_steps: int
    keep_checkpoints: int
    seed: int
    init_from: str = ""
    init_fresh: tuple = ()
    worker_count: int = 0
    read_threads: int = 1
    read_buffer: int = 8
    scene_reuse: int = 1
    photometric: float = 0.0
    augment: Optional[Augment] = None
    val_size: int = 0

    @classmethod
    def from_config(cls, config: ml_collections.ConfigDict) -> "LoopSettings":
        from stereodiff_jax.data.pipeline import Augment  # (grain and OpenCV: only for training)

        t, d = config.train, config.data
        photometric = float(d.get("photometric", 0.0))
        if photometric < 0:
            raise ValueError(f"config.data.photometric = {photometric} must be >= 0 "
                             "(0: no photometric jitter)")
        scene_reuse = int(d.get("scene_reuse", 1))
        if scene_reuse < 1:
            raise ValueError(f"config.data.scene_reuse = {scene_reuse} must be >= 1 (1: each "
                             "scene once)")
        try:
            aug = Augment(scale=tuple(float(v) for v in d.get("aug_scale", (0.0, 0.0))),
                          stretch=float(d.get("aug_stretch", 0.0)),
                          color=float(d.get("aug_color", 0.0)),
                          noise_blur=float(d.get("aug_noise_blur", 0.0)),
                          eraser=float(d.get("aug_eraser", 0.0)))
        except ValueError as e:
            raise ValueError(f"config.data: {e}") from None
        return cls(batch_size=int(t.batch_size),
                   crop_size=tuple(int(v) for v in t.crop_size),
                   num_steps=int(t.num_steps),
                   log_every_steps=int(t.log_every_steps),
                   checkpoint_every_steps=int(t.checkpoint_every_steps),
                   eval_every_steps=int(t.get("eval_every_steps", 0)),
                   keep_checkpoints=int(t.keep_checkpoints),
                   seed=int(config.seed),
                   init_from=str(t.get("init_from", "") or ""),
                   init_fresh=tuple(str(k) for k in t.get("init_fresh", ())),
                   worker_count=int(d.worker_count),
                   read_threads=int(d.get("read_threads", 1)),
                   read_buffer=int(d.get("read_buffer", 8)),
                   scene_reuse=scene_reuse, photometric=photometric,
                   augment=aug if aug.spatial or aug.views else None,
                   val_size=int(d.val_size))


@dataclasses.dataclass(frozen=True)
class RunSettings:
    """A training run's config, parsed and checked once (`parse_run`). `config` is the
    ConfigDict itself, kept as the record a checkpoint stores and compares."""

    model: ModelConfig
    step: StepSettings
    optimizer: OptimizerSettings
    loop: LoopSettings
    sampler: SamplerSettings  # the evaluation's (diffusion.num_steps steps)
    config: ml_collections.ConfigDict = dataclasses.field(compare=False, repr=False)


def parse_run(config: ml_collections.ConfigDict) -> RunSettings:
    """Every typed piece of a training run's config; a wrong value is refused here, naming
    its field."""
    step = StepSettings.from_config(config)
    return RunSettings(model=step.model, step=step,
                       optimizer=OptimizerSettings.from_config(config),
                       loop=LoopSettings.from_config(config),
                       sampler=SamplerSettings.from_config(config,
                                                           int(config.diffusion.num_steps)),
                       config=config)
