"""Where the error on a KITTI pair sits: road, objects, far field, edges; by row; by disparity.

    python benchmarks/kitti_diagnosis.py --checkpoint weights/small_real \
        --out benchmarks/results/kitti_diagnosis

For each KITTI pair of the real set (../shared/data/real, or --pairs), four maps are scored
against the sparse LiDAR ground truth:
  initial, refined  the model under the real-set protocol (downscaled by s = 0.94 D / max GT,
                    predicted, upsampled back), as `evaluate.py --dataset real` scores it;
  initial_s1, refined_s1  the same model at the pair's own size (s = 1), scored on the pixels
                    whose ground truth lies inside the model's range (gt < D): what the
                    downscale costs, on the same pixels;
  sgbm              OpenCV SGBM at native size (the real set's settings).

Regions (from the ground truth alone, no labels):
  road     pixels on the dominant ground plane: d = a y + b x + c fitted by RANSAC to the
           valid pixels of the lower half, inliers within max(1 px, 5 %) (KITTI's road is a
           plane whose disparity grows row by row);
  far      off-plane pixels with gt < 12 px (beyond about 32 m on KITTI's cameras);
  objects  the other off-plane pixels (vehicles, poles, walls, vegetation);
  edges    the paper's edge region (gt jumps > 1 px, dilated), whatever the region above.
Rows: eight bands of equal height over the rows holding ground truth. Disparity: bins of
the ground truth. On the road, the banding of a map: per image row, the median signed error
over the row's road pixels; its spread over rows (std) and the share of rows off by > 1 px.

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

DISP_BINS = (0, 8, 16, 32, 48, 1e9)
FAR_PX = 12.0


def ground_plane(gt: np.ndarray, valid: np.ndarray, *, iters: int = 400, seed: int = 0):
    """(road mask, (a, b, c)) of the plane d = a y + b x + c with most inliers among the
    valid pixels of the lower half, refitted by least squares on its inliers."""
    H, W = gt.shape
    ys, xs = np.nonzero(valid)
    d = gt[ys, xs].astype(np.float64)
    low = ys >= H // 2
    ly, lx, ld = ys[low], xs[low], d[low]
    rng = np.random.default_rng(seed)
    A_low = np.stack([ly, lx, np.ones_like(ly)], 1).astype(np.float64)

    def inliers(p, A, dd):
        r = np.abs(A @ p - dd)
        return r <= np.maximum(1.0, 0.05 * dd)

    best, best_n = None, -1
    for _ in range(iters):
        idx = rng.choice(len(ld), 3, replace=False)
        try:
            p = np.linalg.solve(A_low[idx], ld[idx])
        except np.linalg.LinAlgError:
            continue
        if p[0] <= 0:  # a ground plane's disparity grows downwards
            continue
        n = int(inliers(p, A_low, ld).sum())
        if n > best_n:
            best, best_n = p, n
    A = np.stack([ys, xs, np.ones_like(ys)], 1).astype(np.float64)
    m = inliers(best, A, d)
    best = np.linalg.lstsq(A[m], d[m], rcond=None)[0]
    m = inliers(best, A, d)
    road = np.zeros_like(valid)
    road[ys[m], xs[m]] = True
    return road, tuple(float(v) for v in best)


def scores(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray) -> dict:
    n = int(mask.sum())
    if n == 0:
        return {"pixels": 0}
    e = np.abs(pred[mask] - gt[mask])
    return {"pixels": n, "epe": float(e.mean()), "err_sum": float(e.sum()),
            "bad_3px": float(100 * (e > 3).mean()),
            "d1": float(100 * ((e > 3) & (e > 0.05 * gt[mask])).mean()),
            "bias": float((pred[mask] - gt[mask]).mean())}


def banding(pred: np.ndarray, gt: np.ndarray, road: np.ndarray, min_pixels: int = 20) -> dict:
    med = []
    for y in range(gt.shape[0]):
        m = road[y]
        if m.sum() >= min_pixels:
            med.append(float(np.median(pred[y, m] - gt[y, m])))
    med = np.asarray(med)
    return {"rows": int(len(med)), "row_error_std": float(med.std()) if len(med) else float("nan"),
            "rows_off_1px": float(100 * (np.abs(med) > 1).mean()) if len(med) else float("nan")}


def diagnose_pair(sample: dict, maps: dict, max_disp: float) -> dict:
    from stereodiff_jax.evaluation import metrics

    gt = sample["disp"].astype(np.float32)
    valid = sample["valid"].astype(bool) & np.isfinite(gt) & (gt > 0)
    road, plane = ground_plane(gt, valid)
    edge, _ = metrics.edge_region_masks(np.where(valid, gt, 0), max_disp=1e9)
    regions = {"all": valid, "road": road, "far": valid & ~road & (gt < FAR_PX),
               "objects": valid & ~road & (gt >= FAR_PX), "edges": edge & valid}
    rows = np.nonzero(valid.any(1))[0]
    bands = np.array_split(np.arange(rows.min(), rows.max() + 1), 8)
    rowmask = np.zeros((len(bands),) + gt.shape, bool)
    for i, b in enumerate(bands):
        rowmask[i, b] = True
    in_range = valid & (gt < max_disp)
    out = {"id": sample["id"], "size": list(gt.shape), "gt_max": float(gt[valid].max()),
           "plane": plane, "regions": {}, "rows": [], "disparity": [], "banding": {},
           "in_range_share": float(100 * in_range.sum() / valid.sum())}
    for meth, pred in maps.items():
        base = in_range if meth.endswith("_s1") else valid
        out["regions"][meth] = {r: scores(pred, gt, m & base) for r, m in regions.items()}
        out["banding"][meth] = banding(pred, gt, road & base)
    for i, b in enumerate(bands):
        out["rows"].append({"rows": [int(b[0]), int(b[-1])],
                            **{meth: scores(pred, gt, rowmask[i] & valid)
                               for meth, pred in maps.items() if not meth.endswith("_s1")}})
    for lo, hi in zip(DISP_BINS[:-1], DISP_BINS[1:]):
        m = valid & (gt >= lo) & (gt < hi)
        out["disparity"].append({"bin": [lo, hi if hi < 1e9 else None],
                                 **{meth: scores(pred, gt, m) for meth, pred in maps.items()
                                    if not meth.endswith("_s1")}})
    return out


def _fmt(v, pct=False):
    if v is None or (isinstance(v, float) and not np.isfinite(v)):
        return "-"
    return f"{v:.2f}" if pct else f"{v:.3f}"


def format_md(results: list, args, seconds: float) -> str:
    methods = ("initial", "refined", "initial_s1", "refined_s1", "sgbm")
    md = ["# Where the KITTI error sits", "",
          f"`python benchmarks/kitti_diagnosis.py --checkpoint {args.checkpoint}` "
          f"({seconds:.0f} s, {args.steps} reverse steps). EPE in px; D1 and bad-3 in %; "
          "share = the region's part of the refined map's summed error. `_s1`: predicted at "
          "the pair's own size, scored on the pixels with gt < D.", ""]
    for r in results:
        tot = r["regions"]["refined"]["all"]["err_sum"]
        md += [f"## {r['id']} ({r['size'][0]} x {r['size'][1]}, max GT {r['gt_max']:.1f} px, "
               f"protocol scale {r['scale']:.3f}; {r['in_range_share']:.1f} % of its ground "
               "truth below D)", "",
               f"Ground plane d = {r['plane'][0]:.4f} y + {r['plane'][1]:.4f} x + "
               f"{r['plane'][2]:.2f}.", "",
               "| region | pixels (%) | share of error (%) | "
               + " | ".join(f"{m} EPE" for m in methods) + " | "
               + " | ".join(f"{m} D1" for m in methods) + " | refined bias |",
               "|---|" + "---|" * (3 + 2 * len(methods))]
        n_all = r["regions"]["refined"]["all"]["pixels"]
        for reg in ("all", "road", "objects", "far", "edges"):
            rr = r["regions"]
            ref = rr["refined"][reg]
            if not ref["pixels"]:
                continue
            md.append(f"| {reg} | {100 * ref['pixels'] / n_all:.1f} | "
                      f"{100 * ref['err_sum'] / tot:.1f} | "
                      + " | ".join(_fmt(rr[m][reg].get("epe")) for m in methods) + " | "
                      + " | ".join(_fmt(rr[m][reg].get("d1"), True) for m in methods)
                      + f" | {ref['bias']:+.3f} |")
        md += ["", "Banding on the road (median signed error per row: std over rows, px; "
               "rows off by > 1 px, %): "
               + "; ".join(f"{m} {r['banding'][m]['row_error_std']:.2f} / "
                           f"{r['banding'][m]['rows_off_1px']:.0f}" for m in methods), ""]
        md += ["| rows | " + " | ".join(f"{m} EPE" for m in ("initial", "refined", "sgbm"))
               + " | refined share (%) |", "|---|---|---|---|---|"]
        for b in r["rows"]:
            if not b["refined"]["pixels"]:
                continue
            md.append(f"| {b['rows'][0]}-{b['rows'][1]} | "
                      + " | ".join(_fmt(b[m]["epe"]) for m in ("initial", "refined", "sgbm"))
                      + f" | {100 * b['refined']['err_sum'] / tot:.1f} |")
        md += ["", "| gt disparity | pixels (%) | "
               + " | ".join(f"{m} EPE" for m in ("initial", "refined", "sgbm")) + " |",
               "|---|---|---|---|---|"]
        for b in r["disparity"]:
            if not b["refined"]["pixels"]:
                continue
            hi = "" if b["bin"][1] is None else f"{b['bin'][1]:g}"
            md.append(f"| {b['bin'][0]:g}-{hi} | {100 * b['refined']['pixels'] / n_all:.1f} | "
                      + " | ".join(_fmt(b[m]["epe"]) for m in ("initial", "refined", "sgbm"))
                      + " |")
        md.append("")
    return "\n".join(md)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", default="weights/small_real")
    ap.add_argument("--root", default=os.path.join(os.path.dirname(_REPO), "shared", "data",
                                                   "real"))
    ap.add_argument("--pairs", default="kitti2012_000000,kitti2015_000000")
    ap.add_argument("--steps", type=int, default=4)
    ap.add_argument("--out", default="benchmarks/results/kitti_diagnosis")
    args = ap.parse_args(argv)

    from stereodiff_jax.data.datasets import RealPairs
    from stereodiff_jax.evaluation import baselines, scoring
    from stereodiff_jax.train.weights import load_weights

    t0 = time.perf_counter()
    variables, config = load_weights(args.checkpoint)
    D = float(config.model.max_disp)
    source = RealPairs(args.root, scenes=args.pairs.split(","))
    results = []
    for i in range(len(source)):
        s = source[i]
        scale = scoring.protocol_scale(s["gt_max"], D)
        kw = dict(config=config, num_steps=args.steps)
        p = scoring.predict_rescaled(variables, s["left"], s["right"], scale, **kw)
        p1 = scoring.predict_rescaled(variables, s["left"], s["right"], 1.0, **kw)
        sg = baselines.sgbm(s["left"], s["right"], scoring.sgbm_range(s["gt_max"]))
        maps = {"initial": p.initial, "refined": p.refined, "initial_s1": p1.initial,
                "refined_s1": p1.refined, "sgbm": sg}
        r = diagnose_pair(s, maps, D)
        r["scale"] = scale
        results.append(r)
        print(f"{s['id']}: refined EPE {r['regions']['refined']['all']['epe']:.3f}, "
              f"SGBM {r['regions']['sgbm']['all']['epe']:.3f}", flush=True)
    seconds = time.perf_counter() - t0
    md = format_md(results, args, seconds)
    from _common import write_outputs

    write_outputs(args.out, {"checkpoint": args.checkpoint, "steps": args.steps,
                             "seconds": seconds, "pairs": results}, md)
    print(md)


if __name__ == "__main__":
    from stereodiff_jax.runtime import configure_cpu

    configure_cpu()
    main()
