"""Does averaging predictions of transformed copies of a pair (test-time augmentation) lower
the error of the same weights?

    python benchmarks/tta_probe.py --weights weights/small_outdoor2 \
        --out benchmarks/results/tta_probe_outdoor2

On each pair (real-set protocol: downscale by s = 0.94 D / max GT, predict, upsample,
divide by s; scored on every pixel with ground truth):
  vertical flip  both views turned upside down (rows still match, so the disparities are
                 unchanged), predicted, turned back; and the mean of that map and the
                 pair's own;
  shifts         both views moved by (dy, dx) pixels of the predicted size (reflected rows
                 and columns added at the top and left, dropped again after), which moves
                 the scene against the network's quarter-resolution grid; each map alone,
                 and the means of the first 2 and of all of them.
The horizontal flip is left out: turning a pair left-right makes the right view the
reference, whose map is not the left view's.
Writes OUT.json and OUT.md.
"""

from __future__ import annotations

import argparse
import os
import sys

_REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if _REPO not in sys.path:
    sys.path.insert(0, _REPO)

import numpy as np

from kitti_probes import score  # noqa: E402  (benchmarks/ is on the path when run as a script)


def _pad_top_left(x, dy: int, dx: int):
    return np.ascontiguousarray(np.pad(x, ((dy, 0), (dx, 0), (0, 0)), mode="reflect"))


def probe_pair(sample, variables, config, steps, shifts) -> dict:
    from stereodiff_jax.evaluation import scoring

    D = float(config.model.max_disp)
    gt = sample["disp"]
    valid = sample["valid"].astype(bool) & np.isfinite(gt)
    scale = scoring.protocol_scale(sample["gt_max"], D)
    kw = dict(config=config, num_steps=steps)

    def run(left, right):
        return scoring.predict_rescaled(variables, left, right, scale, **kw)

    rows = {}
    maps = []
    for dy, dx in shifts:
        py, px = int(round(dy / scale)), int(round(dx / scale))  # at the pair's own size
        p = run(_pad_top_left(sample["left"], py, px), _pad_top_left(sample["right"], py, px))
        maps.append((p.refined[py:, px:], p.initial[py:, px:]))
        rows[f"shift {dy}, {dx}"] = maps[-1]
    own = maps[0]  # shifts start at (0, 0): the pair as scored
    flip = run(np.ascontiguousarray(sample["left"][::-1]),
               np.ascontiguousarray(sample["right"][::-1]))
    rows["vertical flip"] = (flip.refined[::-1], flip.initial[::-1])
    rows["mean of the pair's own and the flip"] = tuple(
        0.5 * (own[i] + rows["vertical flip"][i]) for i in range(2))
    rows["mean of the first 2 shifts"] = tuple(np.mean([m[i] for m in maps[:2]], 0)
                                               for i in range(2))
    rows[f"mean of the {len(maps)} shifts"] = tuple(np.mean([m[i] for m in maps], 0)
                                                    for i in range(2))
    return {"id": sample["id"], "scale": scale,
            "rows": {k: {"refined": score(r, gt, valid), "initial": score(i, gt, valid)}
                     for k, (r, i) in rows.items()}}


def format_md(results, args, seconds) -> str:
    names = list(results[0]["rows"])
    lines = ["# Test-time averaging", "",
             f"`python benchmarks/tta_probe.py --weights {args.weights} --pairs {args.pairs} "
             f"--shifts {args.shifts}` ({seconds:.0f} s, {args.steps} reverse steps). Refined "
             "EPE (px) on every pixel with ground truth, under the real-set protocol; the "
             "initial map's in brackets. Shifts are (rows, columns) at the predicted size.", "",
             "| pair | " + " | ".join(names) + " |", "|---|" + "---:|" * len(names)]
    for r in results:
        lines.append(f"| {r['id']} | " + " | ".join(
            f"{r['rows'][n]['refined']['epe']:.3f} ({r['rows'][n]['initial']['epe']:.3f})"
            for n in names) + " |")
    lines.append("| mean | " + " | ".join(
        f"{np.mean([r['rows'][n]['refined']['epe'] for r in results]):.3f} "
        f"({np.mean([r['rows'][n]['initial']['epe'] for r in results]):.3f})"
        for n in names) + " |")
    return "\n".join(lines + [""])


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    from _common import add_pair_probe_arguments, run_pair_probe

    add_pair_probe_arguments(
        ap, weights="weights/small_outdoor2",
        pairs="eth3d_playground_1l,kitti2012_000000,kitti2015_000000,mb2001_tsukuba,"
              "mb2006t_lampshade1,mb2006t_midd1,mb2006t_monopoly,mb2006t_wood1",
        out="benchmarks/results/tta_probe")
    ap.add_argument("--shifts", default="0:0,2:2,1:3,3:1",
                    help="(rows:columns) shifts at the predicted size; the first must be 0:0")
    args = ap.parse_args(argv)
    try:
        shifts = [tuple(int(v) for v in s.split(":")) for s in args.shifts.split(",")]
    except ValueError:
        shifts = []
    if not shifts or shifts[0] != (0, 0) or any(len(s) != 2 or min(s) < 0 for s in shifts):
        ap.error(f"--shifts {args.shifts}: pairs rows:columns >= 0, the first 0:0")
    run_pair_probe(args, lambda sample, variables, config: probe_pair(
        sample, variables, config, args.steps, shifts), format_md)


if __name__ == "__main__":
    from stereodiff_jax.runtime import configure_cpu

    configure_cpu()
    main()
