"""Step time of a config's training step with the U-Net trained on the whole crop and on
windows of it (diffusion.train_refine_window).

    python benchmarks/refine_window.py --config configs/small_natural.py \
        --windows 64,128 96,192 --rounds 4 --out benchmarks/results/refine_window_demo

One process: each variant's step is compiled (the compile seconds are printed), then the
variants are run alternately, `--rounds` rounds of `--steps` timed steps each after one
warm-up call, from copies of one state on one noise batch; the medians over rounds and
their ratio to the whole crop's are printed (a ratio in one process is the figure to trust
on this host).
"""

from __future__ import annotations

import argparse
import os
import sys

from stereodiff_jax.runtime import configure_cpu


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--config", default="configs/small_natural.py")
    ap.add_argument("--windows", nargs="*", default=["64,128", "96,192"],
                    help="h,w windows besides the whole crop")
    ap.add_argument("--rounds", type=int, default=4)
    ap.add_argument("--steps", type=int, default=3)
    ap.add_argument("--out", default=None, help="write OUT.json and OUT.md")
    args = ap.parse_args(argv)

    import time

    import jax
    import jax.numpy as jnp
    import numpy as np

    from stereodiff_jax.config import load_config, parse_run
    from stereodiff_jax.train import step as step_lib

    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    from _common import random_train_batch, write_outputs

    config = load_config(args.config)
    variants = [("whole crop", ())] + [
        (w, tuple(int(v) for v in w.split(","))) for w in args.windows]
    key = jax.random.PRNGKey(0)
    run = parse_run(config)
    batch = random_train_batch(run, 0.5 * float(config.model.max_disp))
    state = step_lib.create_train_state(run, key)
    exes, compile_s = {}, {}
    for name, window in variants:
        config.diffusion.train_refine_window = window
        r = parse_run(config)
        t = time.perf_counter()
        exes[name] = step_lib.jit_train_step(r.step).lower(state, batch, key).compile()
        compile_s[name] = time.perf_counter() - t
        print(f"{name}: compile {compile_s[name]:.1f} s", flush=True)
    times = {name: [] for name, _ in variants}
    states = {name: jax.tree_util.tree_map(jnp.copy, state) for name, _ in variants}
    for name, _ in variants:  # warm-up call
        states[name], m = exes[name](states[name], batch, key)
        jax.block_until_ready(m)
    for _ in range(args.rounds):
        for name, _ in variants:
            t = time.perf_counter()
            for _ in range(args.steps):
                states[name], m = exes[name](states[name], batch, key)
                jax.block_until_ready(m)
            times[name].append((time.perf_counter() - t) / args.steps)
    base = float(np.median(times["whole crop"]))
    rows = []
    for name, window in variants:
        med = float(np.median(times[name]))
        rows.append({"variant": name, "window": list(window), "compile_s": compile_s[name],
                     "step_s_median": med, "ratio": med / base,
                     "step_s_rounds": times[name]})
    md = ["| U-Net window | compile (s) | step (s, median) | ratio to the whole crop |",
          "|---|---:|---:|---:|"]
    md += [f"| {r['variant']} | {r['compile_s']:.1f} | {r['step_s_median']:.3f} | "
           f"{r['ratio']:.3f} |" for r in rows]
    text = "\n".join(md)
    print(text)
    if args.out:
        write_outputs(args.out, {"config": args.config, "rounds": args.rounds,
                                 "steps": args.steps, "variants": rows}, text + "\n")


if __name__ == "__main__":
    configure_cpu()
    main()
