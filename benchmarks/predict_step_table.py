"""What it costs to make the step count data: `predict`'s program with the sampler's indices
as an index table (one program for 1-12 steps) against one program per step count with the
indices fixed in it, in one process.

    python benchmarks/predict_step_table.py --weights weights/small_outdoor \
        --shapes 192x384,384x448 --steps 1,4,12 --out benchmarks/results/predict_step_table

Per padded shape: the seconds to trace, lower and compile each fixed-index program and the
one table program, then, in alternating rounds, the run seconds of each step count on both
(median over rounds), and the largest difference between their refined, initial and
confidence maps (0 when the two compute the same thing bit for bit).

Writes OUT.json and OUT.md.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time

_REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if _REPO not in sys.path:
    sys.path.insert(0, _REPO)

import numpy as np


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--weights", default="weights/small_outdoor")
    ap.add_argument("--shapes", default="192x384,384x448", help="padded H x W, comma-separated")
    ap.add_argument("--steps", default="1,4,12")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)

    import jax
    import jax.numpy as jnp

    from stereodiff_jax import inference
    from stereodiff_jax.config import SamplerSettings
    from stereodiff_jax.train.weights import load_weights

    variables, config = load_weights(args.weights)
    steps = [int(s) for s in args.steps.split(",")]
    if max(steps) > inference.SHARED_STEPS:
        raise SystemExit(f"--steps: at most {inference.SHARED_STEPS} share the table program")
    keys = inference.sample_keys(jax.random.PRNGKey(0), 1)
    guided = bool(config.model.get("cond_dini_guided", False))
    rng = np.random.default_rng(0)
    out = {"weights": args.weights, "steps": steps, "rounds": args.rounds,
           "with_guided": guided, "device": str(jax.devices()[0].device_kind), "shapes": {}}
    md = [f"# predict: the step count as data ({args.weights}, {jax.devices()[0].device_kind})",
          "", "| padded shape | program | compile s (trace + lower + compile) | "
          + " | ".join(f"{k}-step run s" for k in steps) + " | max diff |",
          "|---|---|---:|" + "---:|" * len(steps) + "---:|"]
    for shape in args.shapes.split(","):
        h, w = (int(v) for v in shape.split("x"))
        left = jnp.asarray(rng.uniform(-1, 1, (1, h, w, 3)).astype(np.float32))
        right = jnp.asarray(np.roll(np.asarray(left), -8, axis=2))
        fixed, tables, compile_s = {}, {}, {}
        for k in steps:
            s = SamplerSettings.from_config(config, k)
            t = time.perf_counter()
            fixed[k] = inference._predict_jit.lower(variables, left, right, keys, settings=s,
                                                    with_guided=guided).compile()
            compile_s[f"fixed_{k}"] = time.perf_counter() - t
            tables[k] = jnp.asarray(inference.step_table(s))
        shared = dataclasses.replace(SamplerSettings.from_config(config, steps[0]), indices=None)
        t = time.perf_counter()
        table_exe = inference._predict_jit.lower(variables, left, right, keys, tables[steps[0]],
                                                 settings=shared, with_guided=guided).compile()
        compile_s["table"] = time.perf_counter() - t
        runs = {f"{p}_{k}": [] for p in ("fixed", "table") for k in steps}
        diff = {}
        for r in range(args.rounds + 1):  # round 0 warms each program up and is not counted
            for k in steps:
                for p in ("fixed", "table"):
                    t = time.perf_counter()
                    o = (fixed[k](variables, left, right, keys) if p == "fixed"
                         else table_exe(variables, left, right, keys, tables[k]))
                    o = jax.block_until_ready(o)
                    if r:
                        runs[f"{p}_{k}"].append(time.perf_counter() - t)
                    if r == 0:
                        diff.setdefault(k, []).append([np.asarray(x) for x in o[:3]])
        maxdiff = {k: max(float(np.abs(a - b).max()) for a, b in zip(*v)) for k, v in diff.items()}
        med = {n: float(np.median(v)) for n, v in runs.items()}
        out["shapes"][shape] = {"compile_s": compile_s, "run_s_median": med, "run_s": runs,
                                "max_abs_diff": maxdiff}
        fixed_total = sum(compile_s[f"fixed_{k}"] for k in steps)
        md.append(f"| {shape} | one per step count | {fixed_total:.1f} ("
                  + " + ".join(f"{compile_s[f'fixed_{k}']:.1f}" for k in steps) + ") | "
                  + " | ".join(f"{med[f'fixed_{k}']:.2f}" for k in steps) + " | |")
        md.append(f"| {shape} | one table program | {compile_s['table']:.1f} | "
                  + " | ".join(f"{med[f'table_{k}']:.2f}" for k in steps) + " | "
                  + f"{max(maxdiff.values()):.1e} |")
        print(md[-2], md[-1], sep="\n", flush=True)
    md += ["", f"Run seconds: medians of {args.rounds} alternating rounds after a warm-up; "
           "max diff: the largest absolute difference of the refined, initial and confidence "
           "maps between the two programs, over the step counts."]
    with open(args.out + ".json", "w") as f:
        json.dump(out, f, indent=2)
    with open(args.out + ".md", "w") as f:
        f.write("\n".join(md) + "\n")
    print("\n".join(md))


if __name__ == "__main__":
    from stereodiff_jax.runtime import configure_cpu

    configure_cpu()
    main()
