"""The rectification check on the real pairs: as given, shifted and rotated.

    python benchmarks/rectification_offsets.py --root ../shared/data/real \
        --out benchmarks/results/rectification_offsets

For every pair folder (im0.png, im1.png) `stereodiff_jax.depth.vertical_offset` measures the
median vertical offset and its spread for the pair as given, with the right view shifted down
by 2 and 3 rows and up by 2, and rotated by 1 and 2 degrees about its centre. Writes OUT.json
(every number) and OUT.md (the table and the extremes that set RECTIFIED_TOLERANCE_PX).

--detector orb measures the same statistics from ORB matches (4000 features, ratio test and
cross check, as the check would with ORB) for comparison: ORB's keypoints lie on its
pyramid's pixel grid, which quantises dy.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

_REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if _REPO not in sys.path:
    sys.path.insert(0, _REPO)

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from stereodiff_jax.data import io  # noqa: E402
from stereodiff_jax.depth import rectification  # noqa: E402


def shift_rows(img: np.ndarray, rows: int) -> np.ndarray:
    """The image moved down by `rows` (up when negative), edge rows repeated."""
    m = np.float32([[1, 0, 0], [0, 1, rows]])
    return cv2.warpAffine(img, m, (img.shape[1], img.shape[0]), flags=cv2.INTER_NEAREST,
                          borderMode=cv2.BORDER_REPLICATE)


def rotate(img: np.ndarray, degrees: float) -> np.ndarray:
    """The image rotated about its centre (bilinear, reflected border)."""
    h, w = img.shape[:2]
    m = cv2.getRotationMatrix2D(((w - 1) / 2, (h - 1) / 2), degrees, 1.0)
    return cv2.warpAffine(img, m, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)


def orb_offset(left, right) -> rectification.VerticalOffset:
    """vertical_offset's statistics from ORB matches (the comparison of --detector orb)."""
    gl, gr = (cv2.cvtColor(a, cv2.COLOR_RGB2GRAY) for a in (left, right))
    orb = cv2.ORB_create(nfeatures=4000, fastThreshold=5)
    (kl, dl), (kr, dr) = orb.detectAndCompute(gl, None), orb.detectAndCompute(gr, None)
    matcher = cv2.BFMatcher(cv2.NORM_HAMMING)
    back = {m.queryIdx: m.trainIdx for m in matcher.match(dr, dl)}
    dy = np.array([kr[m.trainIdx].pt[1] - kl[m.queryIdx].pt[1]
                   for m, s in (p for p in matcher.knnMatch(dl, dr, k=2) if len(p) == 2)
                   if m.distance < rectification.RATIO * s.distance
                   and back.get(m.trainIdx) == m.queryIdx])
    if dy.size == 0:
        return rectification.VerticalOffset(float("nan"), float("nan"), 0)
    med = float(np.median(dy))
    return rectification.VerticalOffset(med, float(1.4826 * np.median(np.abs(dy - med))),
                                        int(dy.size))


VARIANTS = {
    "as given": lambda r: r,
    "down 2": lambda r: shift_rows(r, 2),
    "down 3": lambda r: shift_rows(r, 3),
    "up 2": lambda r: shift_rows(r, -2),
    "rotated 1 deg": lambda r: rotate(r, 1.0),
    "rotated 2 deg": lambda r: rotate(r, 2.0),
}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--root", default=os.path.join(_REPO, "..", "shared", "data", "real"))
    ap.add_argument("--out", default="benchmarks/results/rectification_offsets")
    ap.add_argument("--detector", choices=("sift", "orb"), default="sift",
                    help="sift: the check itself; orb: the same statistics from ORB matches")
    args = ap.parse_args(argv)
    measure = rectification.vertical_offset if args.detector == "sift" else orb_offset
    rows = {}
    for name in sorted(os.listdir(args.root)):
        d = os.path.join(args.root, name)
        if not os.path.isfile(os.path.join(d, "im0.png")):
            continue
        left, right = io.read_stereo_pair(os.path.join(d, "im0.png"), os.path.join(d, "im1.png"))
        row = {"size": [left.shape[1], left.shape[0]]}
        for variant, make in VARIANTS.items():
            t = time.perf_counter()
            r = measure(left, make(right))
            row[variant] = {"median_dy": round(r.median_dy, 3), "spread": round(r.spread, 3),
                            "matches": r.matches, "flagged": r.looks_unrectified,
                            "seconds": round(time.perf_counter() - t, 3)}
        rows[name] = row
        print(name, {k: (v["median_dy"], v["spread"], v["flagged"])
                     for k, v in row.items() if k != "size"}, flush=True)

    def col(variant, key):
        return np.array([row[variant][key] for row in rows.values()])

    summary = {
        "pairs": len(rows),
        "detector": args.detector,
        "tolerance_px": rectification.RECTIFIED_TOLERANCE_PX,
        "as_given_max_abs_median_dy": float(np.abs(col("as given", "median_dy")).max()),
        "as_given_max_spread": float(col("as given", "spread").max()),
        "as_given_flagged": int(col("as given", "flagged").sum()),
        "shifted_min_abs_median_dy": float(min(np.abs(col(v, "median_dy")).min()
                                               for v in ("down 2", "down 3", "up 2"))),
        "rotated_1deg_min_spread": float(col("rotated 1 deg", "spread").min()),
        "flagged_of_each_variant": {v: int(col(v, "flagged").sum()) for v in VARIANTS},
        "seconds_per_check_max": float(col("as given", "seconds").max()),
        "seconds_as_given_total": float(col("as given", "seconds").sum()),
    }
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out + ".json", "w") as f:
        json.dump({"summary": summary, "pairs": rows}, f, indent=1)
    lines = ["# The rectification check on the real pairs", "",
             f"`python benchmarks/rectification_offsets.py --detector {args.detector}` "
             f"({args.detector.upper()} matches, median and "
             "1.4826 x MAD of dy = y_right - y_left, px; flagged when either exceeds "
             f"{summary['tolerance_px']} px).", "",
             "| pair | size | matches | as given: median / spread | down 2 | down 3 | up 2 | "
             "rotated 1 deg | rotated 2 deg |",
             "|---|---|---|---|---|---|---|---|---|"]
    for name, row in rows.items():
        cells = [f"{row[v]['median_dy']:+.2f} / {row[v]['spread']:.2f}"
                 + (" *" if row[v]["flagged"] else "") for v in VARIANTS]
        lines.append(f"| {name} | {row['size'][0]} x {row['size'][1]} | "
                     f"{row['as given']['matches']} | " + " | ".join(cells) + " |")
    lines += ["", "`*` flagged. " + json.dumps(summary), ""]
    with open(args.out + ".md", "w") as f:
        f.write("\n".join(lines))
    print(json.dumps(summary, indent=1))


if __name__ == "__main__":
    main()
