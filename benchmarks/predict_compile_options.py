"""What XLA's compile effort buys a `predict` program that runs once: lower, compile and run
seconds of one padded shape under a few XLA:CPU option sets, in one process.

    python benchmarks/predict_compile_options.py --weights weights/small_real \
        --shapes 384x448,384x1280 --steps 4 --out benchmarks/results/predict_compile_options

Most pairs of the real set have a padded shape of their own, so each is compiled for one
call: there, compile seconds weigh as much as run seconds. Per shape and option set: the
seconds to trace and lower (shared), to compile, of the first call and of a second call,
and the largest difference of the refined map from the default options' (px). The option
sets run in the order given, each compiled on its own; the lowering is traced once per shape
(jit keeps it), so only the first row of a shape pays it, and its first call also pays the
process's first use of the convolution library.

Writes OUT.json and OUT.md.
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

import numpy as np

OPTION_SETS = {
    "default": {},
    "no_expensive_llvm": {"xla_llvm_disable_expensive_passes": True},
    "opt_level_0": {"xla_backend_optimization_level": 0,
                    "xla_llvm_disable_expensive_passes": True},
}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--weights", default="weights/small_real")
    ap.add_argument("--shapes", default="384x448,384x1280", help="padded H x W, comma-separated")
    ap.add_argument("--steps", type=int, default=4)
    ap.add_argument("--options", default=",".join(OPTION_SETS))
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)

    import jax
    import jax.numpy as jnp

    from stereodiff_jax.config import SamplerSettings
    from stereodiff_jax.inference import _predict_jit, sample_keys
    from stereodiff_jax.train.weights import load_weights

    variables, config = load_weights(args.weights)
    settings = SamplerSettings.from_config(config, args.steps)
    keys = sample_keys(jax.random.PRNGKey(0), 1)
    rng = np.random.default_rng(0)
    names = [n for n in args.options.split(",") if n]
    rows = []
    for shape in args.shapes.split(","):
        h, w = (int(v) for v in shape.split("x"))
        left = jnp.asarray(rng.uniform(-1, 1, (1, h, w, 3)).astype(np.float32))
        right = jnp.asarray(np.roll(np.asarray(left), -8, axis=2))
        ref = None
        for name in names:
            t = time.perf_counter()
            lowered = _predict_jit.lower(variables, left, right, keys, settings=settings)
            lower_s = time.perf_counter() - t
            t = time.perf_counter()
            exe = lowered.compile(compiler_options=OPTION_SETS[name] or None)
            compile_s = time.perf_counter() - t
            t = time.perf_counter()
            out = jax.block_until_ready(exe(variables, left, right, keys))
            first_s = time.perf_counter() - t
            t = time.perf_counter()
            jax.block_until_ready(exe(variables, left, right, keys))
            second_s = time.perf_counter() - t
            refined = np.asarray(out[0])
            ref = refined if ref is None else ref
            row = {"shape": [h, w], "options": name, "lower_s": lower_s,
                   "compile_s": compile_s, "first_call_s": first_s, "second_call_s": second_s,
                   "max_diff_px": float(np.abs(refined - ref).max())}
            rows.append(row)
            print(json.dumps(row), flush=True)
    md = ["# Compile effort of one predict program", "",
          f"`python benchmarks/predict_compile_options.py --weights {args.weights} --shapes "
          f"{args.shapes} --steps {args.steps}` ({jax.devices()[0].device_kind}).", "",
          "| padded shape | options | lower (s) | compile (s) | first call (s) | second call (s) "
          "| compile + first call (s) | max diff from default (px) |",
          "|---|---|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        md.append(f"| {r['shape'][0]} x {r['shape'][1]} | {r['options']} | {r['lower_s']:.1f} | "
                  f"{r['compile_s']:.1f} | {r['first_call_s']:.2f} | {r['second_call_s']:.2f} | "
                  f"{r['compile_s'] + r['first_call_s']:.1f} | {r['max_diff_px']:.2e} |")
    with open(args.out + ".json", "w") as f:
        json.dump({"weights": args.weights, "steps": args.steps, "rows": rows}, f, indent=1)
    with open(args.out + ".md", "w") as f:
        f.write("\n".join(md) + "\n")
    print("\n".join(md))


if __name__ == "__main__":
    from stereodiff_jax.runtime import configure_cpu

    configure_cpu()
    main()
