"""The main job on the embedded default (`make demo`): train, evaluate, report.

1. Trains `configs/small_natural.py` (configs/small.py's model with a fourth U-Net level, and
   its budget, on photo-textured scenes, stereodiff_jax.data.natural) for the config's step
   budget (600 steps), checkpointing to runs/demo/checkpoints.
   Running the demo again resumes (or, when finished, skips) the training.
2. Evaluates the final model on held-out synthetic and tilted-plane pairs (another seed; at
   the same size, so they share one compiled program), on the bundled
   real Middlebury 2014 Motorcycle pair and, when ../shared/data/real exists, on the real
   evaluation set (rescaling protocol, means over pairs; its pairs padded to 4 shared sizes,
   `inference.shape_buckets`, so 4 programs compile instead of 7, and Motorcycle padded to
   one of them, 512 x 960), next to OpenCV SGBM.
3. Writes runs/demo/report.md, runs/demo/report.json (dataset -> initial / refined / sgbm /
   guided, the refinement's guided-upsampling cue alone with model.cond_dini_guided ->
   metric names of `metrics.disparity_errors`, pooled over all valid pixels; the
   per-region, pooled and per-image details under "details") and figure PNGs.
"""

from __future__ import annotations

import argparse
import json
import os
import time

_REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
# reverse steps of the runtime table: the step count is data to `predict`, so these run the
# program the held-out pairs compiled
RUNTIME_STEPS = (1, 4, 12)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--out", default="runs/demo", help="run and report folder")
    # the demo recipe on natural-statistics scenes; configs/small.py is the same recipe on
    # the procedural noise-textured scenes
    ap.add_argument("--config", default=os.path.join(_REPO, "configs", "small_natural.py"))
    ap.add_argument("--train_steps", type=int, default=None, help="override the step budget")
    ap.add_argument("--eval_pairs", type=int, default=8, help="held-out synthetic pairs")
    ap.add_argument("--steps", type=int, default=None, help="reverse diffusion steps")
    ap.add_argument("--no_real", action="store_true",
                    help="skip the real evaluation set (../shared/data/real) even if present")
    args = ap.parse_args(argv)

    import jax
    from absl import logging

    logging.set_verbosity(logging.WARNING)  # orbax logs every save at INFO

    from stereodiff_jax.evaluation import diagnostics, scoring as evaluation
    from stereodiff_jax.config import load_config
    from stereodiff_jax.data.datasets import BundledMiddlebury
    from stereodiff_jax.data.synthetic import SyntheticStereo
    from stereodiff_jax.data.synthetic_planes import PlanesStereo
    from stereodiff_jax.train.loop import train
    from stereodiff_jax.runtime import host

    config = load_config(args.config)
    if args.train_steps is not None:
        config.train.num_steps = args.train_steps
    os.makedirs(args.out, exist_ok=True)
    t0 = time.perf_counter()
    result = train(config, args.out)
    train_s = time.perf_counter() - t0
    from stereodiff_jax.train.step import inference_variables

    variables = inference_variables(result.state)

    hw = tuple(config.data.synthetic_hw)
    held_out = SyntheticStereo(size=args.eval_pairs, height=hw[0], width=hw[1],
                               max_disp=float(config.model.max_disp),
                               seed=int(config.data.synthetic_seed) + 1,
                               object_range=tuple(config.data.synthetic_object_range))
    figs = os.path.join(args.out, "figures")
    t1 = time.perf_counter()
    section_s = {}  # evaluation seconds by report section (compiles included)

    def timed(name, fn):
        t = time.perf_counter()
        out = fn()
        section_s[name] = time.perf_counter() - t
        return out

    from stereodiff_jax.evaluation.heldout import REAL_ROOT

    real = None
    shared = []  # the real set's padded sizes, which Motorcycle may share
    if os.path.isdir(REAL_ROOT) and not args.no_real:  # the real evaluation set, when present
        from stereodiff_jax.data.datasets import RealPairs

        real = RealPairs(REAL_ROOT)
        shared = evaluation.bucket_sizes(real, True, float(config.model.max_disp))
    reports = {
        "synthetic_heldout": timed("synthetic_heldout", lambda: evaluation.evaluate_source(
            variables, config, held_out, name="synthetic", num_steps=args.steps, out_dir=figs,
            num_figures=2, runtime_steps=RUNTIME_STEPS)),
        # at the held-out pairs' size, so it runs the program they compiled
        "planes_heldout": timed("planes_heldout", lambda: evaluation.evaluate_source(
            variables, config, PlanesStereo(size=4, height=hw[0], width=hw[1],
                                            max_disp=float(config.model.max_disp)),
            name="planes", num_steps=args.steps, out_dir=figs, num_figures=1)),
        # padded up to one of the real set's sizes when one holds it (512 x 960): one
        # program fewer to compile
        "middlebury_motorcycle": timed("middlebury_motorcycle", lambda: evaluation.evaluate_source(
            variables, config, BundledMiddlebury(), name="middlebury_motorcycle",
            num_steps=args.steps, out_dir=figs, num_figures=1, shape_buckets=bool(shared),
            shared_sizes=shared)),
    }
    if real is not None:
        reports["real"] = timed("real", lambda: evaluation.evaluate_source(
            variables, config, real, name="real", num_steps=args.steps,
            out_dir=figs, num_figures=2, rescale=True, shape_buckets=True))
    steps_cmp = {}  # the sampler matters: 1 vs 4 reverse steps on the same pairs
    t = time.perf_counter()
    for k in (1, 4):
        if k == int(args.steps or config.diffusion.num_steps):  # scored above, same noise
            r = reports["synthetic_heldout"]
        else:
            r = evaluation.evaluate_source(variables, config, held_out, name="synthetic",
                                           num_steps=k, with_sgbm=False, num_figures=0)
        steps_cmp[str(k)] = evaluation.headline(r)["refined"]["epe"]
    section_s["steps_1_vs_4"] = time.perf_counter() - t
    diag = timed("diagnostics", lambda: diagnostics.diagnose(
        variables, config, held_out, max_pairs=4, num_steps=args.steps))
    eval_s = time.perf_counter() - t1
    full = {name: dict(evaluation.headline(r), details=r) for name, r in reports.items()}
    if "real" in full:
        full["real"]["means_over_pairs"] = evaluation.real_summary(reports["real"])
    full["synthetic_heldout"]["refined_epe_by_steps"] = steps_cmp
    full["synthetic_heldout"]["diagnostics"] = diag
    steps_text = f"{result.step} training steps"
    data_text = {"natural": "natural-statistics (photo-textured)"}.get(str(config.data.train),
                                                                         "procedural synthetic")
    full["run"] = {"config": os.path.relpath(args.config, _REPO), "train_steps": result.step,
                   "train_seconds_this_call": train_s, "eval_seconds": eval_s,
                   "eval_seconds_by_section": section_s,
                   "device": str(jax.devices()[0].device_kind), "host": host.describe(),
                   "checkpoints": os.path.join(args.out, "checkpoints")}
    with open(os.path.join(args.out, "report.json"), "w") as f:
        json.dump(full, f, indent=2)

    md = ["# stereodiff-jax demo report", "",
          f"Config `{full['run']['config']}`, {steps_text} on {data_text} "
          f"pairs ({config.train.batch_size} x {config.train.crop_size[0]} x "
          f"{config.train.crop_size[1]} crops), {config.diffusion.num_steps} reverse steps. "
          f"Training took {train_s:.0f} s in this call, evaluation {eval_s:.0f} s "
          f"({full['run']['device']}, {full['run']['host']}; by section: "
          + ", ".join(f"{k} {v:.0f} s" for k, v in section_s.items()) + ").", ""]
    for name, r in reports.items():
        md.append(evaluation.format_real(name, r) if name == "real"
                  else evaluation.format_tables(name, r))
    md += ["Refined EPE on the held-out synthetic pairs by reverse steps: "
           + ", ".join(f"{k} step(s) {v:.3f} px" for k, v in steps_cmp.items()), "",
           diagnostics.format_diagnostics("synthetic held-out", diag)]
    md += ["Figures (input, initial, refined, ground truth, errors, SGBM): `figures/`.", ""]
    with open(os.path.join(args.out, "report.md"), "w") as f:
        f.write("\n".join(md))
    print("\n".join(md))
    print(f"report written to {os.path.abspath(os.path.join(args.out, 'report.md'))}")
    return full


if __name__ == "__main__":
    from stereodiff_jax.runtime import configure_cpu

    configure_cpu()  # the package's XLA:CPU and malloc settings, before JAX starts
    main()
