"""Compile time and step time of the demo config's training step under XLA compile options.

    python benchmarks/step_compile_options.py

One process: the step is lowered once and compiled with each option set in turn (an option
this jaxlib does not know is reported as failed), then run 1 + 3 times from the same state;
prints the compile seconds and the median of the 3 timed steps. The results are in
docs/performance.md ("The initialiser's optimisation level"): none of these shortens the
step's compile.
"""

from stereodiff_jax.runtime import configure_cpu

OPTIONS = [("default", {}), ("effort-1", {"exec_time_optimization_effort": -1.0}),
           ("no_expensive_llvm", {"xla_llvm_disable_expensive_passes": True}),
           ("no_fusion_emitters", {"xla_cpu_use_fusion_emitters": False}),
           ("split8", {"xla_cpu_parallel_codegen_split_count": 8})]


def main():
    import time

    import jax
    import jax.numpy as jnp

    from stereodiff_jax.config import load_config, parse_run
    from stereodiff_jax.train import step as step_lib

    config = load_config("configs/small_natural.py")
    run = parse_run(config)
    key = jax.random.PRNGKey(0)
    from _common import random_train_batch

    batch = random_train_batch(run, 50)
    state = step_lib.create_train_state(run, key)
    lowered = step_lib.jit_train_step(run.step).lower(state, batch, key)
    for name, opts in OPTIONS:
        try:
            t = time.time()
            exe = lowered.compile(compiler_options=opts)
            tc = time.time() - t
            st = jax.tree_util.tree_map(jnp.copy, state)
            st, m = exe(st, batch, key)
            jax.block_until_ready(m)
            ts = []
            for _ in range(3):
                t = time.time()
                st, m = exe(st, batch, key)
                jax.block_until_ready(m)
                ts.append(time.time() - t)
            print(name, f"compile {tc:.1f} s, step median {sorted(ts)[1]:.3f} s", flush=True)
        except Exception as e:  # an option this jaxlib does not know
            print(name, "failed:", str(e)[:200], flush=True)


if __name__ == "__main__":
    configure_cpu()
    main()
