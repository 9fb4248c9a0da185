"""Train/evaluation mismatches, measured on a trained checkpoint.

    python benchmarks/mismatch_checks.py --checkpoint runs/curve_demo \
        --out benchmarks/results/mismatch_demo

(a) the sampler's start at the largest index: pure noise (the paper) against norm(D_ini)
    noised in closed form ("dini", the signal fraction training saw there), and 1 vs 4 steps;
(b) padding to multiples of 64: mid-grey constant rows against reflected rows;
(e) held-out EPE against the render size of our generator (frames of 128 x 256 up to
    240 x 480) and on 128 x 256 crops of 192 x 320 renders, next to SGBM on the same pairs.
(c) and (d) are configuration changes (GroupNorm, the foreground disparity range); their
effect shows in the learning curves. Writes OUT.json and OUT.md.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

_REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if _REPO not in sys.path:
    sys.path.insert(0, _REPO)


class _Cropped:
    """Fixed crops (top-left) of another source's pairs."""

    def __init__(self, source, h, w):
        self.source, self.h, self.w = source, h, w

    def __len__(self):
        return len(self.source)

    def __getitem__(self, i):
        s = self.source[i]
        y0 = (s["left"].shape[0] - self.h) // 2
        x0 = s["left"].shape[1] - self.w  # the right part: the left border occlusion is away
        return {k: (v[y0:y0 + self.h, x0:x0 + self.w] if hasattr(v, "shape") and v.ndim >= 2
                    else v) for k, v in s.items()}


def _epe(variables, config, source, *, steps=None, with_sgbm=False, pad_fill=None):
    from stereodiff_jax.evaluation import scoring as evaluation

    rep = evaluation.evaluate_source(variables, config, source, name="synthetic",
                                     num_steps=steps, with_sgbm=with_sgbm, num_figures=0,
                                     pad_fill=pad_fill)
    return {m: v["epe"] for m, v in evaluation.headline(rep).items()}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--out", required=True, help="output path without extension")
    ap.add_argument("--pairs", type=int, default=6)
    args = ap.parse_args(argv)

    from absl import logging

    logging.set_verbosity(logging.WARNING)
    from stereodiff_jax.train.checkpoint import restore_variables
    from stereodiff_jax.data.synthetic import SyntheticStereo

    variables, config = restore_variables(args.checkpoint)
    D = float(config.model.max_disp)
    seed = int(config.data.synthetic_seed) + 1
    rng = tuple(config.data.get("synthetic_object_range", (0.45, 0.95)))

    def synth(h, w):
        return SyntheticStereo(size=args.pairs, height=h, width=w, max_disp=D, seed=seed,
                               object_range=rng)

    res = {"checkpoint": args.checkpoint, "pairs": args.pairs}
    base = synth(160, 320)
    starts = {}
    for start in ("noise", "dini"):
        c = config.copy_and_resolve_references()
        c.diffusion.start = start
        starts[start] = {str(k): _epe(variables, c, base, steps=k)["refined"] for k in (1, 4)}
    res["a_start"] = starts
    res["b_padding"] = {fill: _epe(variables, config, base, pad_fill=fill)
                        for fill in ("constant", "reflect")}
    sizes = {}
    for h, w in ((128, 256), (160, 320), (192, 320), (240, 480)):
        sizes[f"{h}x{w}"] = _epe(variables, config, synth(h, w), with_sgbm=True)
    sizes["128x256 crops of 192x320"] = _epe(variables, config, _Cropped(synth(192, 320), 128, 256),
                                             with_sgbm=True)
    res["e_render_size"] = sizes

    md = [f"# Train/evaluation mismatches: `{args.checkpoint}` ({args.pairs} held-out pairs each)",
          "", "(a) sampler start, refined EPE (px), 160 x 320 frames:", "",
          "| start | 1 step | 4 steps |", "|---|---|---|"]
    for s, v in starts.items():
        md.append(f"| {s} | {v['1']:.3f} | {v['4']:.3f} |")
    md += ["", "(b) padding to a multiple of 64 (160 -> 192 rows), EPE (px):", "",
           "| pad | initial | refined |", "|---|---|---|"]
    for s, v in res["b_padding"].items():
        md.append(f"| {s} | {v['initial']:.3f} | {v['refined']:.3f} |")
    md += ["", "(e) EPE (px) against the render size of the held-out frames:", "",
           "| frames | initial | refined | SGBM |", "|---|---|---|---|"]
    for s, v in sizes.items():
        md.append(f"| {s} | {v['initial']:.3f} | {v['refined']:.3f} | {v['sgbm']:.3f} |")
    text = "\n".join(md) + "\n"
    os.makedirs(os.path.dirname(os.path.abspath(args.out)) or ".", exist_ok=True)
    with open(args.out + ".json", "w") as f:
        json.dump(res, f, indent=1)
    with open(args.out + ".md", "w") as f:
        f.write(text)
    print(text)
    return res


if __name__ == "__main__":
    from stereodiff_jax.runtime import configure_cpu

    configure_cpu()  # the package's XLA:CPU and malloc settings, before JAX starts
    main()
