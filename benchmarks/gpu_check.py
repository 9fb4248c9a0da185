"""One-shot accelerator check: predict at KITTI size and the paper's training step, timed.

    python benchmarks/gpu_check.py --out runs/gpu_check.json          # the full config
    python benchmarks/gpu_check.py --tiny --out /tmp/gpu_check.json   # smoke config, CPU-sized

Writes one JSON with the top-level keys
  device      the device kind, backend, jax version, device count
  predict     the full config's `predict` core on a KITTI frame (375 x 1242, padded to
              384 x 1280) for 1, 2, 4, 8, 12 reverse steps, float32 and bfloat16: median of
              --repeats timed calls after one compile-and-warm-up call, seconds per pair
  train_step  one training step at batch 6, 256 x 512 for plain float32 and for the 24 GB
              setting (bfloat16 + remat, see README "Memory"), each with the compiled
              program's XLA memory analysis, the device's peak bytes in use
              (`device.memory_stats()`, null where the backend has none, e.g. CPU), the
              backend-independent estimate of `stereodiff_jax.train.memory`, XLA-counted FLOPs and
              the effective TFLOP/s
Every value is measured on the device it ran on; `--tiny` swaps in the smoke config at
64 x 128 (batch 1) so the same code path runs on a CPU in seconds.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

_REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if _REPO not in sys.path:
    sys.path.insert(0, _REPO)

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from stereodiff_jax import inference  # noqa: E402
from stereodiff_jax.train import memory  # noqa: E402
from stereodiff_jax.train import step as step_lib  # noqa: E402
from stereodiff_jax.config import apply_overrides, load_config, parse_overrides  # noqa: E402
from stereodiff_jax.data.geometry import padding_for  # noqa: E402
from stereodiff_jax.models.stereodiffuer import SIZE_MULTIPLE  # noqa: E402

KITTI_HW = (375, 1242)
TRAIN_SETTINGS = (("float32", {}),
                  ("bfloat16 + remat (24 GB setting)", {"compute_dtype": "bfloat16",
                                                         "remat": True}))


def _median_time(fn, args, repeats):
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn(*args))
        ts.append(time.perf_counter() - t)
    return float(np.median(ts)), [float(v) for v in ts]


def _flops(obj) -> float:
    ca = obj.cost_analysis()
    ca = ca[0] if isinstance(ca, (list, tuple)) else ca
    return float(ca.get("flops", float("nan"))) if ca else float("nan")


def _peak_bytes():
    stats = jax.devices()[0].memory_stats()
    if not stats:
        return None
    return int(stats.get("peak_bytes_in_use", stats.get("bytes_in_use", 0)))


def check_predict(config, hw, steps, repeats, dtypes=("float32", "bfloat16")) -> dict:
    pad = padding_for(hw[0], hw[1], SIZE_MULTIPLE)
    H, W = hw[0] + pad.top + pad.bottom, hw[1] + pad.left + pad.right
    out = {"height": hw[0], "width": hw[1], "padded": [H, W], "by_dtype": {}}
    variables = inference.init_variables(config, jax.random.PRNGKey(0))
    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.uniform(-1, 1, (1, H, W, 3)), jnp.float32)
    keys = inference.sample_keys(jax.random.PRNGKey(0), 1)
    for dtype in dtypes:
        c = config.copy_and_resolve_references()
        c.model.compute_dtype = dtype
        rows = {}
        for n in steps:
            settings = inference.SamplerSettings.from_config(c, n)
            fn = jax.jit(lambda v, l, r, k, s=settings: inference.predict_padded(
                v, l, r, k, settings=s))
            t = time.perf_counter()
            compiled = fn.lower(variables, x, x, keys).compile()
            jax.block_until_ready(compiled(variables, x, x, keys))
            first = time.perf_counter() - t
            med, all_t = _median_time(compiled, (variables, x, x, keys), repeats)
            fl = _flops(compiled)
            rows[str(n)] = {"indices": list(settings.indices), "seconds": med, "all_seconds": all_t,
                            "compile_and_first_call_s": first, "tflops": fl / 1e12,
                            "tflop_per_s": fl / med / 1e12}
            print(f"predict {dtype} {n} steps: {med:.3f} s", flush=True)
        out["by_dtype"][dtype] = rows
    return out


def check_train_step(config, batch, hw, repeats, settings=TRAIN_SETTINGS) -> dict:
    out = {"batch": batch, "height": hw[0], "width": hw[1], "settings": {}}
    rng = np.random.default_rng(0)
    data = {"left": rng.integers(0, 255, (batch, *hw, 3), dtype=np.uint8),
            "right": rng.integers(0, 255, (batch, *hw, 3), dtype=np.uint8),
            "disp": rng.uniform(1, config.model.max_disp - 1, (batch, *hw)).astype(np.float32),
            "valid": np.ones((batch, *hw), bool)}
    for name, overrides in settings:
        c = config.copy_and_resolve_references()
        c.train.batch_size = batch
        c.train.crop_size = tuple(hw)
        for k, v in overrides.items():
            c.model[k] = v
        est = memory.train_step_estimate(c, batch, hw[0], hw[1], flops=False)
        step = step_lib.jit_train_step(step_lib.StepSettings.from_config(c))
        state = step_lib.create_train_state(c, jax.random.PRNGKey(0))
        key = jax.random.PRNGKey(1)
        t = time.perf_counter()
        compiled = step.lower(state, data, key).compile()
        ma = compiled.memory_analysis()
        state, m = compiled(state, data, key)
        jax.block_until_ready(m)
        first = time.perf_counter() - t
        ts = []
        for _ in range(repeats):  # the state is donated: feed each step's output to the next
            t = time.perf_counter()
            state, m = compiled(state, data, key)
            jax.block_until_ready(m)
            ts.append(time.perf_counter() - t)
        med = float(np.median(ts))
        fl = _flops(compiled)
        row = {"seconds": med, "all_seconds": ts, "compile_and_first_step_s": first,
               "loss": float(m["loss"]), "tflops": fl / 1e12, "tflop_per_s": fl / med / 1e12,
               "peak_bytes_in_use": _peak_bytes(), "estimate": est}
        if ma is not None:
            row["xla_memory_analysis_gb"] = {
                "temp": ma.temp_size_in_bytes / 1e9, "argument": ma.argument_size_in_bytes / 1e9,
                "output": ma.output_size_in_bytes / 1e9}
        out["settings"][name] = row
        print(f"train step {name}: {med:.3f} s, peak {row['peak_bytes_in_use']}", flush=True)
        del state
    return out


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", required=True, help="the JSON file to write")
    ap.add_argument("--tiny", action="store_true", help="smoke config at 64 x 128, batch 1")
    ap.add_argument("--steps", default="1,2,4,8,12")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--skip", default="", help="comma list: predict, train_step")
    ap.add_argument("--dtypes", default="float32,bfloat16",
                    help="comma list: float32 (predict and the plain training step), bfloat16 "
                         "(predict and the 24 GB setting's bfloat16 + remat step)")
    ap.add_argument("--config", default=None,
                    help="another config (e.g. small, to compare the dtypes on a CPU)")
    ap.add_argument("--predict_hw", default=None, help="H,W of the predicted frame")
    ap.add_argument("--train_batch", type=int, default=None)
    ap.add_argument("--train_hw", default=None, help="H,W of the training crops")
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                    help="config override, e.g. --set model.conv3d_impl=fast (repeatable)")
    args = ap.parse_args(argv)
    skip = {s for s in args.skip.split(",") if s}
    dtypes = [s for s in args.dtypes.split(",") if s]
    if not dtypes or set(dtypes) - {"float32", "bfloat16"}:
        ap.error(f"--dtypes {args.dtypes!r}: give float32 and/or bfloat16")
    steps = [int(s) for s in args.steps.split(",") if s]
    if args.tiny:
        config = load_config("smoke")
        predict_hw, train_batch, train_hw = (60, 120), 1, (64, 128)
    else:
        config = load_config("default")
        predict_hw, train_batch, train_hw = KITTI_HW, 6, (256, 512)
    hw = lambda v: tuple(int(x) for x in v.split(","))  # noqa: E731
    if args.config:
        config = load_config(args.config)
    apply_overrides(config, parse_overrides(args.set))
    predict_hw = hw(args.predict_hw) if args.predict_hw else predict_hw
    train_hw = hw(args.train_hw) if args.train_hw else train_hw
    train_batch = args.train_batch or train_batch
    d = jax.devices()
    report = {"device": {"kind": d[0].device_kind, "backend": jax.default_backend(),
                         "count": len(d), "jax": jax.__version__,
                         "config": config.name, "overrides": args.set}}

    def write():
        os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
        tmp = args.out + ".tmp"
        with open(tmp, "w") as f:
            json.dump(report, f, indent=1)
        os.replace(tmp, args.out)

    write()
    if "predict" not in skip:
        report["predict"] = check_predict(config, predict_hw, steps, args.repeats, dtypes)
        write()
    if "train_step" not in skip:
        settings = [s for s in TRAIN_SETTINGS
                    if s[1].get("compute_dtype", "float32") in dtypes]
        report["train_step"] = check_train_step(config, train_batch, train_hw, args.repeats,
                                                settings)
        write()
    print(f"wrote {args.out}")
    return report


if __name__ == "__main__":
    from stereodiff_jax.runtime import configure_cpu

    configure_cpu()  # the package's XLA:CPU and malloc settings, before JAX starts
    main()
