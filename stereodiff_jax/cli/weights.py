"""Writes a training checkpoint's inference weights as a portable weights folder.

    python -m stereodiff_jax.cli.weights --checkpoint runs/curve_long --out weights/small_synthetic \
        --info "trained_on=procedural synthetic pairs (configs/small.py)"

or the mean of weights folders of one network and lineage (`train.checkpoint.average_weights`):

    python -m stereodiff_jax.cli.weights --average weights/small_outdoor2,weights/small_outdoor3 \
        --out weights/small_outdoor23

The folder (variables.npz, config.json, info.json) is described in stereodiff_jax/train/weights.py;
`evaluate.py --checkpoint DIR` reads it like a training checkpoint.
"""

from __future__ import annotations

import argparse
import os

from stereodiff_jax.train.checkpoint import Checkpointer, average_weights, restore_variables
from stereodiff_jax.train.weights import save_weights


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    src = ap.add_mutually_exclusive_group(required=True)
    src.add_argument("--checkpoint", help="a training checkpoint (workdir)")
    src.add_argument("--average", help="comma list of weights folders to average")
    ap.add_argument("--fractions", default=None,
                    help="with --average: comma list of weights summing to 1 (default equal)")
    ap.add_argument("--out", required=True)
    ap.add_argument("--step", type=int, default=None)
    ap.add_argument("--info", action="append", default=[], metavar="KEY=VALUE")
    args = ap.parse_args(argv)
    info = dict(kv.partition("=")[::2] for kv in args.info)
    if args.average:
        paths = [p for p in args.average.split(",") if p]
        try:
            fr = (None if args.fractions is None
                  else [float(f) for f in args.fractions.split(",")])
            variables, config = average_weights(paths, fr)
        except ValueError as e:  # a fraction that is not a number, or refused folders
            ap.error(f"--average {args.average} --fractions {args.fractions}: {e}")
        info.update(averaged=paths, fractions=fr or [1.0 / len(paths)] * len(paths))
        save_weights(variables, config, args.out, info)
        print(f"wrote {args.out} (mean of {', '.join(paths)})")
        return
    variables, config = restore_variables(args.checkpoint, args.step)
    d = os.path.abspath(args.checkpoint)
    d = os.path.join(d, "checkpoints") if os.path.isdir(os.path.join(d, "checkpoints")) else d
    ck = Checkpointer(d, async_save=False)
    step = args.step if args.step is not None else ck.latest_step()
    ck.close()
    info.update(step=int(step), source_checkpoint=os.path.relpath(d),
                ema=bool(float(config.train.get("ema_decay", 0.0)) > 0))
    save_weights(variables, config, args.out, info)
    print(f"wrote {args.out} (step {step})")


if __name__ == "__main__":
    from stereodiff_jax.runtime import configure_cpu

    configure_cpu()  # the package's XLA:CPU and malloc settings, before JAX starts
    main()
