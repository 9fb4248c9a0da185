"""Where a training second goes: the model step, rendering, augmentation, transfer, waiting.

    python benchmarks/data_cost.py --config configs/small_natural.py --steps 24 \
        --out benchmarks/results/data_cost_demo

Measured in one process, nothing else should run (each part alone, then the loop itself):
  render      `source[i]` alone: the scene generator, per pair;
  augment     the loader's per-sample work on rendered scenes (spatial augmentation, crop,
              per-view augmentation, batching), on one thread, per batch;
  pipeline    the training loader's `next()` alone, its reader threads ahead, per batch;
  transfer    the batch made a global device array (`jax.make_array_from_process_local_data`);
  model step  the jitted training step on one fixed batch, blocked each step, after compiling;
  loop        `train.loop.train` as `make demo` runs it, steady state (the first steps, which
              compile, left out): its wall time per step, the time its thread spent inside the
              loader's `next()`, and the rest (dispatch, waiting for the device).
Threads: the process's threads by name while the loop runs (XLA's pool, OpenMP's, grain's).
`--prerendered N`: the loop reads N scenes rendered before it starts, so it has every part
of the data but the rendering.

Writes OUT.json and OUT.md; `--set field=value` overrides config fields (as train.py does).
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import sys
import tempfile
import time

_REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if _REPO not in sys.path:
    sys.path.insert(0, _REPO)


def _threads() -> dict:
    names = collections.Counter()
    for tid in os.listdir("/proc/self/task"):
        try:
            with open(f"/proc/self/task/{tid}/comm") as f:
                name = f.read().strip()
        except OSError:
            continue
        names[name.rstrip("0123456789-_") or name] += 1
    return dict(names)


def _median(xs):
    xs = sorted(xs)
    return xs[len(xs) // 2] if xs else float("nan")


class _Prerendered:
    """The first `n` scenes of `source`, rendered once and served again by index mod n: the
    loop with every part of the data but the rendering."""

    def __init__(self, source, n: int):
        self._scenes = [source[i] for i in range(n)]
        self._len = len(source)

    def __len__(self):
        return self._len

    def __getitem__(self, i):
        return self._scenes[int(i) % len(self._scenes)]

    def __repr__(self):
        return f"_Prerendered({len(self._scenes)} scenes)"


def measure(config, steps: int, warmup: int, pairs: int, prerendered: int = 0) -> dict:
    import jax
    import numpy as np
    from jax.sharding import NamedSharding
    from jax.sharding import PartitionSpec as P

    from stereodiff_jax.config import parse_run
    from stereodiff_jax.data import pipeline
    from stereodiff_jax.train import loop as loop_lib
    from stereodiff_jax.train import step as step_lib

    run = parse_run(config)
    lp = run.loop
    source = loop_lib.build_source(config, "train")
    mesh = loop_lib.make_mesh()
    data_sh, repl = NamedSharding(mesh, P("data")), NamedSharding(mesh, P())

    # The model step first, before any loader exists (its reader threads would compete).
    rng = np.random.default_rng(0)
    batch = pipeline.random_crop(source[0], lp.crop_size, rng)
    batch = {k: np.stack([batch[k]] * lp.batch_size) for k in pipeline.TRAIN_KEYS}
    g = loop_lib._to_global(batch, data_sh)
    state = jax.device_put(step_lib.create_train_state(run, jax.random.PRNGKey(0)), repl)
    step_fn = jax.jit(lambda s, b, k: step_lib.train_step(s, b, k, settings=run.step),
                      in_shardings=(repl, data_sh, repl), out_shardings=(repl, repl),
                      donate_argnums=(0,))
    key = jax.random.PRNGKey(1)
    state, m = step_fn(state, g, key)
    jax.block_until_ready(m)
    ts = []
    for _ in range(max(steps // 2, 4)):
        t = time.perf_counter()
        state, m = step_fn(state, g, key)
        jax.block_until_ready(m)
        ts.append(time.perf_counter() - t)
    model = _median(ts)
    print(f"model step {model:.3f} s", flush=True)
    del state
    ts = []
    for _ in range(5):
        t = time.perf_counter()
        jax.block_until_ready(loop_lib._to_global(batch, data_sh))
        ts.append(time.perf_counter() - t)
    transfer = _median(ts)

    t = time.perf_counter()
    rendered = [source[i] for i in range(1, pairs + 1)]
    render = (time.perf_counter() - t) / pairs
    print(f"render {render:.3f} s per pair", flush=True)

    # The loader's per-sample work on those scenes, one after another on this thread.
    aug = lp.augment
    t = time.perf_counter()
    for i in range(0, pairs - lp.batch_size + 1, lp.batch_size):
        out = []
        for s in rendered[i:i + lp.batch_size]:
            if aug is not None and aug.spatial:
                s = pipeline.SpatialAugment(aug).random_map(s, rng)
            s = pipeline.random_crop(s, lp.crop_size, rng)
            if lp.photometric > 0:
                s = pipeline.photometric_jitter(s, lp.photometric, rng)
            if aug is not None and aug.views:
                s = pipeline.ViewAugment(aug).random_map(s, rng)
            out.append(s)
        {k: np.stack([o[k] for o in out]) for k in out[0]}
    augment = (time.perf_counter() - t) / (pairs // lp.batch_size)
    print(f"augment {augment:.3f} s per batch", flush=True)

    it = iter(pipeline.make_train_loader(
        source, batch_size=lp.batch_size, crop=lp.crop_size, seed=lp.seed + 7,
        worker_count=lp.worker_count, photometric=lp.photometric, augment=lp.augment,
        **{k: getattr(lp, k) for k in ("read_threads", "read_buffer", "scene_reuse")
           if hasattr(lp, k)}))
    batches = max(pairs // lp.batch_size, 2)
    next(it)
    t = time.perf_counter()
    for _ in range(batches):
        next(it)
    pipe = (time.perf_counter() - t) / batches
    print(f"loader {pipe:.3f} s per batch", flush=True)
    del it
    time.sleep(2.0)

    # The loop itself, with its loader's next() timed from inside.
    inside = []
    orig = pipeline.make_train_loader

    class Timed:
        def __init__(self, loader):
            self._it = iter(loader)

        def __iter__(self):
            return self

        def __next__(self):
            t0 = time.perf_counter()
            b = next(self._it)
            inside.append(time.perf_counter() - t0)
            return b

        def get_state(self):
            return self._it.get_state()

        def set_state(self, s):
            return self._it.set_state(s)

    pipeline.make_train_loader = lambda *a, **k: Timed(orig(*a, **k))
    orig_build = loop_lib.build_source
    if prerendered > 0:
        cache = _Prerendered(source, prerendered)
        loop_lib.build_source = lambda c, which="train": (
            cache if which == "train" else orig_build(c, which))
    stamps, threads = [], {}

    def on_step(step, state):
        # Dispatch is asynchronous: the first and last stamps wait for the step to finish,
        # so the steady interval holds the steps' execution, not only their dispatch.
        if len(stamps) in (warmup, warmup + steps):
            jax.block_until_ready(state)
        stamps.append(time.perf_counter())
        if len(stamps) == warmup + steps // 2:
            threads.update(_threads())
        return len(stamps) > warmup + steps  # ends the run (one checkpoint in a temp dir)

    c = config.copy_and_resolve_references()
    c.train.checkpoint_every_steps = 10 ** 6
    c.train.log_every_steps = 10 ** 6
    c.train.init_from = ""
    try:
        with tempfile.TemporaryDirectory() as workdir:
            loop_lib.train(c, workdir, progress=False, on_step=on_step)
    finally:
        pipeline.make_train_loader = orig
        loop_lib.build_source = orig_build
    steady = stamps[warmup:warmup + steps + 1]
    loop_wall = (steady[-1] - steady[0]) / (len(steady) - 1)
    loop_next = float(np.mean(inside[warmup + 1:warmup + steps + 1]))
    return {
        "batch_size": lp.batch_size, "crop": list(lp.crop_size),
        "render_s_per_pair": render, "pipeline_s_per_batch": pipe,
        "augment_s_per_batch": augment,
        "transfer_s_per_batch": transfer, "model_step_s": model,
        "loop_s_per_step": loop_wall, "loop_next_s_per_step": loop_next,
        "loop_rest_s_per_step": loop_wall - loop_next,
        "loop_over_model": loop_wall / model, "threads": threads,
        "cpu_count": os.cpu_count(), "steps_timed": len(steady) - 1,
        "prerendered": int(prerendered),
    }


def to_markdown(name: str, r: dict) -> str:
    rows = [
        ("render (scene generator), per batch", r["render_s_per_pair"] * r["batch_size"]),
        ("augmentation + crop + batching, per batch", r["augment_s_per_batch"]),
        ("loader next() alone (its reader thread ahead), per batch", r["pipeline_s_per_batch"]),
        ("host-to-device transfer, per batch", r["transfer_s_per_batch"]),
        ("model step alone (blocked)", r["model_step_s"]),
        ("loop: wall time per step", r["loop_s_per_step"]),
        ("loop: inside the loader's next()", r["loop_next_s_per_step"]),
        ("loop: the rest (dispatch, waiting for the step)", r["loop_rest_s_per_step"]),
    ]
    out = [f"{name}: batch {r['batch_size']} of {r['crop'][0]} x {r['crop'][1]} crops, "
           f"{r['steps_timed']} steady loop steps, {r['cpu_count']} cores", "",
           "| part | s |", "|---|---:|"]
    out += [f"| {k} | {v:.3f} |" for k, v in rows]
    out += ["", f"loop / model step alone: {r['loop_over_model']:.2f}; threads during the loop: "
            + ", ".join(f"{k} x{v}" for k, v in sorted(r["threads"].items())), ""]
    return "\n".join(out)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default=os.path.join(_REPO, "configs", "small_natural.py"))
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE")
    ap.add_argument("--steps", type=int, default=24, help="steady loop steps timed")
    ap.add_argument("--warmup", type=int, default=3, help="loop steps left out (compile)")
    ap.add_argument("--pairs", type=int, default=12, help="pairs rendered for the render time")
    ap.add_argument("--prerendered", type=int, default=0, metavar="N",
                    help="the loop reads N scenes rendered before it starts (0: renders live)")
    ap.add_argument("--out", default="")
    args = ap.parse_args(argv)

    from absl import logging

    from stereodiff_jax.config import apply_overrides, load_config, parse_overrides

    logging.set_verbosity(logging.WARNING)
    config = load_config(args.config)
    apply_overrides(config, parse_overrides(args.set))
    r = measure(config, args.steps, args.warmup, args.pairs, args.prerendered)
    r["config"] = os.path.relpath(args.config, _REPO)
    r["set"] = args.set
    text = to_markdown(r["config"] + "".join(f" {s}" for s in args.set)
                       + (f" --prerendered {args.prerendered}" if args.prerendered else ""), r)
    print(text)
    if args.out:
        os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
        with open(args.out + ".json", "w") as f:
            json.dump(r, f, indent=2)
        with open(args.out + ".md", "w") as f:
            f.write(text)


if __name__ == "__main__":
    from stereodiff_jax.runtime import configure_cpu

    configure_cpu()
    main()
