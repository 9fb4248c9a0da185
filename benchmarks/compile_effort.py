"""Compile time, run time and exactness of the programs a run compiles, by XLA's backend
optimisation level.

    python benchmarks/compile_effort.py --config configs/small_natural.py --levels 3,2,1 \
        --predict_hw 384,448 --rounds 5 --out benchmarks/results/compile_effort_demo

XLA:CPU hands each program's fusions to LLVM at `xla_backend_optimization_level` (3, LLVM's
-O3, by default). This compiles, in one process, the three programs a run of the config
compiles first: the network's initialiser (`models.stereodiffuer.model_init_fn`), the
training step (as the loop jits it) and a 4-step `predict` at --predict_hw, once per level.
Each program then runs from the same inputs at every level, alternating over --rounds
rounds; the table gives the compile seconds, the median run seconds and the largest
difference of any output from level 3's (0: bit for bit the same).
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

_REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, _REPO)


def _max_diff(a, b) -> float:
    import jax
    import numpy as np

    diffs = [0.0]
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        x, y = np.asarray(x), np.asarray(y)
        if x.size:
            diffs.append(float(np.max(np.abs(x.astype(np.float64) - y.astype(np.float64)))))
    return max(diffs)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default=os.path.join(_REPO, "configs", "small_natural.py"))
    ap.add_argument("--levels", default="3,2,1", help="backend optimisation levels, 3 first")
    ap.add_argument("--predict_hw", default="384,448", help="padded size of the predict program")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--out", default="")
    args = ap.parse_args(argv)
    levels = [int(v) for v in args.levels.split(",")]
    if levels[0] != 3:
        raise SystemExit(f"--levels {args.levels}: the first must be 3, the default, which "
                         "the others are compared with")

    import jax
    import jax.numpy as jnp
    import numpy as np

    from stereodiff_jax import inference
    from stereodiff_jax.config import SamplerSettings, load_config, parse_run
    from stereodiff_jax.models.stereodiffuer import model_init_fn
    from stereodiff_jax.train import step as step_lib

    config = load_config(args.config)
    run = parse_run(config)
    key = jax.random.PRNGKey(0)
    from _common import random_train_batch

    rng = np.random.default_rng(0)
    batch = random_train_batch(run, 0.8 * config.model.max_disp, rng)
    state0 = step_lib.create_train_state(run, key)
    ph, pw = (int(v) for v in args.predict_hw.split(","))
    variables = {"params": state0.params, "batch_stats": state0.batch_stats}
    settings = SamplerSettings.from_config(config, 4)
    table = jnp.asarray(inference.step_table(settings))
    import dataclasses

    settings = dataclasses.replace(settings, indices=None)
    img = rng.uniform(-1, 1, (1, ph, pw, 3)).astype(np.float32)
    keys = inference.sample_keys(jax.random.PRNGKey(1), 1)

    def copy(tree):
        return jax.tree_util.tree_map(jnp.copy, tree)

    programs = {
        "network initialiser": (lambda: jax.jit(model_init_fn(run.model, *run.loop.crop_size))
                                .lower(key), lambda exe: exe(key)),
        "training step": (lambda: step_lib.jit_train_step(run.step).lower(state0, batch, key),
                          lambda exe: exe(copy(state0), batch, key)),
        f"predict {ph} x {pw}, 4 steps": (
            lambda: inference._predict_jit.lower(variables, img, img, keys, table,
                                                 settings=settings, with_guided=False),
            lambda exe: exe(variables, img, img, keys, table)),
    }
    report = {"config": os.path.relpath(args.config, _REPO), "backend": jax.default_backend(),
              "levels": levels, "programs": {}}
    for name, (lower, call) in programs.items():
        lowered = lower()
        exes, rows = {}, {}
        for lv in levels:
            opts = {} if lv == 3 else {"xla_backend_optimization_level": lv}
            t = time.perf_counter()
            exes[lv] = lowered.compile(compiler_options=opts)
            rows[lv] = {"compile_s": time.perf_counter() - t, "run_s": []}
            print(f"{name}, level {lv}: compiled in {rows[lv]['compile_s']:.1f} s", flush=True)
        outs = {lv: jax.block_until_ready(call(exes[lv])) for lv in levels}  # warm-up too
        for lv in levels:
            rows[lv]["max_diff_from_3"] = _max_diff(outs[lv], outs[levels[0]])
        del outs
        for _ in range(args.rounds):
            for lv in levels:
                t = time.perf_counter()
                jax.block_until_ready(call(exes[lv]))
                rows[lv]["run_s"].append(time.perf_counter() - t)
        for lv in levels:
            rows[lv]["run_median_s"] = statistics.median(rows[lv]["run_s"])
        report["programs"][name] = {str(lv): r for lv, r in rows.items()}
        del exes

    lines = ["# Compile effort by XLA backend optimisation level", "",
             f"`python benchmarks/compile_effort.py --config {report['config']} --levels "
             f"{args.levels} --predict_hw {args.predict_hw} --rounds {args.rounds}` "
             f"({report['backend']}).", "",
             "| program | level | compile (s) | run, median (s) | max diff from level 3 |",
             "|---|---:|---:|---:|---:|"]
    for name, rows in report["programs"].items():
        for lv, r in rows.items():
            lines.append(f"| {name} | {lv} | {r['compile_s']:.1f} | {r['run_median_s']:.3f} | "
                         f"{r['max_diff_from_3']:.3g} |")
    md = "\n".join(lines) + "\n"
    print(md)
    if args.out:
        from _common import write_outputs

        write_outputs(args.out, report, md)
    return report


if __name__ == "__main__":
    from stereodiff_jax.runtime import configure_cpu

    configure_cpu()
    main()
