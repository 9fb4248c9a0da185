"""Does a finer volume at test time help on KITTI? The same weights run with a wider range
and on an upsampled pair, no retraining.

    python benchmarks/kitti_scale_probe.py --weights weights/small_outdoor3 \
        --out benchmarks/results/kitti_scale_probe_outdoor3

The network's parameters do not depend on its range D (the cost volumes gain planes, the
3-D convolutions slide over them), so one set of weights runs at D and at 2 D. Four
settings, each scored against the sparse ground truth on every valid pixel (EPE, mean
signed error "bias", D1):
  protocol      D, the pair downscaled by the real set's s = 0.94 D / max GT (what
                `evaluate.py --dataset real` scores);
  volumes 2D    the same, with cost volumes of range 2 D (`model.volume_max_disp`) and the
                refinement's normalisation at D: the soft-argmin no longer meets the top of
                its range on the nearest pixels;
  2D, s = 1     range 2 D at the pair's own size: no downscale, but the refinement's
                normalised space 2 d / D - 1 is twice as coarse as in training;
  2D, 2s        range 2 D on the pair upsampled to twice the protocol's size (bilinear),
                the maps area-downsampled back and divided by the factor used: every
                normalised value is what it is under the protocol, and the last cost volume
                samples the scene twice as finely. Too large for this machine's memory
                whole, so it runs in column tiles (`kitti_probes.tiled_predict`).
Writes OUT.json and OUT.md.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

_REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if _REPO not in sys.path:
    sys.path.insert(0, _REPO)

import numpy as np


def probe_pair(sample, variables, config, steps, tile_width, overlap) -> dict:
    import cv2

    from kitti_probes import score, tiled_predict
    from stereodiff_jax import inference
    from stereodiff_jax.evaluation import scoring

    D = int(config.model.max_disp)
    wide = config.copy_and_resolve_references()
    wide.model.max_disp = 2 * D
    gt, valid = sample["disp"], sample["valid"].astype(bool) & np.isfinite(sample["disp"])
    H, W = gt.shape
    s = scoring.protocol_scale(sample["gt_max"], float(D))
    rows = {}

    def record(name, refined, initial, seconds, scale, d):
        rows[name] = {"refined": score(refined, gt, valid), "initial": score(initial, gt, valid),
                      "seconds": seconds, "scale": scale, "max_disp": d}
        print(f"{sample['id']} {name}: refined EPE {rows[name]['refined']['epe']:.3f} "
              f"({seconds:.0f} s)", flush=True)

    t = time.perf_counter()
    p = scoring.predict_rescaled(variables, sample["left"], sample["right"], s, config=config,
                                 num_steps=steps)
    record("protocol", p.refined, p.initial, time.perf_counter() - t, s, D)
    volumes = config.copy_and_resolve_references()
    volumes.model.volume_max_disp = 2 * D
    t = time.perf_counter()
    p = scoring.predict_rescaled(variables, sample["left"], sample["right"], s, config=volumes,
                                 num_steps=steps)
    record("volumes 2D", p.refined, p.initial, time.perf_counter() - t, s, 2 * D)
    t = time.perf_counter()
    p = inference.predict(variables, sample["left"], sample["right"], config=wide,
                          num_steps=steps)
    record("2D, s = 1", p.refined, p.initial, time.perf_counter() - t, 1.0, 2 * D)

    h, w = int(round(H * 2 * s)), int(round(W * 2 * s))
    big = [cv2.resize(np.ascontiguousarray(x), (w, h), interpolation=cv2.INTER_LINEAR)
           for x in (sample["left"], sample["right"])]
    t = time.perf_counter()
    ref, ini = tiled_predict(lambda l, r: inference.predict(variables, l, r, config=wide,
                                                            num_steps=steps),
                             big[0], big[1], tile_width, overlap)

    def down(x):
        return cv2.resize(x, (W, H), interpolation=cv2.INTER_AREA) / np.float32(w / W)

    record("2D, 2s", down(ref), down(ini), time.perf_counter() - t, 2 * s, 2 * D)
    return {"id": sample["id"], "rows": rows}


def format_md(results, args, seconds) -> str:
    from _common import epe_bias_d1

    lines = [f"# KITTI at a finer test-time volume: `{args.weights}`, {args.steps} steps", "",
             f"`python benchmarks/kitti_scale_probe.py --weights {args.weights}` "
             f"({seconds:.0f} s; tiles of {args.tile_width} columns, {args.overlap} overlap)", "",
             "| pair | setting | scale | volumes' D | initial EPE / bias / D1 | refined EPE / bias / D1 | s |",
             "|---|---|---:|---:|---|---|---:|"]
    for r in results:
        for name, row in r["rows"].items():
            lines.append(f"| {r['id']} | {name} | {row['scale']:.3f} | {row['max_disp']} | "
                         f"{epe_bias_d1(row['initial'])} | {epe_bias_d1(row['refined'])} | "
                         f"{row['seconds']:.0f} |")
    return "\n".join(lines) + "\n"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    from _common import add_pair_probe_arguments, run_pair_probe

    add_pair_probe_arguments(ap, weights="weights/small_outdoor3", pairs="kitti2012_000000",
                             out="benchmarks/results/kitti_scale_probe")
    ap.add_argument("--tile_width", type=int, default=768)
    ap.add_argument("--overlap", type=int, default=192)
    args = ap.parse_args(argv)
    if args.overlap >= args.tile_width:
        ap.error(f"--overlap {args.overlap} must be below --tile_width {args.tile_width}")

    def check(config):
        if args.overlap < 2 * config.model.max_disp:
            ap.error(f"--overlap {args.overlap} must cover the doubled range "
                     f"{2 * config.model.max_disp}: a tile's first columns lack their matches")

    run_pair_probe(args, lambda sample, variables, config: probe_pair(
        sample, variables, config, args.steps, args.tile_width, args.overlap), format_md, check)


if __name__ == "__main__":
    from stereodiff_jax.runtime import configure_cpu

    configure_cpu()
    main()
