"""Train state, optimiser and the pure, jit-compiled training step.

One step (architecture.md 1.14): run the stereo part (BatchNorm on batch statistics),
build the conditions of the refined scales, draw one schedule index and one noise field per
example and per refined scale, noise the target in closed form, make ONE U-Net call on the
stacked [K' B] batch, and minimise the six-term loss with Adam.

Target: y0 = norm(clip(gt, 0, D)); where gt is invalid the target is filled with the initial
map's own value norm(D_ini^k) without gradient, so the forward process sees a dense map (those
pixels are not in the loss).
"""

from __future__ import annotations

import functools
from typing import Any

import jax
import jax.numpy as jnp
import ml_collections
import optax
from flax.training import train_state
from jax.flatten_util import ravel_pytree

from stereodiff_jax.diffusion import schedule as sched_lib
# StepSettings is defined with the other typed settings in config.py (read from here too).
from stereodiff_jax.config import OptimizerSettings, StepSettings, parse_run
from stereodiff_jax.train.losses import stereodiffuer_loss, training_valid_mask
from stereodiff_jax.models.cost_volume import avg_pool
from stereodiff_jax.models.refiners import update_weights
from stereodiff_jax.models.regression import (
    denormalize_disparity,
    normalize_disparity,
    resize_map,
)
from stereodiff_jax.models.stereodiffuer import (
    StereoDiffuer,
    init_model_variables,
    init_model_variables_abstract,
)


class TrainState(train_state.TrainState):
    """flax's TrainState with the batch statistics and the EMA, and Adam's state over one
    vector: `opt_state` is `tx.init(flat_params(params))`, so its moments are two vectors
    in the order of `params`' leaves (see `train_step`)."""
    batch_stats: Any = None
    ema_params: Any = None  # exponential moving average of params (None when train.ema_decay = 0)


def flat_params(tree) -> jax.Array:
    """Every array of a parameter tree as one vector, in the tree's leaf order (what
    `TrainState.opt_state` is kept over)."""
    return ravel_pytree(tree)[0]


def flat_optimizer_state(opt_state, params):
    """An Adam state kept per parameter array (checkpoints written before the state became
    one vector) as the state over `flat_params(params)`: every subtree shaped like `params`
    (the moments) becomes one vector; counts and hyperparameters are kept."""
    treedef = jax.tree_util.tree_structure(params)

    def per_array(x):
        return jax.tree_util.tree_structure(x) == treedef

    return jax.tree_util.tree_map(lambda x: flat_params(x) if per_array(x) else x, opt_state,
                                  is_leaf=per_array)


def inference_variables(state: TrainState) -> dict:
    """The variables to evaluate with: the EMA parameters when the run keeps them."""
    params = state.params if state.ema_params is None else state.ema_params
    return {"params": params, "batch_stats": state.batch_stats}


# The refinement operators' modules: the diffusion U-Net, or the CNN / ConvGRU refiner.
REFINEMENT_OPERATORS = ("unet", "refiner")
# What train.trainable = "refinement" updates: SAP (or the attention module in its place), the
# cross-attention, the condition's norm and the refinement operator; the stereo part
# (features, the regularisers) is held fixed.
REFINEMENT_MODULES = ("sap", "attention", "cross_attention", "cond_norm") + REFINEMENT_OPERATORS


def _hold_fixed(params, trainable: str):
    """params with the modules outside `trainable` behind stop_gradient: their gradients are
    exact zeros (so Adam, started from zero moments, leaves them unchanged) and XLA drops
    their backward pass."""
    if trainable == "all":
        return params
    return {k: (v if k in REFINEMENT_MODULES else jax.tree_util.tree_map(jax.lax.stop_gradient, v))
            for k, v in params.items()}


def _refinement_update_scale(params, scale: float) -> jax.Array:
    """`scale` for every element of the REFINEMENT_MODULES, 1 elsewhere, in `flat_params`
    order (`train.refine_lr_scale`): Adam's update is the learning rate times a function of
    the moments, so scaling it gives those modules their own rate."""
    def per_leaf(path, x):
        return jnp.full(x.shape, scale if path[0].key in REFINEMENT_MODULES else 1.0, x.dtype)

    return flat_params(jax.tree_util.tree_map_with_path(per_leaf, params))


def learning_rate_schedule(opt) -> optax.Schedule:
    """The learning rate against the optimiser step (`opt`: OptimizerSettings, or a config).

    "piecewise" (the paper): lr multiplied by lr_decay once the 0-based epoch reaches each
    boundary. "cosine" (ours, for short CPU budgets): linear warm-up over
    `train.warmup_steps`, then cosine decay to `lr * train.lr_final_fraction` at
    `train.num_steps`.
    """
    if isinstance(opt, ml_collections.ConfigDict):
        opt = OptimizerSettings.from_config(opt)
    if opt.schedule == "piecewise":
        bounds = {e * opt.steps_per_epoch: opt.lr_decay for e in opt.lr_boundaries_epochs}
        return optax.piecewise_constant_schedule(opt.learning_rate, bounds)
    lr, warm = opt.learning_rate, opt.warmup_steps
    return optax.warmup_cosine_decay_schedule(0.0 if warm else lr, lr, warm, opt.num_steps,
                                              end_value=lr * opt.lr_final_fraction)


def make_optimizer(opt) -> optax.GradientTransformation:
    """Adam with `learning_rate_schedule(opt)` (`opt`: OptimizerSettings, or a config)."""
    if isinstance(opt, ml_collections.ConfigDict):
        opt = OptimizerSettings.from_config(opt)
    return optax.inject_hyperparams(optax.adam)(
        learning_rate=learning_rate_schedule(opt), b1=opt.adam_b1, b2=opt.adam_b2)


def create_train_state(run, key: jax.Array) -> TrainState:
    """Initialises parameters at the run's crop size and the Adam state (`run`:
    RunSettings, or a config).

    Two compiled programs. The network's initialiser (`models.stereodiffuer.
    model_initialiser`) is kept per network for the process and is the same program at every
    crop size, so another state of the same network (other optimiser settings, a resumed or
    evaluated run beside it) neither traces nor compiles it again; it is compiled at the
    initialisers' optimisation level on CPU (`runtime.xla_flags.INITIALISER_OPTIONS`: the
    same values, a third of the compile). The state around the variables (the optimiser's
    zeros, the EMA's copy) is one small program: built op by op, they would each compile a
    small program per parameter shape (about 100 for the smoke config)."""
    run, (h, w), assemble = _state_parts(run)
    return assemble(init_model_variables(run.model, key, h, w))


def abstract_train_state(run, key: jax.Array) -> TrainState:
    """`create_train_state(run, key)` as ShapeDtypeStructs (what a restore needs). The
    network's initialiser is traced as the top-level program `create_train_state` calls, so
    a fresh state afterwards reuses that trace."""
    run, (h, w), assemble = _state_parts(run)
    return jax.eval_shape(assemble, init_model_variables_abstract(run.model, key, h, w))


def _state_parts(run):
    """(RunSettings, the crop size the network is initialised at, the state's assembler)."""
    if isinstance(run, ml_collections.ConfigDict):
        run = parse_run(run)
    return (run, tuple(run.loop.crop_size),
            _state_assembler(run.model, run.optimizer, run.step.ema_decay > 0))


@functools.lru_cache(maxsize=32)
def _state_assembler(cfg, opt: OptimizerSettings, ema: bool):
    tx = make_optimizer(opt)

    @jax.jit
    def assemble(variables):
        params = variables["params"]
        # A strong int32 step: a Python 0 is weakly typed, the step after an update is not,
        # and the jitted step would compile twice.
        return TrainState(
            step=jnp.asarray(0, jnp.int32),
            apply_fn=StereoDiffuer(cfg).apply,
            params=params,
            tx=tx,
            opt_state=tx.init(flat_params(params)),
            batch_stats=variables.get("batch_stats", {}),  # {} (not FrozenDict): what apply returns
            ema_params=jax.tree_util.tree_map(jnp.copy, params) if ema else None,
        )

    return assemble


def start_from(state: TrainState, variables: dict, fresh: tuple = ()) -> TrainState:
    """A fresh state with the previous stage's variables (`train.init_from`): parameters,
    batch statistics and, when the run keeps an EMA, the EMA too. (The EMA left at the random
    initialisation would weigh it into the weights evaluated after the first steps: 10 % after
    step 1 with the warmed-up decay.) The optimiser state stays fresh.

    Top-level modules named in `fresh` (`train.init_fresh`, e.g. ("unet",)) keep the state's
    own initialisation; every other module is taken from `variables`, whose shapes must match.
    """
    fresh = tuple(fresh)
    unknown = [k for k in fresh if k not in state.params]
    if unknown:
        raise ValueError(f"train.init_fresh names {unknown}, not top-level modules of this "
                         f"model ({sorted(state.params)})")

    def merged(mine, loaded, what):
        out = {}
        for k, v in mine.items():
            if k in fresh:
                out[k] = v
                continue
            if k not in loaded:
                raise ValueError(f"init_from: the checkpoint has no {what} for module {k!r}")
            got = jax.tree_util.tree_map(jnp.shape, loaded[k])
            want = jax.tree_util.tree_map(jnp.shape, v)
            if got != want:
                raise ValueError(f"init_from: module {k!r} has other {what} shapes in the "
                                 f"checkpoint than in this model; name it in "
                                 f"train.init_fresh to start it fresh")
            out[k] = loaded[k]
        return out

    params = variables["params"]
    stats = variables.get("batch_stats", {})
    if fresh:
        params = merged(dict(state.params), params, "parameter")
        stats = merged(dict(state.batch_stats), stats, "batch statistics")
    ema = None if state.ema_params is None else jax.tree_util.tree_map(jnp.copy, params)
    return state.replace(params=params, batch_stats=stats, ema_params=ema)


def normalize_images(x: jax.Array) -> jax.Array:
    """uint8 [0, 255] (or float in [0, 255]) -> float32 [-1, 1]."""
    return x.astype(jnp.float32) / 127.5 - 1.0


def compute_loss(params, batch_stats, batch, key, settings: StepSettings, train: bool = True):
    """Forward pass and loss; returns (loss, (metrics, new_batch_stats))."""
    cfg = settings.model
    model = StereoDiffuer(cfg)
    params = _hold_fixed(params, settings.trainable)
    left, right = normalize_images(batch["left"]), normalize_images(batch["right"])
    gt = batch["disp"].astype(jnp.float32)
    valid = training_valid_mask(gt, cfg.max_disp, batch.get("valid"))
    variables = {"params": params, "batch_stats": batch_stats}
    if train:
        out, updates = model.apply(variables, left, right, train=True, mutable=["batch_stats"])
        new_stats = updates.get("batch_stats", batch_stats)
    else:
        out = model.apply(variables, left, right, train=False)
        new_stats = batch_stats
    B, H, W = gt.shape
    ks = settings.refine_scales
    kb = len(ks) * B
    r = cfg.refine_stride
    hr, wr = H // r, W // r
    if cfg.refinement != "diffusion":
        cond = out.condition[jnp.asarray(ks)].reshape(kb, hr, wr, -1) if ks else None
        return _refiner_loss(model, variables, out, cond, gt, valid, settings, new_stats)

    dini = out.disp_init[jnp.asarray(ks)]  # [K', B, H, W]
    gt_t = normalize_disparity(jnp.clip(jnp.where(valid, gt, 0.0), 0.0, cfg.max_disp)[None],
                               cfg.max_disp)
    fill = jax.lax.stop_gradient(normalize_disparity(dini, cfg.max_disp))
    y0 = jnp.where(valid[None], gt_t, fill).reshape(kb, H, W)
    if r > 1:
        y0 = avg_pool(y0[..., None], r)[..., 0]
    cond = out.condition[jnp.asarray(ks)].reshape(kb, hr, wr, -1)
    gt_ref, valid_ref = gt, valid  # what the refined terms are scored on
    out_hw = (H, W)  # ... and their size
    if settings.refine_window:
        # Ours (diffusion.train_refine_window): the U-Net sees a random window of each
        # example, the same window at every refined scale; the stereo part and its initial
        # terms keep the whole crop. The U-Net is about 37 % of the small config's step.
        offsets = _window_offsets(jax.random.fold_in(key, 1), B, (hr, wr),
                                  tuple(v // r for v in settings.refine_window))
        win = functools.partial(_take_windows, offsets=offsets, size=settings.refine_window,
                                stride=r, rows=len(ks))
        cond, y0 = win(cond, scale=1), win(y0, scale=1)
        gt_ref, valid_ref = win(gt, scale=r, rows=1), win(valid, scale=r, rows=1)
        out_hw = settings.refine_window

    schedule = sched_lib.cosine_schedule(settings.num_timesteps, settings.cosine_s)
    kj, ke = jax.random.split(key)
    j = jax.random.randint(kj, (kb,), 0, settings.num_timesteps, dtype=jnp.int32)
    eps = jax.random.normal(ke, y0.shape, y0.dtype)
    if settings.noised == "initial":
        # Ours: y^[j] = sqrt(abar_j) norm(D_ini) + sqrt(1 - abar_j) eps, so at the
        # top index training sees exactly the sampler's "dini" start and at no index does y
        # hold the target. With the target noised, the U-Net learns to read the target out of
        # y at small j, and in the sampler y holds its own estimate instead (exposure bias):
        # 4 steps were worse than 1 (frozen-stereo probe, held-out EPE: initial 1.436 px;
        # target noised 1.393 after 1 step, 1.507 after 4; initial noised 1.315 / 1.312).
        y0_in = jax.lax.stop_gradient(cond[..., -1])
    else:
        y0_in = y0
    y_j = sched_lib.q_sample(schedule, y0_in, j, eps)
    y0_hat = model.apply(variables, y_j, j, cond, method=StereoDiffuer.denoise)
    d_ref = denormalize_disparity(resize_map(y0_hat, *out_hw), cfg.max_disp).reshape(
        (len(ks), B) + out_hw)

    loss, terms = stereodiffuer_loss(out.disp_init, d_ref, gt, valid, refine_scales=ks,
                                     weights=settings.loss_weights, init_loss=settings.init_loss,
                                     refine_loss=settings.refine_loss, ref_gt=gt_ref,
                                     ref_valid=valid_ref)
    return loss, (_metrics(loss, terms, out.disp_init, d_ref, gt, valid, ks,
                           "epe_ref_teacher_forced", gt_ref, valid_ref), new_stats)


def _window_offsets(key, batch: int, size: tuple, window: tuple) -> jax.Array:
    """[batch, 2] uniform (row, column) offsets of a `window` inside `size` (same units)."""
    hi = jnp.asarray([size[0] - window[0] + 1, size[1] - window[1] + 1], jnp.int32)
    return jax.random.randint(key, (batch, 2), 0, hi, dtype=jnp.int32)


def _take_windows(x, *, offsets, size, stride, rows, scale):
    """The windows of `offsets` (at the refinement's resolution) cut from `x`
    [rows * B, h, w, ...] (each of the `rows` blocks of B examples alike), at `scale`
    times that resolution: [rows * B, size / stride * scale, ...]."""
    b = offsets.shape[0]
    wh, ww = size[0] // stride * scale, size[1] // stride * scale
    xb = x.reshape((rows, b) + x.shape[1:])

    def one(xi, o):
        start = (o[0] * scale, o[1] * scale) + (0,) * (xi.ndim - 2)
        return jax.lax.dynamic_slice(xi, start, (wh, ww) + xi.shape[2:])

    out = jax.vmap(jax.vmap(one), in_axes=(0, None))(xb, offsets)
    return out.reshape((rows * b,) + out.shape[2:])


def _metrics(loss, terms, disp_init, d_ref_finest_rows, gt, valid, ks, ref_name,
             gt_ref=None, valid_ref=None):
    """The logged metrics: the loss terms, the loss, the finest initial map's EPE, the
    refined EPE of the finest scale when it is refined (`d_ref_finest_rows` [K', B, H, W],
    scored on `gt_ref` / `valid_ref` when the refinement saw a window), and the valid
    fraction."""
    finest = disp_init.shape[0] - 1

    def epe(d, g, v):
        return jnp.sum(jnp.where(v, jnp.abs(d - g), 0)) / jnp.maximum(jnp.sum(v), 1)

    metrics = dict(terms)
    metrics["loss"] = loss
    metrics["epe_init"] = epe(disp_init[finest], gt, valid)
    if finest in ks:
        metrics[ref_name] = epe(d_ref_finest_rows[ks.index(finest)],
                                gt if gt_ref is None else gt_ref,
                                valid if valid_ref is None else valid_ref)
    metrics["valid_fraction"] = jnp.mean(valid.astype(jnp.float32))
    return metrics


def _refiner_loss(model, variables, out, cond, gt, valid, settings, new_stats):
    """The loss of the non-diffusion refinement operators (the refinement-strategies table): the same initial terms;
    refined terms on the operator's output ("cnn": its one update; "convgru": every update,
    weighted gamma^(T - t) as RAFT trains its updates, since each update is an output that
    later ones build on; "none": no refined terms)."""
    cfg = settings.model
    B, H, W = gt.shape
    ks = settings.refine_scales
    if cfg.refinement == "none":
        d_ref, weights = jnp.zeros((1, 0, B, H, W), jnp.float32), (1.0,)
    else:
        maps = model.apply(variables, cond, method=StereoDiffuer.refine)  # [T, K' B, h, w]
        T = maps.shape[0]
        d_ref = denormalize_disparity(resize_map(maps.reshape((T * len(ks) * B,) + maps.shape[2:]),
                                                 H, W), cfg.max_disp)
        d_ref = d_ref.reshape(T, len(ks), B, H, W)
        weights = update_weights(T) if cfg.refinement == "convgru" else (1.0,)
    loss, terms = stereodiffuer_loss(out.disp_init, d_ref, gt, valid, refine_scales=ks,
                                     weights=settings.loss_weights, init_loss=settings.init_loss,
                                     refine_loss=settings.refine_loss, update_weights=weights)
    # the last update is the operator's output
    return loss, (_metrics(loss, terms, out.disp_init, d_ref[-1], gt, valid, ks, "epe_ref"),
                  new_stats)


def ema_update(ema, params, step, decay: float):
    """ema <- d ema + (1 - d) params with d = min(decay, (1 + step) / (10 + step)).

    The warm-up of d (as diffusion codebases do) keeps the average from remembering the
    random initialisation for ~1 / (1 - decay) steps; `step` is the step count before this
    update (0 for the first).
    """
    t = jnp.asarray(step, jnp.float32)
    d = jnp.minimum(decay, (1.0 + t) / (10.0 + t))
    return jax.tree_util.tree_map(lambda e, p: d * e + (1.0 - d) * p, ema, params)


def train_step(state: TrainState, batch: dict, key: jax.Array, *, settings: StepSettings):
    """One optimiser step. Pure: (state, batch, key) -> (new state, metrics).

    batch: left/right uint8 [B, H, W, 3], disp float32 [B, H, W], valid bool [B, H, W].
    The step number is folded into `key`, so one base key serves a whole run.
    """
    key = jax.random.fold_in(key, state.step)
    grad_fn = jax.value_and_grad(compute_loss, has_aux=True)
    (loss, (metrics, new_stats)), grads = grad_fn(state.params, state.batch_stats, batch, key,
                                                  settings)
    # Adam, the EMA and the checks on one vector each: optax's arithmetic per element, but
    # a few operations in all instead of a dozen per parameter array (the demo config's
    # step: 5,929 -> 3,427 fusions, a quarter off the trace, 0.87x the step time;
    # docs/performance.md "The optimiser over one vector").
    flat_grads, unflatten = ravel_pytree(grads)
    flat = flat_params(state.params)
    updates, opt_state = state.tx.update(flat_grads, state.opt_state, flat)
    if settings.refine_lr_scale != 1.0:
        updates = updates * _refinement_update_scale(state.params, settings.refine_lr_scale)
    flat = optax.apply_updates(flat, updates)
    new_state = state.replace(step=state.step + 1, params=unflatten(flat), opt_state=opt_state,
                              batch_stats=new_stats)
    finite = jnp.all(jnp.isfinite(flat))
    if settings.ema_decay > 0:
        flat_ema = ema_update(flat_params(state.ema_params), flat, state.step, settings.ema_decay)
        new_state = new_state.replace(ema_params=unflatten(flat_ema))
        finite &= jnp.all(jnp.isfinite(flat_ema))
    metrics = dict(metrics)
    metrics["grad_norm"] = jnp.sqrt(jnp.sum(jnp.square(flat_grads)))
    metrics["lr"] = state.opt_state.hyperparams["learning_rate"]
    # One flag for the loop to carry on the device (no host sync per step): the loss, the
    # gradients and every array that a checkpoint would write are finite.
    metrics["finite"] = (finite & jnp.isfinite(loss) & jnp.all(jnp.isfinite(flat_grads))
                         & jnp.all(jnp.isfinite(flat_params(new_stats))))
    return new_state, metrics


def jit_train_step(settings: StepSettings, **jit_kwargs):
    """`train_step` compiled once with the static settings bound; the state is donated."""
    return jax.jit(functools.partial(train_step, settings=settings), donate_argnums=(0,),
                   **jit_kwargs)
