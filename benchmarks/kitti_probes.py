"""What the model's KITTI error responds to: image size, photometry, sub-pixel shifts, and
how much of its signed error SGBM shares.

    python benchmarks/kitti_probes.py --weights weights/small_outdoor2 \
        --out benchmarks/results/kitti_probes_outdoor2

On each KITTI pair of the real set, under the real-set protocol (downscale by
s = 0.94 D / max GT, predict, upsample, divide by s), every map scored on all pixels with
ground truth (EPE, mean signed error "bias", D1):
  tiles      the downscaled pair predicted whole and in tiles of --tile_width columns
             (each tile's first --overlap columns, which lack their matches in the right
             view, are taken from the tile before): does the frame's size, through the
             global attention and GroupNorm statistics, change the answer?
  photometry the pair with both views desaturated, saturated x2, brighter (x1.5), darker
             (x0.6), or under a gamma of 0.6: does the error follow the colour and exposure?
  shifts     the right view resampled 0.5 px to either side, scored against the ground truth
             shifted the same way: a model that follows sub-pixel shifts keeps its bias.
  shared     the median signed error on the pixels within 3 px, for the model and for SGBM at
             native size: the part of a bias both methods show lies in the pair (its ground
             truth or calibration), not in the model.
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


def _sat(x, f):
    g = x.astype(np.float32).mean(-1, keepdims=True)
    return np.clip(g + f * (x - g), 0, 255).astype(np.uint8)


def _gain(x, g):
    return np.clip(x.astype(np.float32) * g, 0, 255).astype(np.uint8)


def _gamma(x, g):
    return np.clip(255.0 * (x / 255.0) ** g, 0, 255).astype(np.uint8)


def _shift(x, dx):
    """x sampled at column u + dx (bilinear): its content moves dx px to the left."""
    import cv2

    H, W = x.shape[:2]
    mx, my = np.meshgrid(np.arange(W, dtype=np.float32) + np.float32(dx),
                         np.arange(H, dtype=np.float32))
    return cv2.remap(x, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT_101)


# name -> (left transform, right transform, what it adds to the true disparity)
PHOTOMETRY = {
    "grey": (lambda x: _sat(x, 0.0),) * 2 + (0.0,),
    "saturation x2": (lambda x: _sat(x, 2.0),) * 2 + (0.0,),
    "gain 1.5": (lambda x: _gain(x, 1.5),) * 2 + (0.0,),
    "gain 0.6": (lambda x: _gain(x, 0.6),) * 2 + (0.0,),
    "gamma 0.6": (lambda x: _gamma(x, 0.6),) * 2 + (0.0,),
}
# right(u) sampled at u - 0.5: its content moves right, so d = x_l - x_r falls by 0.5
SHIFTS = {
    "right view +0.5 px": (lambda x: x, lambda x: _shift(x, -0.5), -0.5),
    "right view -0.5 px": (lambda x: x, lambda x: _shift(x, 0.5), 0.5),
}


def score(pred, gt, valid) -> dict:
    e = (pred - gt)[valid]
    g = gt[valid]
    return {"epe": float(np.abs(e).mean()), "bias": float(e.mean()),
            "d1": float(100.0 * np.mean((np.abs(e) > 3.0) & (np.abs(e) > 0.05 * g)))}


def tiled_predict(predict, left, right, width: int, overlap: int):
    """(refined, initial) of `predict(left, right)` run on column tiles of `width`."""
    H, W = left.shape[:2]
    if W <= width:
        p = predict(left, right)
        return p.refined, p.initial
    x0s = list(range(0, W - width + 1, width - overlap))
    if x0s[-1] != W - width:
        x0s.append(W - width)
    ref, ini = np.zeros((H, W), np.float32), np.zeros((H, W), np.float32)
    for k, x0 in enumerate(x0s):
        p = predict(np.ascontiguousarray(left[:, x0:x0 + width]),
                    np.ascontiguousarray(right[:, x0:x0 + width]))
        a = 0 if k == 0 else x0 + overlap
        ref[:, a:x0 + width] = p.refined[:, a - x0:]
        ini[:, a:x0 + width] = p.initial[:, a - x0:]
    return ref, ini


def probe_pair(sample, variables, config, steps, width, overlap) -> dict:
    import cv2

    from stereodiff_jax import inference
    from stereodiff_jax.evaluation import baselines, scoring

    D = float(config.model.max_disp)
    gt = sample["disp"]
    valid = sample["valid"].astype(bool) & np.isfinite(gt)
    scale = scoring.protocol_scale(sample["gt_max"], D)
    H, W = gt.shape
    kw = dict(config=config, num_steps=steps)
    rows = {}

    def run(left, right):
        return scoring.predict_rescaled(variables, left, right, scale, **kw)

    base = run(sample["left"], sample["right"])
    rows["whole frame"] = {"refined": score(base.refined, gt, valid),
                           "initial": score(base.initial, gt, valid)}
    # the tiles, at the protocol's size
    if scale < 1.0:
        w, h = max(1, int(round(W * scale))), max(1, int(round(H * scale)))
        small = [cv2.resize(np.ascontiguousarray(x), (w, h), interpolation=cv2.INTER_AREA)
                 for x in (sample["left"], sample["right"])]
        sx = w / W
    else:
        small, sx = [sample["left"], sample["right"]], 1.0
    ref, ini = tiled_predict(lambda l, r: inference.predict(variables, l, r, **kw),
                             small[0], small[1], width, overlap)

    def up(x):
        if sx == 1.0:
            return x
        return cv2.resize(x, (W, H), interpolation=cv2.INTER_LINEAR) / np.float32(sx)

    rows[f"tiles of {width} columns"] = {"refined": score(up(ref), gt, valid),
                                         "initial": score(up(ini), gt, valid)}
    for name, (fl, fr, off) in {**PHOTOMETRY, **SHIFTS}.items():
        p = run(fl(sample["left"]), fr(sample["right"]))
        rows[name] = {"refined": score(p.refined, gt + off, valid),
                      "initial": score(p.initial, gt + off, valid)}
    sg = baselines.sgbm(sample["left"], sample["right"], scoring.sgbm_range(sample["gt_max"]))
    shared = {}
    for name, m in (("refined", base.refined), ("sgbm", sg)):
        ok = valid & np.isfinite(m) & (m > 0)
        e = (m - gt)[ok]
        near = np.abs(e) < 3.0
        shared[name] = {"mean": float(e.mean()), "median": float(np.median(e)),
                        "median_within_3px": float(np.median(e[near])),
                        "below_gt_within_3px": float(np.mean(e[near] < 0))}
    return {"id": sample["id"], "scale": scale, "rows": rows, "shared": shared}


def format_md(results, args, seconds) -> str:
    lines = ["# What the KITTI error responds to", "",
             f"`python benchmarks/kitti_probes.py --weights {args.weights} --tile_width "
             f"{args.tile_width} --overlap {args.overlap}` ({seconds:.0f} s, {args.steps} reverse "
             "steps). EPE and bias (mean signed error) in px, D1 in %, on every pixel with "
             "ground truth, under the real-set protocol.", ""]
    for r in results:
        lines += [f"## {r['id']} (protocol scale {r['scale']:.3f})", "",
                  "| probe | refined EPE | refined bias | refined D1 | initial EPE | initial bias |",
                  "|---|---:|---:|---:|---:|---:|"]
        for name, row in r["rows"].items():
            a, b = row["refined"], row["initial"]
            lines.append(f"| {name} | {a['epe']:.3f} | {a['bias']:+.3f} | {a['d1']:.2f} | "
                         f"{b['epe']:.3f} | {b['bias']:+.3f} |")
        lines += ["", "| signed error (px) | mean | median | median within 3 px | "
                  "below the truth, within 3 px |", "|---|---:|---:|---:|---:|"]
        for name, s in r["shared"].items():
            lines.append(f"| {name} | {s['mean']:+.3f} | {s['median']:+.3f} | "
                         f"{s['median_within_3px']:+.3f} | {100 * s['below_gt_within_3px']:.0f} % |")
        lines.append("")
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    from _common import add_pair_probe_arguments, run_pair_probe

    add_pair_probe_arguments(ap, weights="weights/small_outdoor2",
                             pairs="kitti2012_000000,kitti2015_000000",
                             out="benchmarks/results/kitti_probes")
    ap.add_argument("--tile_width", type=int, default=384)
    ap.add_argument("--overlap", type=int, default=96)
    args = ap.parse_args(argv)
    if args.overlap >= args.tile_width:
        ap.error(f"--overlap {args.overlap} must be below --tile_width {args.tile_width}")
    run_pair_probe(args, lambda sample, variables, config: probe_pair(
        sample, variables, config, args.steps, args.tile_width, args.overlap), format_md)


if __name__ == "__main__":
    from stereodiff_jax.runtime import configure_cpu

    configure_cpu()
    main()
