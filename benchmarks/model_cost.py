"""Parameters, FLOPs, timings and training memory of a config at one input size.

    python benchmarks/model_cost.py --config configs/default.py --height 256 --width 512 \
        --json runs/bench/default_256x512.json

Prints (and writes as JSON):
  params        per component (XLA-free count of the variable tree)
  flops         per component from XLA's cost analysis of each compiled piece
  stereo        stereo part (features, volumes, regularisation, regression): compile time,
                forward time and the training step of the stereo part alone, for each
                `conv3d_impl`, with effective GFLOP/s (XLA-counted FLOPs / time)
  unet_step     one U-Net call: compile and per-call time
  inference     `predict`'s core for 1, 2, 4, 8, 12 steps, after compilation
  train_memory  XLA memory_analysis of the compiled full training step at the config's
                batch size, with and without rematerialisation (compiled, not run)
  train_memory_settings
                the backend-independent estimate of `stereodiff_jax.train.memory` (saved
                activations + parameters, gradients, Adam, EMA + the largest single op) for
                float32 / bfloat16 / remat and their combinations, with the step's
                XLA-counted TFLOPs (lowered, not compiled): a list of {"setting", "batch",
                "six_loss_terms", "estimated_peak_gb", "step_tflops", ...}

Timings are medians of --repeats calls after one warm-up call, each ended by
block_until_ready; compilation is reported separately. Use --skip to leave parts out.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from stereodiff_jax import inference  # noqa: E402
from stereodiff_jax.train import step as step_lib  # noqa: E402
from stereodiff_jax.config import load_config, model_config  # noqa: E402
from stereodiff_jax.train.losses import stereodiffuer_loss, training_valid_mask  # noqa: E402
from stereodiff_jax.models.stereodiffuer import (  # noqa: E402
    StereoDiffuer,
    abstract_variables,
    init_model_variables,
    param_breakdown,
)

PARTS = ("flops", "stereo", "unet", "inference", "memory", "memory_settings")


def _flops(compiled) -> float:
    ca = compiled.cost_analysis()
    if isinstance(ca, (list, tuple)):
        ca = ca[0]
    return float(ca.get("flops", float("nan")))


def _compile(fn, *args):
    t = time.perf_counter()
    c = jax.jit(fn).lower(*args).compile()
    return c, time.perf_counter() - t


def _time(compiled, args, repeats):
    jax.block_until_ready(compiled(*args))
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        ts.append(time.perf_counter() - t)
    return float(np.median(ts))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default="configs/default.py")
    ap.add_argument("--height", type=int, default=256)
    ap.add_argument("--width", type=int, default=512)
    ap.add_argument("--batch", type=int, default=1, help="batch for the timed parts")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--steps", default="1,2,4,8,12")
    ap.add_argument("--impls", default="fast,lax", help="conv3d_impl values for the stereo part")
    ap.add_argument("--skip", default="", help=f"comma list of parts to skip: {PARTS}")
    ap.add_argument("--train-batch", type=int, default=None,
                    help="batch of the memory analysis (default: config.train.batch_size)")
    ap.add_argument("--train-height", type=int, default=None)
    ap.add_argument("--train-width", type=int, default=None)
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    skip = {s for s in args.skip.split(",") if s}
    config = load_config(args.config)
    cfg = model_config(config)
    H, W, B = args.height, args.width, args.batch
    report = {"config": args.config, "height": H, "width": W, "batch": B,
              "device": str(jax.devices()[0].device_kind), "backend": jax.default_backend(),
              "jax": jax.__version__}

    def emit(key, value):
        report[key] = value
        print(f"{key}: {json.dumps(value, indent=1)}", flush=True)
        if args.json:
            os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
            with open(args.json, "w") as f:
                json.dump(report, f, indent=2)

    abstract = abstract_variables(cfg, H, W, B)
    emit("params", param_breakdown(abstract["params"]))
    variables = init_model_variables(cfg, jax.random.PRNGKey(0), H, W, B)
    model = StereoDiffuer(cfg)
    x = jax.random.uniform(jax.random.PRNGKey(1), (B, H, W, 3), minval=-1, maxval=1)
    hr, wr = H // cfg.refine_stride, W // cfg.refine_stride
    y = jax.random.normal(jax.random.PRNGKey(2), (B, hr, wr))
    j = jnp.full((B,), 355, jnp.int32)
    cond = jax.random.normal(jax.random.PRNGKey(3), (B, hr, wr, cfg.cond_channels + 1))

    def unet_fn(v, y, j, c):
        return model.apply(v, y, j, c, method=StereoDiffuer.denoise)

    if "flops" not in skip:
        def backbone(v, x):
            return model.apply(v, x, method=lambda m, x: m.features(x, False))

        def stereo(v, l, r):
            return model.apply(v, l, r, train=False).disp_init

        def full_eval(v, l, r):
            out = model.apply(v, l, r, train=False)
            return out.disp_init, out.condition

        fl = {}
        fl["backbone_per_image"] = _flops(_compile(backbone, variables, x)[0])
        fl["stereo_part"] = _flops(_compile(stereo, variables, x, x)[0])
        fl["stereo_part_plus_condition"] = _flops(_compile(full_eval, variables, x, x)[0])
        fl["sap_attention_condition"] = fl["stereo_part_plus_condition"] - fl["stereo_part"]
        fl["regularization_and_volumes"] = fl["stereo_part"] - 2 * fl["backbone_per_image"]
        fl["unet_per_call"] = _flops(_compile(unet_fn, variables, y, j, cond)[0])
        emit("gflops", {k: v / 1e9 for k, v in fl.items()})

    if "stereo" not in skip:
        res = {}
        gt = jnp.full((B, H, W), cfg.max_disp / 3.0)
        for impl in [s for s in args.impls.split(",") if s]:
            mcfg = dataclasses.replace(cfg, conv3d_impl=impl)
            m = StereoDiffuer(mcfg)

            def fwd(v, l, r, m=m):
                return m.apply(v, l, r, train=False).disp_init[-1]

            def step(v, l, r, m=m):
                def loss(p):
                    out, upd = m.apply({"params": p, "batch_stats": v["batch_stats"]}, l, r,
                                       train=True, mutable=["batch_stats"])
                    valid = training_valid_mask(gt, mcfg.max_disp)
                    zero = jnp.zeros((0,) + gt.shape)
                    return stereodiffuer_loss(out.disp_init, zero, gt, valid, refine_scales=())[0]
                return jax.grad(loss)(v["params"])

            cf, tcf = _compile(fwd, variables, x, x)
            tf = _time(cf, (variables, x, x), args.repeats)
            cs, tcs = _compile(step, variables, x, x)
            ts = _time(cs, (variables, x, x), args.repeats)
            ff, fs = _flops(cf), _flops(cs)
            res[impl] = {"forward_s": tf, "forward_gflops": ff / 1e9,
                         "forward_gflop_per_s": ff / tf / 1e9, "forward_compile_s": tcf,
                         "train_step_s": ts, "train_step_gflops": fs / 1e9,
                         "train_step_gflop_per_s": fs / ts / 1e9, "train_step_compile_s": tcs}
            emit("stereo", res)

    if "unet" not in skip:
        cu, tcu = _compile(unet_fn, variables, y, j, cond)
        tu = _time(cu, (variables, y, j, cond), args.repeats)
        fu = _flops(cu)
        emit("unet_step", {"compile_s": tcu, "call_s": tu, "gflops": fu / 1e9,
                           "gflop_per_s": fu / tu / 1e9})

    if "inference" not in skip:
        table = {}
        key = inference.sample_keys(jax.random.PRNGKey(0), 1)
        for n in [int(s) for s in args.steps.split(",") if s]:
            settings = inference.SamplerSettings.from_config(config, n)
            fn = jax.jit(lambda v, l, r, k, s=settings: inference.predict_padded(v, l, r, k, settings=s))
            t = time.perf_counter()
            c = fn.lower(variables, x, x, key).compile()
            tc = time.perf_counter() - t
            table[str(n)] = {"indices": list(settings.indices), "seconds_per_batch": _time(
                c, (variables, x, x, key), args.repeats), "compile_s": tc}
            emit("inference", table)

    if "memory" not in skip:
        tb = args.train_batch or int(config.train.batch_size)
        th = args.train_height or int(config.train.crop_size[0])
        tw = args.train_width or int(config.train.crop_size[1])
        mem = {"batch": tb, "height": th, "width": tw}
        for remat in (False, True):
            c2 = config.copy_and_resolve_references()
            c2.model.remat = remat
            settings = step_lib.StepSettings.from_config(c2)
            abstract_state = jax.eval_shape(
                lambda k: step_lib.create_train_state(c2, k), jax.random.PRNGKey(0))
            batch = {"left": jax.ShapeDtypeStruct((tb, th, tw, 3), jnp.uint8),
                     "right": jax.ShapeDtypeStruct((tb, th, tw, 3), jnp.uint8),
                     "disp": jax.ShapeDtypeStruct((tb, th, tw), jnp.float32),
                     "valid": jax.ShapeDtypeStruct((tb, th, tw), jnp.bool_)}
            t = time.perf_counter()
            compiled = step_lib.jit_train_step(settings).lower(
                abstract_state, batch, jax.ShapeDtypeStruct((2,), jnp.uint32)).compile()
            ma = compiled.memory_analysis()
            # What remat changes, independent of the backend's buffer assignment: the
            # activations the forward pass keeps for the backward pass (XLA:CPU's temp size
            # does not shrink under remat, see README).
            residuals = jax.eval_shape(
                lambda p, bs, b, s=settings: jax.vjp(
                    lambda q: step_lib.compute_loss(q, bs, b, jax.random.PRNGKey(0), s)[0],
                    p)[1],
                abstract_state.params, abstract_state.batch_stats, batch)
            res_bytes = sum(int(np.prod(l.shape)) * l.dtype.itemsize
                            for l in jax.tree_util.tree_leaves(residuals))
            mem["remat" if remat else "no_remat"] = {
                "saved_residuals_gb": res_bytes / 1e9,
                "temp_gb": ma.temp_size_in_bytes / 1e9,
                "argument_gb": ma.argument_size_in_bytes / 1e9,
                "output_gb": ma.output_size_in_bytes / 1e9,
                "compile_s": time.perf_counter() - t,
                "train_step_tflops": _flops(compiled) / 1e12}
            emit("train_memory", mem)
    if "memory_settings" not in skip:
        from stereodiff_jax.train import memory

        tb = args.train_batch or int(config.train.batch_size)
        th = args.train_height or int(config.train.crop_size[0])
        tw = args.train_width or int(config.train.crop_size[1])
        rows = []
        for name, overrides in memory.TRAIN_MEMORY_SETTINGS:
            rows += memory.settings_table(config, tb, th, tw, settings=((name, overrides),))
            emit("train_memory_settings", rows)
    return report


if __name__ == "__main__":
    from stereodiff_jax.runtime import configure_cpu

    configure_cpu()  # the package's XLA:CPU and malloc settings, before JAX starts
    main()
