"""Same-run speed of a training step with and without the tools' CPU settings.

    python benchmarks/runtime_settings.py --rounds 3 --steps 8 [--config small] \
        [--old_tree /tmp/old] [--env NAME:K=V,...] [--compilation_cache DIR] \
        --out benchmarks/results/runtime_settings

Importing stereodiff_jax applies nothing; the command-line tools call
`stereodiff_jax.runtime.configure_cpu()` first (the XLA:CPU flag and the malloc settings).
This times the small config's jit-compiled training step (batch 2, 128 x 256, every part
trained) in fresh processes, alternating, so every variant sees the same host:
  configured   this tree, configure_cpu() called first (what train.py / make demo get)
  bare         this tree, nothing called (a library user who does not call it)
  old          --old_tree, a checkout of a commit whose import applied the settings
               (4385027 or earlier): the tools' speed before import stopped applying them
  NAME         --env NAME:K=V,...: configured, with these environment variables as well
               (thread settings of the OpenMP runtime that oneDNN's convolutions use)
The order of the variants rotates from round to round. Prints the median step time of each,
its page faults and the ratios to "configured"; writes OUT.json.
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
import json, os, resource, sys, time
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
config = load_config(os.path.join(os.getcwd(), "configs", sys.argv[3] + ".py"))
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
r0 = resource.getrusage(resource.RUSAGE_SELF)
for i in range(steps):
    t = time.perf_counter()
    state, m = step(state, batch, jax.random.fold_in(key, i))
    jax.block_until_ready(m)
    times.append(time.perf_counter() - t)
r1 = resource.getrusage(resource.RUSAGE_SELF)
print(json.dumps({"median_s": sorted(times)[len(times) // 2], "xla_flags":
                  os.environ.get("XLA_FLAGS", ""),
                  "minor_faults_per_step": (r1.ru_minflt - r0.ru_minflt) / steps,
                  "system_s_per_step": (r1.ru_stime - r0.ru_stime) / steps,
                  "user_s_per_step": (r1.ru_utime - r0.ru_utime) / steps}))
"""


def _run(tree: str, configure: bool, steps: int, cache: str, extra_env: dict = None,
         config: str = "small", prefix: tuple = ()) -> dict:
    env = {k: v for k, v in os.environ.items()
           if k not in ("XLA_FLAGS", "STEREODIFF_XLA_DEFAULTS", "STEREODIFF_MALLOC_DEFAULTS")}
    env.update(extra_env or {})
    env["PYTHONPATH"] = tree
    if cache:  # every variant runs the same program: compiled once, then loaded
        env["JAX_COMPILATION_CACHE_DIR"] = cache
    out = subprocess.run([*prefix, sys.executable, "-c", _WORKER, "1" if configure else "0", str(steps),
                          config],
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
    ap.add_argument("--config", default="small", help="a configs/ module (its training step)")
    ap.add_argument("--env", action="append", default=[], metavar="NAME:K=V[,K=V]",
                    help="one more variant: this tree, configured, with these environment "
                         "variables (e.g. omp1:OMP_NUM_THREADS=1); repeatable")
    ap.add_argument("--prefix", action="append", default=[], metavar="NAME:COMMAND",
                    help="one more variant: this tree, configured, the worker started under "
                         "this command (e.g. 'noaslr:setarch x86_64 -R', no address-space "
                         "randomisation); repeatable")
    ap.add_argument("--no_bare", action="store_true", help="leave out the bare variant")
    ap.add_argument("--compilation_cache", default="",
                    help="a persistent compilation cache for the workers: the training step "
                         "compiles in the first process only (the StableHLO is the same in "
                         "every variant), so more rounds fit in the same time")
    args = ap.parse_args(argv)
    variants = {"configured": (_REPO, True, {})}
    prefixes = {}
    if not args.no_bare:
        variants["bare"] = (_REPO, False, {})
    if args.old_tree:
        variants["old"] = (os.path.abspath(args.old_tree), False, {})
    for spec in args.prefix:
        name, _, command = spec.partition(":")
        if not name or not command.split() or name in variants:
            raise SystemExit(f"--prefix {spec!r}: want a new NAME:COMMAND")
        variants[name] = (_REPO, True, {})
        prefixes[name] = tuple(command.split())
    for spec in args.env:
        name, _, pairs = spec.partition(":")
        if not name or not pairs or name in variants:
            raise SystemExit(f"--env {spec!r}: want a new NAME:K=V[,K=V]")
        env = dict(kv.split("=", 1) for kv in pairs.split(","))
        variants[name] = (_REPO, True, env)
    times = {k: [] for k in variants}
    faults = {k: [] for k in variants}
    flags = {}
    names = list(variants)
    for r in range(args.rounds):
        # the order rotates, so each variant takes each place in a round equally often
        for name in names[r % len(names):] + names[: r % len(names)]:
            tree, configure, env = variants[name]
            res = _run(tree, configure, args.steps, args.compilation_cache, env, args.config,
                       prefixes.get(name, ()))
            times[name].append(res["median_s"])
            faults[name].append(res["minor_faults_per_step"])
            flags[name] = res["xla_flags"]
            print(f"round {r + 1} {name:10s} {res['median_s']:.3f} s/step, "
                  f"{res['minor_faults_per_step']:.0f} minor page faults and "
                  f"{res['system_s_per_step']:.3f} s system, {res.get('user_s_per_step', 0):.3f} s user "
                  "time per step", flush=True)
    med = {k: statistics.median(v) for k, v in times.items()}
    result = {"median_step_s": med, "per_round": times, "minor_faults_per_step": faults,
              "xla_flags": flags,
              "ratio_to_configured": {k: med[k] / med["configured"] for k in med},
              "rounds": args.rounds, "steps": args.steps, "old_tree": args.old_tree,
              "config": args.config, "env": {k: v[2] for k, v in variants.items()},
              "prefix": {k: " ".join(v) for k, v in prefixes.items()},
              "compilation_cache": bool(args.compilation_cache)}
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
