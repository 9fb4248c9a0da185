"""Backend-independent memory estimate of one training step (nothing is compiled or run).

XLA:CPU's buffer assignment says little about a GPU's (its temp size does not even shrink
under remat), so the estimate is built from what any backend must hold at the step's peak,
at the start of the backward pass:

  saved residuals   the arrays autodiff keeps from the forward pass for the backward pass
                    (jax's `saved_residuals`: one entry per residual, so a buffer shared
                    by two residuals counts twice; an upper bound in that respect)
  state             parameters, their gradients, Adam's two moments and the EMA copy
                    (float32 whatever the compute dtype), plus the batch
  transient         the largest working set of a single operation anywhere in the step
                    (inputs + outputs of the biggest equation, sub-programs included)

estimated peak = saved residuals + state + transient. A fusing compiler may keep less than
the residual sum (it can recompute elementwise chains); it cannot keep less than the state.
The step's FLOPs come from XLA's cost analysis of the lowered (not compiled) program.
"""

from __future__ import annotations

import math
from typing import Iterable, Optional

import jax
import jax.extend.core as jex_core
import jax.numpy as jnp
import ml_collections
import numpy as np
from jax._src.ad_checkpoint import _saved_residuals

from stereodiff_jax.config import parse_run
from stereodiff_jax.train import step as step_lib

GB = 1e9


def _nbytes(aval) -> int:
    shape = getattr(aval, "shape", ())
    dtype = getattr(aval, "dtype", None)
    try:
        itemsize = np.dtype(dtype).itemsize
    except TypeError:  # PRNG key arrays and other extended dtypes: negligible here
        return 0
    return int(math.prod(shape)) * itemsize


def _sub_jaxprs(params) -> Iterable:
    for v in params.values():
        for x in (v if isinstance(v, (tuple, list)) else (v,)):
            if isinstance(x, jex_core.ClosedJaxpr):
                yield x.jaxpr
            elif isinstance(x, jex_core.Jaxpr):
                yield x


def largest_op_bytes(jaxpr) -> int:
    """Max over the equations of a jaxpr (recursively) of input + output bytes."""
    best = 0
    for eqn in jaxpr.eqns:
        io = sum(_nbytes(v.aval) for v in eqn.invars if hasattr(v, "aval"))
        io += sum(_nbytes(v.aval) for v in eqn.outvars)
        best = max(best, io)
        for sub in _sub_jaxprs(eqn.params):
            best = max(best, largest_op_bytes(sub))
    return best


def _residuals_and_gradient(loss, *args):
    """What `jax.ad_checkpoint.saved_residuals(loss, *args)` lists, and the jaxpr of
    `jax.grad(loss)`, from one trace: the forward pass, which autodiff's partial evaluation
    splits into what it keeps and the backward pass, is traced once instead of twice."""
    leaves, tree = jax.tree_util.tree_flatten(args)

    def flat_loss(*xs):
        return loss(*jax.tree_util.tree_unflatten(tree, xs))

    def forward_and_backward(*xs):
        out, backward = jax.vjp(flat_loss, *xs)
        return out, backward, backward(jnp.ones_like(out))

    closed, shapes = jax.make_jaxpr(forward_and_backward, return_shape=True)(*leaves)
    jaxpr = closed.jaxpr
    num_res = len(jax.tree_util.tree_leaves(shapes[1]))
    # the outputs: the loss, then the residuals (the backward function's leaves), then the
    # gradients; saved_residuals reads a jaxpr whose outputs are the residuals alone
    kept = jaxpr.replace(outvars=jaxpr.outvars[1:1 + num_res])
    # (unnamed arguments: each is listed "from the argument at flattened index i")
    return _saved_residuals(kept, ("",) * len(leaves)), jaxpr


def abstract_batch(batch: int, height: int, width: int) -> dict:
    return {"left": jax.ShapeDtypeStruct((batch, height, width, 3), jnp.uint8),
            "right": jax.ShapeDtypeStruct((batch, height, width, 3), jnp.uint8),
            "disp": jax.ShapeDtypeStruct((batch, height, width), jnp.float32),
            "valid": jax.ShapeDtypeStruct((batch, height, width), jnp.bool_)}


def train_step_estimate(config: ml_collections.ConfigDict, batch: Optional[int] = None,
                        height: Optional[int] = None, width: Optional[int] = None,
                        flops: bool = True) -> dict:
    """The estimate for `config` (its batch size and crop unless given). Returns GB and
    TFLOP figures: {"batch", "height", "width", "saved_residuals_gb", "state_gb",
    "transient_gb", "estimated_peak_gb", "step_tflops" (None without `flops`)}."""
    run = parse_run(config)
    b = int(batch or run.loop.batch_size)
    h, w = run.loop.crop_size
    h, w = int(height or h), int(width or w)
    settings = run.step
    state = jax.eval_shape(lambda k: step_lib.create_train_state(run, k),
                           jax.random.PRNGKey(0))
    data = abstract_batch(b, h, w)
    key = jax.random.PRNGKey(0)

    def loss(params, stats, data):
        return step_lib.compute_loss(params, stats, data, key, settings)[0]

    res, grad_jaxpr = _residuals_and_gradient(loss, state.params, state.batch_stats, data)
    # Arguments of the step (the parameters, the batch) appear among the residuals; they
    # are counted in the state instead.
    resid = sum(_nbytes(a) for a, desc in res if "from the argument" not in desc)
    leaves = lambda t: jax.tree_util.tree_leaves(t)  # noqa: E731
    param_bytes = sum(_nbytes(x) for x in leaves(state.params))
    state_bytes = (2 * param_bytes  # parameters and their gradients
                   + sum(_nbytes(x) for x in leaves(state.opt_state))
                   + sum(_nbytes(x) for x in leaves(state.ema_params))
                   + 2 * sum(_nbytes(x) for x in leaves(state.batch_stats))
                   + sum(_nbytes(x) for x in leaves(data)))
    transient = largest_op_bytes(grad_jaxpr)
    tflops = None
    if flops:
        lowered = step_lib.jit_train_step(settings).lower(
            state, data, jax.ShapeDtypeStruct((2,), jnp.uint32))
        ca = lowered.cost_analysis()
        ca = ca[0] if isinstance(ca, (list, tuple)) else ca
        tflops = float(ca.get("flops", np.nan)) / 1e12
    return {"batch": b, "height": h, "width": w,
            "saved_residuals_gb": resid / GB, "state_gb": state_bytes / GB,
            "transient_gb": transient / GB,
            "estimated_peak_gb": (resid + state_bytes + transient) / GB,
            "step_tflops": tflops}


# The settings of the README's table: (name, model overrides). conv3d_impl="lax" is what
# "auto" picks on accelerators (the CPU forms stack depth taps and keep 3x the input).
TRAIN_MEMORY_SETTINGS = (
    ("float32", {}),
    ("bfloat16", {"compute_dtype": "bfloat16"}),
    ("float32 + remat", {"remat": True}),
    ("bfloat16 + remat", {"compute_dtype": "bfloat16", "remat": True}),
    ("bfloat16 + remat (dots saveable)", {"compute_dtype": "bfloat16", "remat": True,
                                          "remat_policy": "dots"}),
)


def settings_table(config: ml_collections.ConfigDict, batch: Optional[int] = None,
                   height: Optional[int] = None, width: Optional[int] = None,
                   settings=TRAIN_MEMORY_SETTINGS, impl: str = "lax", flops: bool = True) -> list:
    """`train_step_estimate` for each (name, overrides): a list of
    {"setting", "batch", "six_loss_terms", "estimated_peak_gb", "step_tflops", ...}."""
    rows = []
    for name, overrides in settings:
        c = config.copy_and_resolve_references()
        c.model.conv3d_impl = impl
        for k, v in overrides.items():
            c.model[k] = v
        est = train_step_estimate(c, batch, height, width, flops=flops)
        six = tuple(sorted(int(k) for k in c.diffusion.train_refine_scales)) == (0, 1, 2)
        rows.append({"setting": name, "six_loss_terms": six, **est})
    return rows
