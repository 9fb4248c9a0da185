"""Adam's state per parameter array (the package's) against one flat vector (`optax.flatten`).

    python benchmarks/optimizer_layout.py configs/small_natural.py

Builds the config's training step with each layout, alternating tree / flat twice in one
process, and prints the trace (lower) and compile seconds, the number of fusions in the
compiled program, the median of 5 steps on one random batch after a warm-up call, and the
loss after the 6th step (the same arithmetic per element; the last digits differ because
XLA fuses the two programs differently).
"""

from __future__ import annotations

import os
import re
import sys
import time

_REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, _REPO)


def main(config_path: str) -> None:
    import jax
    import numpy as np
    import optax

    from stereodiff_jax.config import load_config, parse_run
    from stereodiff_jax.train import step as step_lib

    run = parse_run(load_config(config_path))
    tree_optimizer = step_lib.make_optimizer
    h, w = run.loop.crop_size
    B = run.loop.batch_size
    rng = np.random.default_rng(0)
    batch = {"left": rng.integers(0, 255, (B, h, w, 3), dtype=np.uint8),
             "right": rng.integers(0, 255, (B, h, w, 3), dtype=np.uint8),
             "disp": rng.uniform(1, 40, (B, h, w)).astype(np.float32),
             "valid": np.ones((B, h, w), bool)}
    try:
        for mode in ("tree", "flat", "tree", "flat"):
            step_lib.make_optimizer = ((lambda o: optax.flatten(tree_optimizer(o)))
                                       if mode == "flat" else tree_optimizer)
            state = step_lib.create_train_state(run, jax.random.PRNGKey(0))
            fn = step_lib.jit_train_step(run.step)
            t = time.perf_counter()
            lowered = fn.lower(state, batch, jax.random.PRNGKey(1))
            t1 = time.perf_counter()
            exe = lowered.compile()
            t2 = time.perf_counter()
            fusions = len(re.findall(r"= \S+ fusion\(", exe.as_text()))
            times = []
            for _ in range(6):
                a = time.perf_counter()
                state, m = exe(state, batch, jax.random.PRNGKey(1))
                jax.block_until_ready(m)
                times.append(time.perf_counter() - a)
            print(f"{mode} lower {t1 - t:.1f} compile {t2 - t1:.1f} fusions {fusions} "
                  f"step {np.median(times[1:]):.3f} loss {float(m['loss']):.6f}", flush=True)
    finally:
        step_lib.make_optimizer = tree_optimizer


if __name__ == "__main__":
    from stereodiff_jax.runtime import configure_cpu

    configure_cpu()
    main(sys.argv[1] if len(sys.argv) > 1 else os.path.join(_REPO, "configs", "small_natural.py"))
