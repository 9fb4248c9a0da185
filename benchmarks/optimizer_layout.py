"""The training step's Adam, EMA and checks over one vector (the package's) against the same
arithmetic per parameter array (the package before `step.flat_params`).

    python benchmarks/optimizer_layout.py configs/small_natural.py
    python benchmarks/optimizer_layout.py configs/smoke.py --crop 64,64 --batch 1 --test_flags

Builds the config's training step both ways, alternating per-array / flat twice in one
process, and prints the trace, lower and compile seconds and the number of fusions in the
compiled program; then runs the two programs on one random batch in `--rounds` rounds of
`--steps` steps, alternating which goes first, and prints each round's last loss and the
median step of each (the losses differ in their last digits: XLA fuses the two programs
differently). `--test_flags` compiles as the test suite does
(`jax_disable_most_optimizations`, tests/conftest.py). The per-array step here is the
package's step as it was: optax's update over the parameter tree, the EMA per array, and
`optax.tree.norm` for the gradient norm and the finite check.
"""

from __future__ import annotations

import argparse
import os
import re
import sys
import time

_REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, _REPO)

from _common import add_step_arguments, step_run  # noqa: E402


def per_array_step(state, batch, key, *, settings):
    """The training step with the optimiser state per parameter array."""
    import jax
    import jax.numpy as jnp
    import optax

    from stereodiff_jax.train import step as step_lib

    key = jax.random.fold_in(key, state.step)
    grad_fn = jax.value_and_grad(step_lib.compute_loss, has_aux=True)
    (loss, (metrics, new_stats)), grads = grad_fn(state.params, state.batch_stats, batch, key,
                                                  settings)
    new_state = state.apply_gradients(grads=grads, batch_stats=new_stats)
    if settings.ema_decay > 0:
        new_state = new_state.replace(ema_params=step_lib.ema_update(
            state.ema_params, new_state.params, state.step, settings.ema_decay))
    metrics = dict(metrics)
    metrics["grad_norm"] = optax.tree.norm(grads)
    saved = (new_state.params, new_state.batch_stats, new_state.ema_params)
    metrics["finite"] = (jnp.isfinite(loss) & jnp.isfinite(metrics["grad_norm"])
                         & jnp.isfinite(optax.tree.norm(saved)))
    return new_state, metrics


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_step_arguments(ap, default_config=os.path.join(_REPO, "configs", "small_natural.py"))
    ap.add_argument("--rounds", type=int, default=4)
    ap.add_argument("--steps", type=int, default=8, help="steps a round")
    args = ap.parse_args(argv)

    import functools

    import jax
    import numpy as np

    from stereodiff_jax.train import step as step_lib

    run = step_run(args)
    h, w = run.loop.crop_size
    B = run.loop.batch_size
    rng = np.random.default_rng(0)
    batch = {"left": rng.integers(0, 255, (B, h, w, 3), dtype=np.uint8),
             "right": rng.integers(0, 255, (B, h, w, 3), dtype=np.uint8),
             "disp": rng.uniform(1, 40, (B, h, w)).astype(np.float32),
             "valid": np.ones((B, h, w), bool)}
    flat_state = step_lib.create_train_state(run, jax.random.PRNGKey(0))
    batch = jax.device_put(batch)
    exes, states = {}, {}
    for mode in ("per-array", "flat", "per-array", "flat"):
        state = jax.device_put(jax.tree_util.tree_map(np.asarray, flat_state))  # a fresh copy
        if mode == "per-array":
            state = state.replace(opt_state=state.tx.init(state.params))
            fn = per_array_step
        else:
            fn = step_lib.train_step
        jitted = jax.jit(functools.partial(fn, settings=run.step), donate_argnums=(0,))
        t = time.perf_counter()
        traced = jitted.trace(state, batch, jax.random.PRNGKey(1))
        t1 = time.perf_counter()
        lowered = traced.lower()
        t2 = time.perf_counter()
        exes[mode] = lowered.compile()
        t3 = time.perf_counter()
        fusions = len(re.findall(r"= \S+ fusion\(", exes[mode].as_text()))
        states[mode], _ = exes[mode](state, batch, jax.random.PRNGKey(1))  # the warm-up call
        print(f"{mode:9s} trace {t1 - t:.2f} lower {t2 - t1:.2f} compile {t3 - t2:.1f} "
              f"fusions {fusions}", flush=True)
    # the step: rounds of `--steps` calls, alternating which layout goes first
    times = {"per-array": [], "flat": []}
    for r in range(args.rounds):
        for mode in (("per-array", "flat") if r % 2 == 0 else ("flat", "per-array")):
            state = states[mode]
            for _ in range(args.steps):
                a = time.perf_counter()
                state, m = exes[mode](state, batch, jax.random.PRNGKey(1))
                jax.block_until_ready(m)
                times[mode].append(time.perf_counter() - a)
            states[mode] = state
            print(f"round {r} {mode:9s} loss {float(m['loss']):.6f}", flush=True)
    med = {k: float(np.median(v)) for k, v in times.items()}
    print(f"step median per-array {med['per-array']:.3f} s, flat {med['flat']:.3f} s "
          f"({args.rounds} rounds of {args.steps}): ratio {med['flat'] / med['per-array']:.3f}")

if __name__ == "__main__":
    from stereodiff_jax.runtime import configure_cpu

    configure_cpu()
    main()
