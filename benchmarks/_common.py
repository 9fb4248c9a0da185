"""Pieces the benchmark scripts share: writing a result as OUT.json + OUT.md, a random
training batch of a run's crop size, and the arguments and run of the real-pair probes. (Run as `python benchmarks/NAME.py`, a script finds
this module beside it.)"""

from __future__ import annotations

import json
import os


def write_outputs(out: str, record: dict, md: str) -> None:
    """Writes `record` to OUT.json and `md` to OUT.md, making OUT's folder if needed."""
    os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
    with open(out + ".json", "w") as f:
        json.dump(record, f, indent=1)
    with open(out + ".md", "w") as f:
        f.write(md)


def random_train_batch(run, disp_high: float, rng=None) -> dict:
    """A training batch of uniform noise images at `run`'s batch and crop size, disparities
    uniform in [1, disp_high), every pixel valid (for timing a step, not for learning);
    drawn from `rng` (a NumPy Generator; seed 0 when None)."""
    import numpy as np

    h, w = run.loop.crop_size
    B = run.loop.batch_size
    rng = np.random.default_rng(0) if rng is None else rng
    return {"left": rng.integers(0, 256, (B, h, w, 3)).astype(np.uint8),
            "right": rng.integers(0, 256, (B, h, w, 3)).astype(np.uint8),
            "disp": rng.uniform(1, disp_high, (B, h, w)).astype(np.float32),
            "valid": np.ones((B, h, w), bool)}


def epe_bias_d1(m: dict) -> str:
    """A probe row's cell: "EPE / signed bias / D1" of a map's scores (px, px, %)."""
    return f"{m['epe']:.3f} / {m['bias']:+.3f} / {m['d1']:.2f}"


def add_pair_probe_arguments(ap, *, weights: str, pairs: str, out: str) -> None:
    """The arguments every real-pair probe takes (kitti_probes.py, kitti_scale_probe.py,
    refiner_input_probe.py): --weights, --root (../shared/data/real), --pairs, --steps, --out."""
    repo = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    ap.add_argument("--weights", default=weights)
    ap.add_argument("--root", default=os.path.join(os.path.dirname(repo), "shared", "data",
                                                   "real"))
    ap.add_argument("--pairs", default=pairs)
    ap.add_argument("--steps", type=int, default=4)
    ap.add_argument("--out", default=out)


def run_pair_probe(args, probe, format_md, check_config=None) -> list:
    """A real-pair probe's run: loads `args.weights` (`check_config(config)` may refuse
    them), calls `probe(sample, variables, config)` on each of `args.pairs` of the real set
    at `args.root`, writes OUT.json / OUT.md (`format_md(results, args, seconds)`) and prints
    the table. Returns the per-pair results."""
    import time

    from stereodiff_jax.data.datasets import RealPairs
    from stereodiff_jax.train.weights import load_weights

    t0 = time.perf_counter()
    variables, config = load_weights(args.weights)
    if check_config is not None:
        check_config(config)
    source = RealPairs(args.root, scenes=args.pairs.split(","))
    results = []
    for i in range(len(source)):
        results.append(probe(source[i], variables, config))
        print(f"{results[-1]['id']}: done", flush=True)
    seconds = time.perf_counter() - t0
    md = format_md(results, args, seconds)
    write_outputs(args.out, {"weights": args.weights, "steps": args.steps, "seconds": seconds,
                             "pairs": results}, md)
    print(md)
    return results


def add_step_arguments(ap, *, default_config: str) -> None:
    """The arguments of the scripts that build one config's training step: the config, `--crop`,
    `--batch` and `--test_flags`; `step_run` reads them."""
    ap.add_argument("config", nargs="?", default=default_config)
    ap.add_argument("--crop", default="", help="H,W instead of the config's crop")
    ap.add_argument("--batch", type=int, default=0, help="instead of the config's batch")
    ap.add_argument("--test_flags", action="store_true",
                    help="compile with jax_disable_most_optimizations, as the tests do")


def step_run(args):
    """The parsed run (`config.parse_run`) of `add_step_arguments`' arguments, after
    `--test_flags` has switched XLA's optimisations off."""
    import jax

    from stereodiff_jax.config import load_config, parse_run

    if args.test_flags:
        jax.config.update("jax_disable_most_optimizations", True)
    config = load_config(args.config)
    if args.crop:
        config.train.crop_size = tuple(int(v) for v in args.crop.split(","))
    if args.batch:
        config.train.batch_size = args.batch
    return parse_run(config)
