"""Renders a cloud.ply of own-pair mode as a picture (matplotlib, a 3-D scatter).

    python evaluate.py --checkpoint weights/small_outdoor \
        --left ../shared/data/real/kitti2015_000000/im0.png \
        --right ../shared/data/real/kitti2015_000000/im1.png \
        --calib docs/calib/kitti2015_000000.txt --out runs/cloud_k15
    python benchmarks/render_cloud.py runs/cloud_k15/cloud.ply --out docs/images/cloud_kitti2015.jpg

The view is from above and behind the camera (which sits at the origin, drawn as a small
pyramid), looking forward. Points beyond --max_depth are left out and the rest subsampled
to --points at random (fixed seed); axes in metres, up = -y of the camera's frame.
"""

from __future__ import annotations

import argparse

import numpy as np


def read_ply(path: str) -> np.ndarray:
    """The vertices of a binary little-endian PLY with float / uchar properties."""
    data = open(path, "rb").read()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    count, props = 0, []
    for line in data[:end].decode("ascii").splitlines():
        words = line.split()
        if words[:2] == ["format", "binary_little_endian"] or words[0] in ("ply", "comment",
                                                                            "end_header"):
            continue
        if words[0] == "element" and words[1] == "vertex":
            count = int(words[2])
        elif words[0] == "property":
            props.append((words[2], {"float": "<f4", "uchar": "u1"}[words[1]]))
        else:
            raise ValueError(f"{path}: unexpected header line {line!r}")
    return np.frombuffer(data, np.dtype(props), count, offset=end)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("ply")
    ap.add_argument("--out", default="cloud.jpg")
    ap.add_argument("--max_depth", type=float, default=30.0, help="metres")
    ap.add_argument("--half_width", type=float, default=10.0,
                    help="metres: points with |x| beyond are left out")
    ap.add_argument("--points", type=int, default=120000)
    ap.add_argument("--size", type=float, default=1.2, help="marker size (points^2)")
    ap.add_argument("--elevation", type=float, default=18.0, help="degrees above the horizon")
    ap.add_argument("--azimuth", type=float, default=-80.0,
                    help="degrees; -90 looks straight along the camera's axis")
    ap.add_argument("--title", default="")
    args = ap.parse_args(argv)

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    v = read_ply(args.ply)
    keep = np.flatnonzero(np.isfinite(v["z"]) & (v["z"] > 0) & (v["z"] <= args.max_depth)
                          & (np.abs(v["x"]) <= args.half_width))
    rng = np.random.default_rng(0)
    if keep.size > args.points:
        keep = np.sort(rng.choice(keep, args.points, replace=False))
    p = v[keep]
    x, y, z = p["x"], p["y"], p["z"]
    rgb = np.stack([p["red"], p["green"], p["blue"]], 1) / 255.0

    # a dark background: sunlit road and walls are near white
    plt.style.use("dark_background")
    fig = plt.figure(figsize=(9.0, 5.0), dpi=100)
    ax = fig.add_subplot(projection="3d")
    for axis in (ax.xaxis, ax.yaxis, ax.zaxis):
        axis.set_pane_color((0.08, 0.08, 0.08, 1.0))
        axis._axinfo["grid"].update(color=(0.3, 0.3, 0.3, 1.0), linewidth=0.5)
    # matplotlib's vertical axis is its z: plot (x, depth, -y) so the scene stands upright
    # far points first, so the near ones are drawn over them
    order = np.argsort(-z)
    ax.scatter(x[order], z[order], -y[order], c=rgb[order], s=args.size, marker="s",
               linewidths=0, depthshade=False)
    s = 1.0  # the camera: a small pyramid at the origin, opening forward
    corners = np.array([[-s, 1.5 * s, -0.6 * s], [s, 1.5 * s, -0.6 * s],
                        [s, 1.5 * s, 0.6 * s], [-s, 1.5 * s, 0.6 * s]])
    for a, b in zip(corners, np.roll(corners, 1, axis=0)):
        ax.plot(*zip(a, b), color="red", lw=1.2)
    for c in corners:
        ax.plot(*zip((0, 0, 0), c), color="red", lw=1.2)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("depth z (m)")
    ax.set_zlabel("up (m)")
    span_x = args.half_width
    ax.set_xlim(-span_x, span_x)
    ax.set_ylim(0, args.max_depth)
    lo, hi = float(np.percentile(-y, 1)), float(np.percentile(-y, 99.5))
    ax.set_zlim(lo, hi)
    ax.set_box_aspect((2 * span_x, args.max_depth, hi - lo), zoom=1.4)
    ax.view_init(elev=args.elevation, azim=args.azimuth)
    if args.title:
        ax.set_title(args.title, fontsize=10)
    fig.subplots_adjust(left=0, right=1, bottom=0, top=0.95 if args.title else 1)
    fig.savefig(args.out, pil_kwargs={"quality": 80, "optimize": True})
    print(f"wrote {args.out}: {keep.size} of {v.size} points (depth <= {args.max_depth} m)")


if __name__ == "__main__":
    main()
