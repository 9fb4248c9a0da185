"""Compile time and step time of a config's training step under XLA compile options.

    python benchmarks/step_compile_options.py
    python benchmarks/step_compile_options.py configs/smoke.py --crop 64,64 --batch 1 \
        --test_flags --options default,no_fusion_emitters --rounds 2

One process: the step is lowered and compiled with each option set in turn (an option this
jaxlib does not know is reported as failed), `--rounds` times in alternating order (lowered
anew each time: JAX keeps a compiled program), and each program is run 1 + 3 times from the
same state; prints the compile seconds, the median
of the 3 timed steps and the last step's loss (equal losses: the same arithmetic). The
default is the demo config with XLA's optimisations on, what the tools run: none of the
options shortens its compile (docs/performance.md, "The initialiser's optimisation level").
`--test_flags` compiles as the test suite does (`jax_disable_most_optimizations`,
tests/conftest.py): there the older kernel emitters shorten the compile by about 40 % when
given as the suite gives them, in XLA_FLAGS for the whole process
(`XLA_FLAGS=--xla_cpu_use_fusion_emitters=false python benchmarks/step_compile_options.py
configs/smoke.py --crop 64,64 --batch 1 --test_flags --options default`, against the same
without XLA_FLAGS), by about a quarter as a per-program option (`no_fusion_emitters`);
docs/testing.md.
"""

from __future__ import annotations

import argparse
import os
import sys

_REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, _REPO)

from _common import add_step_arguments, step_run  # noqa: E402
from stereodiff_jax.runtime import configure_cpu  # noqa: E402

OPTIONS = {"default": {}, "effort-1": {"exec_time_optimization_effort": -1.0},
           "no_expensive_llvm": {"xla_llvm_disable_expensive_passes": True},
           "no_fusion_emitters": {"xla_cpu_use_fusion_emitters": False},
           "split8": {"xla_cpu_parallel_codegen_split_count": 8}}


def _names(text: str) -> list:
    names = [n for n in text.split(",") if n]
    unknown = [n for n in names if n not in OPTIONS]
    if not names or unknown:
        raise argparse.ArgumentTypeError(f"{text!r}: choose from {', '.join(OPTIONS)}")
    return names


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_step_arguments(ap, default_config=os.path.join(_REPO, "configs", "small_natural.py"))
    ap.add_argument("--options", type=_names, default=list(OPTIONS),
                    help="comma-separated, from: " + ", ".join(OPTIONS))
    ap.add_argument("--rounds", type=int, default=1, help="compiles of each option, alternating")
    args = ap.parse_args(argv)

    import time

    import jax
    import jax.numpy as jnp

    from _common import random_train_batch

    from stereodiff_jax.train import step as step_lib

    run = step_run(args)
    key = jax.random.PRNGKey(0)
    batch = random_train_batch(run, 50)
    state = step_lib.create_train_state(run, key)
    for r in range(args.rounds):
        for name in (args.options if r % 2 == 0 else args.options[::-1]):
            jax.clear_caches()  # a fresh lowering each time: JAX keeps a compiled one
            lowered = step_lib.jit_train_step(run.step).lower(state, batch, key)
            try:
                t = time.time()
                exe = lowered.compile(compiler_options=OPTIONS[name])
                tc = time.time() - t
            except Exception as e:  # an option this jaxlib does not know
                print(name, "failed:", str(e)[:200], flush=True)
                continue
            st = jax.tree_util.tree_map(jnp.copy, state)
            st, m = exe(st, batch, key)
            jax.block_until_ready(m)
            ts = []
            for _ in range(3):
                t = time.time()
                st, m = exe(st, batch, key)
                jax.block_until_ready(m)
                ts.append(time.time() - t)
            print(f"{name} compile {tc:.1f} s, step median {sorted(ts)[1]:.3f} s, "
                  f"loss {float(m['loss']):.6f}", flush=True)


if __name__ == "__main__":
    configure_cpu()
    main()
