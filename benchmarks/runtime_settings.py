"""Same-run speed of a training step with and without the tools' CPU settings.

    python benchmarks/runtime_settings.py --rounds 3 --steps 8 \
        [--old_tree /tmp/old] --out benchmarks/results/runtime_settings

Importing stereodiff_jax applies nothing; the command-line tools call
`stereodiff_jax.runtime.configure_cpu()` first (the XLA:CPU flag and the malloc settings).
This times the small config's jit-compiled training step (batch 2, 128 x 256, every part
trained) in fresh processes, alternating, so every variant sees the same host:
  configured   this tree, configure_cpu() called first (what train.py / make demo get)
  bare         this tree, nothing called (a library user who does not call it)
  old          --old_tree, a checkout of a commit whose import applied the settings
               (4385027 or earlier): the tools' speed before import stopped applying them
Prints the median step time of each and the ratios to "configured"; writes OUT.json.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys

_REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

_WORKER = r"""
import json, os, sys, time
configure = sys.argv[1] == "1"
steps = int(sys.argv[2])
if configure:
    from stereodiff_jax.runtime import configure_cpu
    configure_cpu()
import stereodiff_jax  # an older tree applies its settings here
import jax, numpy as np
try:
    from stereodiff_jax.train import step as step_lib
    from stereodiff_jax.config import load_config
except ImportError:  # a tree from before the stage folders
    from stereodiff_jax import train_step as step_lib
    from stereodiff_jax.config_utils import load_config
config = load_config(os.path.join(os.getcwd(), "configs", "small.py"))
settings = step_lib.StepSettings.from_config(config)
state = step_lib.create_train_state(config, jax.random.PRNGKey(0))
rng = np.random.default_rng(0)
batch = {"left": rng.integers(0, 256, (2, 128, 256, 3)).astype(np.uint8),
         "right": rng.integers(0, 256, (2, 128, 256, 3)).astype(np.uint8),
         "disp": rng.uniform(1, 50, (2, 128, 256)).astype(np.float32)}
step = jax.jit(lambda s, b, k: step_lib.train_step(s, b, k, settings=settings))
key = jax.random.PRNGKey(1)
for _ in range(2):  # compile, then one call that settles the heap
    state, m = step(state, batch, key)
    jax.block_until_ready(m)
times = []
for i in range(steps):
    t = time.perf_counter()
    state, m = step(state, batch, jax.random.fold_in(key, i))
    jax.block_until_ready(m)
    times.append(time.perf_counter() - t)
print(json.dumps({"median_s": sorted(times)[len(times) // 2], "xla_flags":
                  os.environ.get("XLA_FLAGS", "")}))
"""


def _run(tree: str, configure: bool, steps: int) -> dict:
    env = {k: v for k, v in os.environ.items()
           if k not in ("XLA_FLAGS", "STEREODIFF_XLA_DEFAULTS", "STEREODIFF_MALLOC_DEFAULTS")}
    env["PYTHONPATH"] = tree
    out = subprocess.run([sys.executable, "-c", _WORKER, "1" if configure else "0", str(steps)],
                         cwd=tree, env=env, capture_output=True, text=True, timeout=1800)
    if out.returncode != 0:
        raise RuntimeError(f"worker in {tree} failed:\n{out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--steps", type=int, default=8, help="timed steps per process")
    ap.add_argument("--old_tree", default="", help="a checkout whose import applied the settings")
    ap.add_argument("--out", default="")
    args = ap.parse_args(argv)
    variants = {"configured": (_REPO, True), "bare": (_REPO, False)}
    if args.old_tree:
        variants["old"] = (os.path.abspath(args.old_tree), False)
    times = {k: [] for k in variants}
    flags = {}
    for r in range(args.rounds):
        for name, (tree, configure) in variants.items():
            res = _run(tree, configure, args.steps)
            times[name].append(res["median_s"])
            flags[name] = res["xla_flags"]
            print(f"round {r + 1} {name:10s} {res['median_s']:.3f} s/step", flush=True)
    med = {k: statistics.median(v) for k, v in times.items()}
    result = {"median_step_s": med, "per_round": times, "xla_flags": flags,
              "ratio_to_configured": {k: med[k] / med["configured"] for k in med},
              "rounds": args.rounds, "steps": args.steps, "old_tree": args.old_tree}
    for k in med:
        print(f"{k:10s} median {med[k]:.3f} s/step, {med[k] / med['configured']:.3f}x configured"
              f" (XLA_FLAGS={flags[k]!r})")
    if args.out:
        os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
        with open(args.out + ".json", "w") as f:
            json.dump(result, f, indent=2)
    return result


if __name__ == "__main__":
    main()  # this script only launches workers; each worker chooses its own settings
