"""Uncertainty from sampling on the bundled Motorcycle pair: cost of K samples and AUSE.

    python benchmarks/uncertainty_cost.py --checkpoint weights/small_synthetic --samples 1,4,8 \
        --scale 0.5 --out benchmarks/results/uncertainty_motorcycle

1. Times `predict(num_samples=K)` for each K (median of --repeats calls after compilation)
   next to one ordinary prediction measured in the same run, and prints the ratios: the
   stereo part runs once, so K samples cost far less than K predictions.
2. With the largest K, scores the three uncertainty maps (seed spread, 1 - confidence,
   abs(refined - initial)) against the refined map's error: AUSE on EPE and bad-3 and
   Spearman's rho (`stereodiff_jax.evaluation.uncertainty`), and writes OUT.json, OUT.md, OUT.png
   (left image, error, the three maps) and OUT_sparsification.png.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import numpy as np  # noqa: E402


def _time(fn, repeats: int) -> float:
    fn()  # compile (and warm up)
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return float(np.median(times))


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", default="weights/small_synthetic")
    ap.add_argument("--samples", default="1,4,8")
    ap.add_argument("--steps", type=int, default=None)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--scale", type=float, default=0.5,
                    help="resize the pair (and its disparities) by this factor; at 1.0 the "
                         "small config's U-Net attention over all 1/4-resolution tokens of a "
                         "768 x 512 pad needs ~2.4 GB per sample")
    ap.add_argument("--out", default="benchmarks/results/uncertainty_motorcycle")
    args = ap.parse_args(argv)

    import jax

    from stereodiff_jax.evaluation import scoring as evaluation, uncertainty, viz
    from stereodiff_jax import inference
    from stereodiff_jax.train.checkpoint import restore_variables
    from stereodiff_jax.data import datasets, io

    variables, config = restore_variables(args.checkpoint)
    steps = int(args.steps or config.diffusion.num_steps)
    s = datasets.BundledMiddlebury()[0]
    if args.scale != 1.0:
        import cv2

        h, w = (int(round(n * args.scale)) for n in s["left"].shape[:2])
        for k in ("left", "right"):
            s[k] = cv2.resize(s[k], (w, h), interpolation=cv2.INTER_AREA)
        # disparities scale with the width; nearest keeps invalid pixels invalid
        s["disp"] = cv2.resize(s["disp"], (w, h), interpolation=cv2.INTER_NEAREST) * args.scale
        s["valid"] = cv2.resize(s["valid"].astype(np.uint8), (w, h),
                                interpolation=cv2.INTER_NEAREST).astype(bool)
    left, right = s["left"], s["right"]
    ks = [int(k) for k in args.samples.split(",") if k]

    def run(k):
        return inference.predict(variables, left, right, config=config, num_steps=steps,
                                 num_samples=k)

    single = _time(lambda: run(1), args.repeats)
    cost = {}
    for k in ks:
        t = single if k == 1 else _time(lambda k=k: run(k), args.repeats)
        cost[str(k)] = {"seconds": t, "ratio_to_one_prediction": t / single,
                        "k_predictions_ratio": float(k)}
        print(f"K = {k}: {t:.3f} s per pair ({t / single:.2f}x one prediction; {k} separate "
              f"predictions would be {k}x)", flush=True)

    kmax = max(ks)
    pred = run(kmax)
    valid = s["valid"] & (s["disp"] > 0)
    err = np.abs(pred.refined - s["disp"])
    acc = uncertainty.UncertaintyAccumulator()
    maps = evaluation.uncertainty_maps(pred)
    acc.update(maps, err, valid)
    summary = acc.summary()
    epe = float(err[valid].mean())
    report = {"checkpoint": args.checkpoint, "config": config.get("name", ""),
              "pair": f"Middlebury 2014 Motorcycle (bundled), {left.shape[1]} x "
                      f"{left.shape[0]} (scale {args.scale})", "num_steps": steps,
              "samples": kmax, "refined_epe": epe, "cost": cost,
              "device": str(jax.devices()[0].device_kind),
              "uncertainty": {m: {k: v for k, v in r.items() if not k.startswith("curve")}
                              for m, r in summary["maps"].items()},
              # How large each map is (its units: px, probability, px) on the valid pixels:
              # a map can rank errors only if it varies.
              "map_size": {m: {"mean": float(np.mean(v[valid])),
                               "p99": float(np.percentile(v[valid], 99)),
                               "max": float(np.max(v[valid]))} for m, v in maps.items()}}
    for m, z in report["map_size"].items():
        print(f"{m}: mean {z['mean']:.4g}, 99th percentile {z['p99']:.4g}, max {z['max']:.4g}",
              flush=True)
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out + ".json", "w") as f:
        json.dump(report, f, indent=2)
    text = uncertainty.format_table(
        f"Motorcycle at {left.shape[1]} x {left.shape[0]}, refined EPE {epe:.2f} px", summary,
        kmax)
    text += ("\n| K samples | s per pair | x one prediction |\n|---|---|---|\n"
             + "".join(f"| {k} | {c['seconds']:.2f} | {c['ratio_to_one_prediction']:.2f} |\n"
                       for k, c in cost.items()))
    with open(args.out + ".md", "w") as f:
        f.write(text)
    uncertainty.plot_curves(summary, args.out + "_sparsification.png",
                            f"Motorcycle: sparsification ({kmax} samples)")
    top = lambda a: max(float(np.percentile(a[valid], 99)), 1e-3)  # noqa: E731
    panels = [("left", left), ("refined error (KITTI colours)",
                               viz.error_to_color(pred.refined, s["disp"], valid))]
    for name, u in maps.items():
        panels.append((name, viz.disparity_to_color(u, top(u))))
    io.write_image(args.out + ".png", viz.compose(panels, columns=3))
    print(text)
    return report


if __name__ == "__main__":
    from stereodiff_jax.runtime import configure_cpu

    configure_cpu()  # the package's XLA:CPU and malloc settings, before JAX starts
    main()
