"""The main job on the embedded default (`make demo`).

Runs what needs nothing downloaded: the OpenCV SGBM baseline on the bundled Middlebury 2014
pair (skimage.data.stereo_motorcycle), scored with the project's metrics, and the sparse
reverse sampler on a closed-form denoiser. Writes runs/demo/report.{md,json} and a figure.
"""

from __future__ import annotations

import argparse
import json
import os

import numpy as np


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--out", default="runs/demo", help="output folder")
    args = parser.parse_args(argv)

    import jax
    import jax.numpy as jnp
    import skimage.data

    from stereodiff_jax import baselines, metrics, schedule, viz
    from stereodiff_jax.sampler import reverse_sample

    os.makedirs(args.out, exist_ok=True)
    left, right, gt = skimage.data.stereo_motorcycle()
    max_disp = 64
    valid = metrics.finite_mask(gt, max_disp=max_disp)
    gt0 = np.where(valid, gt, 0.0)
    sgbm = baselines.sgbm(left, right, max_disp=max_disp)
    edge, non_edge = metrics.edge_region_masks(gt0, max_disp=max_disp)
    report = {"middlebury_motorcycle": {"sgbm": {
        region: metrics.disparity_errors(sgbm, gt0, m)
        for region, m in (("all", valid), ("edge", edge), ("non_edge", non_edge))}}}
    viz.write_side_by_side(os.path.join(args.out, "middlebury_sgbm.png"), left, sgbm, gt0, valid,
                           max_disp=max_disp, title="SGBM")

    sched = schedule.cosine_schedule()
    y0 = jnp.asarray(gt0 / max_disp * 2 - 1, jnp.float32)[None]
    noise = jax.random.normal(jax.random.PRNGKey(0), y0.shape)
    sampler = {}
    for n in (1, 2, 4, 8, 12):
        idx = schedule.sampling_indices(n)
        y_init = schedule.q_sample(sched, y0, jnp.full((1,), max(idx), jnp.int32), noise)
        out = reverse_sample(lambda y, j, c: schedule.y0_from_noise(sched, y, j, c), sched, idx,
                             y_init, noise)
        sampler[str(n)] = {"indices": list(idx),
                           "max_abs_error_vs_y0": float(jnp.max(jnp.abs(out - y0)))}
    report["sampler_noise_oracle"] = sampler

    with open(os.path.join(args.out, "report.json"), "w") as f:
        json.dump(report, f, indent=2)
    r = report["middlebury_motorcycle"]["sgbm"]
    lines = ["# stereodiff-jax demo report", "",
             "Middlebury 2014 Motorcycle (bundled, 741 x 500), OpenCV SGBM, max disparity 64:", "",
             "| region | EPE (px) | bad-1 (%) | bad-3 (%) | D1 (%) |", "|---|---|---|---|---|"]
    for region, v in r.items():
        lines.append(f"| {region} | {v['epe']:.3f} | {100 * v['bad_1px']:.2f} | "
                     f"{100 * v['bad_3px']:.2f} | {100 * v['d1']:.2f} |")
    lines += ["", "Sparse sampler with a noise-oracle denoiser (must recover y0 exactly):", ""]
    for n, v in sampler.items():
        lines.append(f"- {n} steps {v['indices']}: max |y0_hat - y0| = {v['max_abs_error_vs_y0']:.2e}")
    with open(os.path.join(args.out, "report.md"), "w") as f:
        f.write("\n".join(lines) + "\n")
    print("\n".join(lines))
    print(f"\nreport written to {os.path.abspath(os.path.join(args.out, 'report.md'))}")
    return report


if __name__ == "__main__":
    main()
