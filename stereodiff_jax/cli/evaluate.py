"""Evaluate a checkpoint, or predict the disparity of your own pair (`stereodiff-evaluate`,
or `python evaluate.py` in the repository; the examples use the latter).

Dataset mode (prints the paper's tables, writes report.json and figures to --out):
    python evaluate.py --checkpoint runs/small/checkpoints --dataset synthetic --out runs/eval
    python evaluate.py --checkpoint CKPT --dataset kitti2015 --root /data/kitti2015 --split val
    python evaluate.py --checkpoint CKPT --dataset sceneflow --root /data/sceneflow --steps 12
    python evaluate.py --checkpoint weights/small_synthetic --dataset real \
        --root ../shared/data/real --out runs/eval_real
The real set (a folder of pair folders, `datasets.RealPairs`) is scored with the rescaling
protocol: each pair downscaled by s = min(1, 0.94 D / max GT), the maps upsampled back and
divided by s; means over pairs per dataset, and the pairs each method beats SGBM on.

Refinement diagnostics (does the U-Net use y, j and C'? where does refinement help?):
    python evaluate.py --checkpoint CKPT --dataset synthetic --diagnose --out runs/diag

Own-pair mode (any image size):
    python evaluate.py --checkpoint CKPT --left L.png --right R.png --out DIR
writes DIR/disparity.pfm (refined), DIR/initial.pfm, DIR/disparity.png (16-bit KITTI
format) and DIR/disparity_color.png. Every own pair gets a rectification check (the vertical
offset between the views, from SIFT matches): a pair that looks unrectified is said so on
stderr. With a calibration it also writes DIR/depth.pfm (metres, inf = no depth) and
DIR/cloud.ply (binary PLY, x y z red green blue, the left camera's frame in metres):
    python evaluate.py --checkpoint CKPT --left L.png --right R.png --calib calib.txt --out DIR
    python evaluate.py ... --fx 1400 --baseline 0.12 --max_depth 20 --out DIR
--calib reads Middlebury / ETH3D calib.txt (baseline in mm), KITTI calib_cam_to_cam.txt or a
per-frame calib/*.txt (P2 / P3), or the numbers `fx fy cx cy baseline [doffs]` (baseline in
metres); --rectify rectifies an unrectified pair first from both cameras' calibration
(KITTI's K_xx, D_xx, R_xx, T_xx entries).

KITTI submission: --dataset kitti2015 --split test --kitti_submission DIR writes
DIR/disp_0/NNNNNN_10.png at the original image sizes.

Without --checkpoint the model is randomly initialised from --config (a smoke check only).
--config takes a file path or a packaged config's name (small, smoke, default, ...).
"""

from __future__ import annotations

import argparse
import json
import os
import sys


def _positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}")
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {v}")
    return v


# --uncertainty_map -> evaluation.uncertainty_maps' names
UNCERTAINTY_MAPS = {"spread": "seed spread", "confidence": "1 - confidence",
                    "refinement": "abs(refined - initial)"}


def _parse(argv):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", help="checkpoint folder (a run's checkpoints/ or workdir)")
    ap.add_argument("--config", help="config file; default: the config saved with the checkpoint")
    ap.add_argument("--dataset", default=None, choices=[
        "synthetic", "planes", "middlebury_bundled", "sceneflow", "kitti2015", "kitti2012",
        "middlebury", "eth3d", "real"])
    ap.add_argument("--root", default="", help="dataset root folder")
    ap.add_argument("--split", default=None, help="split (train/val/test/training...)")
    ap.add_argument("--steps", type=_positive_int, default=None,
                    help="reverse diffusion steps (default: the config's diffusion.num_steps)")
    ap.add_argument("--max_pairs", type=_positive_int, default=None)
    ap.add_argument("--num_figures", type=int, default=4)
    ap.add_argument("--runtime_steps", default="", help="e.g. 1,2,4,8,12: time predict per pair")
    ap.add_argument("--no_sgbm", action="store_true")
    ap.add_argument("--shape_buckets", action="store_true",
                    help="pad pairs of several sizes to a few shared sizes, so fewer programs "
                         "compile (the real set: 4 instead of 7; maps move a little)")
    ap.add_argument("--left")
    ap.add_argument("--right")
    ap.add_argument("--kitti_submission", default=None)
    ap.add_argument("--diagnose", action="store_true",
                    help="add the refinement diagnostics (trajectory, teacher-forced EPE per "
                         "index, sensitivity to y and to C', edge / non-edge gain) to the report")
    ap.add_argument("--uncertainty", type=_positive_int, default=None, metavar="K",
                    help="run K samplers per pair (one stereo pass): the refined map is their "
                         "mean; dataset mode adds AUSE / sparsification of the seed spread, "
                         "1 - confidence and abs(refined - initial); own-pair mode writes "
                         "uncertainty.pfm (--uncertainty_map) and uncertainty_color.png")
    ap.add_argument("--uncertainty_map", choices=sorted(UNCERTAINTY_MAPS), default="confidence",
                    help="what own-pair mode writes as uncertainty.pfm: 1 - confidence (the "
                         "default: it ranks the real set's errors best, AUSE EPE 0.51 px "
                         "against 0.99 for the seed spread, real weights of step 2630), the seed "
                         "spread (px, needs K >= 2) or abs(refined - initial) (px)")
    geo = ap.add_argument_group(
        "depth and point cloud (own pair)",
        "a calibration adds depth.pfm (metres) and cloud.ply: depth = fx * baseline / "
        "(disparity + doffs)")
    geo.add_argument("--calib", metavar="FILE",
                     help="calibration file: Middlebury / ETH3D calib.txt (baseline in mm), "
                          "KITTI calib_cam_to_cam.txt or per-frame calib/*.txt (P2 / P3), or "
                          "the numbers fx fy cx cy baseline [doffs] (baseline in metres)")
    geo.add_argument("--fx", type=float, help="focal length in px (with --baseline, instead "
                                              "of --calib; each of these overrides the file)")
    geo.add_argument("--fy", type=float, help="vertical focal length in px (default: fx)")
    geo.add_argument("--cx", type=float, help="principal point x in px (default: image centre)")
    geo.add_argument("--cy", type=float, help="principal point y in px (default: image centre)")
    geo.add_argument("--baseline", type=float, help="distance between the camera centres, in "
                                                    "METRES")
    geo.add_argument("--doffs", type=float, help="cx of the right camera minus cx of the left, "
                                                 "in px (default 0)")
    geo.add_argument("--rectify", action="store_true",
                     help="rectify the pair first from both cameras' calibration in --calib "
                          "(KITTI's K_, D_, R_, T_, S_ entries); writes left_rectified.png, "
                          "right_rectified.png, and the outputs are of the rectified pair")
    geo.add_argument("--min_depth", type=float, help="drop points nearer than this (metres)")
    geo.add_argument("--max_depth", type=float, help="drop points farther than this (metres)")
    geo.add_argument("--min_confidence", type=float,
                     help="drop points whose confidence (0-1, the finest scale's peak "
                          "probability) is below this")
    geo.add_argument("--max_uncertainty", type=float,
                     help="drop points whose uncertainty.pfm value is above this (needs "
                          "--uncertainty)")
    ap.add_argument("--out", default="runs/eval")
    return ap.parse_args(argv)


def load_model(args):
    import jax

    from stereodiff_jax import inference
    from stereodiff_jax.train.checkpoint import check_compatible, restore_variables
    from stereodiff_jax.config import load_config

    if args.checkpoint:
        variables, config = restore_variables(args.checkpoint)
        if args.config:
            explicit = load_config(args.config)
            check_compatible(config.to_dict(), explicit.to_dict(), args.checkpoint)
            config = explicit
        return variables, config
    if not args.config:
        raise SystemExit("give --checkpoint (or --config for a randomly initialised model)")
    print("warning: no --checkpoint, using a randomly initialised model", file=sys.stderr)
    config = load_config(args.config)
    return inference.init_variables(config, jax.random.PRNGKey(0)), config


def make_source(args, config):
    from stereodiff_jax.data import datasets
    from stereodiff_jax.data.synthetic import SyntheticStereo

    d = args.dataset
    if d == "synthetic":
        hw = tuple(config.data.synthetic_hw)
        return SyntheticStereo(size=args.max_pairs or 8, height=hw[0], width=hw[1],
                               max_disp=float(config.model.max_disp),
                               seed=int(config.data.synthetic_seed) + 1,
                               object_range=tuple(config.data.get("synthetic_object_range",
                                                                  (0.45, 0.95))))
    if d == "planes":  # the second generator, never trained on
        from stereodiff_jax.data.synthetic_planes import PlanesStereo

        return PlanesStereo(size=args.max_pairs or 4, max_disp=float(config.model.max_disp))
    if d == "middlebury_bundled":
        return datasets.BundledMiddlebury()
    if d == "sceneflow":
        return datasets.SceneFlow(args.root, args.split or "test")
    if d == "kitti2015":
        return datasets.Kitti2015(args.root, args.split or "val")
    if d == "kitti2012":
        return datasets.Kitti2012(args.root, args.split or "val")
    if d == "middlebury":
        return datasets.Middlebury(args.root, split=args.split or "training")
    if d == "eth3d":
        return datasets.ETH3D(args.root, args.split or "training")
    if d == "real":
        if not args.root:
            raise SystemExit("--dataset real needs --root, the folder of pair folders "
                             "(the project's real evaluation set: ../shared/data/real)")
        return datasets.RealPairs(args.root)
    raise SystemExit(f"unknown dataset {d}")


def own_pair(args, variables, config):
    import numpy as np

    from stereodiff_jax import depth, inference
    from stereodiff_jax.evaluation import viz
    from stereodiff_jax.data import io

    left, right = io.read_stereo_pair(args.left, args.right)
    calib = depth.calibration_from_options(
        args.calib, fx=args.fx, fy=args.fy, cx=args.cx, cy=args.cy, baseline=args.baseline,
        doffs=args.doffs, image_size=(left.shape[1], left.shape[0]))
    bounds = {k: getattr(args, k) for k in ("min_depth", "max_depth", "min_confidence",
                                            "max_uncertainty") if getattr(args, k) is not None}
    if calib is None and (bounds or args.rectify):
        given = ", ".join(f"--{k}" for k in list(bounds) + ["rectify"] * args.rectify)
        raise SystemExit(f"{given}: needs a calibration (--calib FILE, or --fx and --baseline)")
    numbers = [k for k in ("fx", "fy", "cx", "cy", "baseline", "doffs")
               if getattr(args, k) is not None]
    if args.rectify and numbers:
        raise SystemExit(f"--rectify computes the rectified pair's calibration from --calib's "
                         f"cameras; drop --{', --'.join(numbers)}")
    if args.max_uncertainty is not None and not args.uncertainty:
        raise SystemExit("--max_uncertainty needs --uncertainty K (it thresholds uncertainty.pfm)")
    os.makedirs(args.out, exist_ok=True)
    if args.rectify:
        left, right, calib = depth.rectify_pair(left, right, calib)
        io.write_image(os.path.join(args.out, "left_rectified.png"), left)
        io.write_image(os.path.join(args.out, "right_rectified.png"), right)
        print(f"rectified the pair: wrote {args.out}/left_rectified.png, right_rectified.png "
              f"(fx {calib.fx:.1f} px, baseline {calib.baseline_m:.4f} m)")
    elif calib is not None:
        calib, size_note = depth.match_image_size(calib, left.shape[1], left.shape[0])
        if size_note:
            print(size_note, file=sys.stderr)
    check = depth.vertical_offset(left, right)
    print(check.message(), file=sys.stderr if check.looks_unrectified or not check.decided
          else sys.stdout)
    pred = inference.predict(variables, left, right, config=config,
                             num_steps=args.steps or int(config.diffusion.num_steps),
                             num_samples=args.uncertainty or 1)
    sd = None
    if args.uncertainty:
        from stereodiff_jax.evaluation.scoring import uncertainty_maps

        name = UNCERTAINTY_MAPS[args.uncertainty_map]
        if name == "seed spread" and args.uncertainty < 2:
            raise SystemExit("--uncertainty_map spread needs --uncertainty K with K >= 2 "
                             "(the spread of one sample is zero)")
        sd = uncertainty_maps(pred)[name]
        io.write_pfm(os.path.join(args.out, "uncertainty.pfm"), sd)
        top = float(np.percentile(sd, 99)) if sd.size else 1.0
        io.write_image(os.path.join(args.out, "uncertainty_color.png"),
                       viz.disparity_to_color(sd, max(top, 1e-3)))
        print(f"wrote {args.out}/uncertainty.pfm, uncertainty_color.png ({name} over "
              f"{args.uncertainty} sample(s): median {np.median(sd):.3f}, 99th percentile "
              f"{top:.3f})")
    io.write_pfm(os.path.join(args.out, "disparity.pfm"), pred.refined)
    io.write_pfm(os.path.join(args.out, "initial.pfm"), pred.initial)
    io.write_kitti_disparity(os.path.join(args.out, "disparity.png"),
                             np.maximum(pred.refined, 1 / 256))
    io.write_image(os.path.join(args.out, "disparity_color.png"),
                   viz.disparity_to_color(pred.refined, float(config.model.max_disp)))
    print(f"wrote {args.out}/disparity.pfm, initial.pfm, disparity.png, disparity_color.png "
          f"({left.shape[1]} x {left.shape[0]})")
    if calib is not None:
        got = depth.write_depth_outputs(args.out, pred.refined, calib, left,
                                        confidence=pred.confidence, uncertainty=sd, **bounds)
        print(f"wrote {args.out}/depth.pfm (metres; {got['finite_depth']} of {got['pixels']} "
              f"pixels with a depth, median {got['depth_median_m']:.2f} m), cloud.ply "
              f"({got['points']} points) from fx {calib.fx:.2f} px, baseline "
              f"{calib.baseline_m:.4f} m, doffs {calib.doffs:.2f} px ({calib.source})")


def kitti_submission(args, variables, config, source):
    import numpy as np

    from stereodiff_jax import inference
    from stereodiff_jax.data import io

    out = os.path.join(args.kitti_submission, "disp_0")
    os.makedirs(out, exist_ok=True)
    for i in range(len(source)):
        s = source[i]
        pred = inference.predict(variables, s["left"], s["right"], config=config,
                                 num_steps=args.steps or int(config.diffusion.num_steps))
        # dense prediction: never write 0 (the server would treat it as a hole)
        io.write_kitti_disparity(os.path.join(out, f"{s['id']}_10.png"),
                                 np.maximum(pred.refined, 1 / 256))
    print(f"wrote {len(source)} files to {out}")


def main(argv=None):
    args = _parse(argv)
    variables, config = load_model(args)
    if args.left or args.right:
        if not (args.left and args.right):
            raise SystemExit("own-pair mode needs both --left and --right")
        return own_pair(args, variables, config)
    if not args.dataset:
        raise SystemExit("give --dataset, or --left and --right")
    from stereodiff_jax.evaluation import scoring as evaluation

    source = make_source(args, config)
    if args.kitti_submission:
        return kitti_submission(args, variables, config, source)
    rt = [int(s) for s in args.runtime_steps.split(",") if s]
    report = evaluation.evaluate_source(
        variables, config, source, name=args.dataset, num_steps=args.steps,
        max_pairs=args.max_pairs, out_dir=args.out, num_figures=args.num_figures,
        with_sgbm=not args.no_sgbm, runtime_steps=rt, progress=True,
        uncertainty_samples=args.uncertainty or 0, rescale=args.dataset == "real",
        shape_buckets=args.shape_buckets)
    os.makedirs(args.out, exist_ok=True)
    full = {args.dataset: dict(evaluation.headline(report), details=report)}
    if args.dataset == "real":
        full[args.dataset]["means_over_pairs"] = evaluation.real_summary(report)
        text = evaluation.format_real(args.dataset, report)
    else:
        text = evaluation.format_tables(args.dataset, report)
    if "uncertainty" in report:
        from stereodiff_jax.evaluation import uncertainty

        text += "\n" + uncertainty.format_table(args.dataset, report["uncertainty"],
                                                report["uncertainty_samples"])
        uncertainty.plot_curves(report["uncertainty"],
                                os.path.join(args.out, f"uncertainty_{args.dataset}.png"),
                                f"{args.dataset}: sparsification, {args.uncertainty} samples")
        full[args.dataset]["uncertainty"] = report["uncertainty"]
    if args.diagnose:
        from stereodiff_jax.evaluation import diagnostics

        diag = diagnostics.diagnose(variables, config, source, max_pairs=args.max_pairs,
                                    num_steps=args.steps)
        full[args.dataset]["diagnostics"] = diag
        text += "\n" + diagnostics.format_diagnostics(args.dataset, diag)
    with open(os.path.join(args.out, "report.json"), "w") as f:
        json.dump(full, f, indent=2)
    with open(os.path.join(args.out, "report.md"), "w") as f:
        f.write(text)
    print(text)
    print(f"report: {os.path.abspath(os.path.join(args.out, 'report.json'))}")
    return full


def run():
    """Console entry point (the report stays in the files and on stdout)."""
    from stereodiff_jax.runtime import configure_cpu

    configure_cpu()  # the package's XLA:CPU and malloc settings, before JAX starts
    main()


if __name__ == "__main__":
    run()
