"""Two or more weights side by side on held-out data, pair by pair, with SGBM beside.

    python benchmarks/heldout_compare.py --weights weights/small_real,runs/outdoor_weights \
        --datasets outdoor --pairs 24 --out benchmarks/results/outdoor_heldout

Every held-out set of `stereodiff_jax.evaluation.heldout` can be named (`outdoor`: driving-
like scenes of a seed no config trains on, the check beside the two real KITTI pairs;
`real`: the shared real set under its rescaling protocol; `synthetic`, `planes`,
`motorcycle`). The held-out sets are built from the first weights' config, so every model
sees the same pairs. Per set: means over pairs of EPE, bad-3 and D1 (> 3 px and > 5 %) of the
initial and refined maps of every model and of OpenCV SGBM, and, for every later model, on
how many pairs its refined EPE is below the first model's and below SGBM's.

Writes OUT.json (the per-pair records) and OUT.md.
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

METRICS = (("epe", "EPE (px)", 1.0), ("bad_3px", "bad-3 (%)", 100.0), ("d1", "D1 (%)", 100.0))


def pair_table(records: dict, models: list) -> dict:
    """{dataset: per-pair arrays}: records[model] is a list of `_pair_record`s (same pairs,
    same order); returns {"ids", model: {method: {metric: array}}, "sgbm": {metric: array}}."""
    first = records[models[0]]
    out = {"ids": [r["id"] for r in first]}
    for m in models:
        if [r["id"] for r in records[m]] != out["ids"]:
            raise ValueError(f"{m}: scored other pairs than {models[0]}")
        out[m] = {meth: {k: np.array([r[meth]["all"][k] for r in records[m]])
                         for k, _, _ in METRICS} for meth in ("initial", "refined")}
    out["sgbm"] = {k: np.array([r["sgbm"]["all"][k] for r in first]) for k, _, _ in METRICS}
    return out


def format_md(tables: dict, models: list, args, seconds: float) -> str:
    lines = ["# Held-out comparison", "",
             f"`python benchmarks/heldout_compare.py --weights {args.weights} --datasets "
             f"{args.datasets} --pairs {args.pairs} --steps {args.steps}` ({seconds:.0f} s). "
             "Means over pairs, all pixels with ground truth.", ""]
    for name, t in tables.items():
        n = len(t["ids"])
        lines += [f"## {name} ({n} pairs)", "",
                  "| model | map | " + " | ".join(h for _, h, _ in METRICS) + " |",
                  "|---|---|" + "---|" * len(METRICS)]
        lines.append("| OpenCV SGBM | | " + " | ".join(
            f"{t['sgbm'][k].mean() * f:.3f}" for k, _, f in METRICS) + " |")
        for m in models:
            for meth in ("initial", "refined"):
                lines.append(f"| `{m}` | {meth} | " + " | ".join(
                    f"{t[m][meth][k].mean() * f:.3f}" for k, _, f in METRICS) + " |")
        lines.append("")
        base = t[models[0]]["refined"]["epe"]
        for m in models:
            ref = t[m]["refined"]["epe"]
            won = f"refined EPE below SGBM's on {int((ref < t['sgbm']['epe']).sum())} of {n}"
            better = (f"; below `{models[0]}`'s on {int((ref < base).sum())} of {n}"
                      if m != models[0] else "")
            helps = int((ref < t[m]["initial"]["epe"]).sum())
            lines.append(f"- `{m}`: {won}{better}; refinement better than its initial map "
                         f"on {helps} of {n}")
        lines.append("")
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--weights", required=True,
                    help="comma-separated weights folders (stereodiff_jax.cli.weights output)")
    ap.add_argument("--datasets", default="outdoor")
    ap.add_argument("--pairs", type=int, default=24, help="pairs of each generated set")
    ap.add_argument("--steps", type=int, default=4)
    ap.add_argument("--out", required=True, help="output path without extension")
    args = ap.parse_args(argv)

    from stereodiff_jax.evaluation import scoring
    from stereodiff_jax.evaluation.heldout import RESCALED, held_out_sources
    from stereodiff_jax.train.weights import load_weights

    t0 = time.perf_counter()
    models = [w for w in args.weights.split(",") if w]
    wanted = [d for d in args.datasets.split(",") if d]
    loaded = {m: load_weights(m) for m in models}
    base_config = loaded[models[0]][1]
    for m in models[1:]:
        if float(loaded[m][1].model.max_disp) != float(base_config.model.max_disp):
            raise SystemExit(f"--weights: {m} has D = {loaded[m][1].model.max_disp}, "
                             f"{models[0]} D = {base_config.model.max_disp}: held-out sets "
                             "are built for one range")
    sources = held_out_sources(base_config, args.pairs, with_real=True,
                               with_outdoor=any(d.startswith("outdoor") for d in wanted))
    unknown = set(wanted) - set(sources)
    if unknown:
        raise SystemExit(f"--datasets: unknown {sorted(unknown)}; choose from {sorted(sources)}")
    tables, raw = {}, {}
    for name in wanted:
        records = {}
        for j, m in enumerate(models):
            variables, config = loaded[m]
            rep = scoring.evaluate_source(variables, config, sources[name], name=name,
                                          num_steps=args.steps, num_figures=0,
                                          with_sgbm=j == 0, rescale=name in RESCALED)
            records[m] = rep["per_pair"]
            if j:  # SGBM ran with the first model on the same pairs
                for r, r0 in zip(records[m], records[models[0]]):
                    r["sgbm"] = r0["sgbm"]
            print(f"{name}: {m} scored ({time.perf_counter() - t0:.0f} s)", flush=True)
        raw[name] = records
        tables[name] = pair_table(records, models)
    seconds = time.perf_counter() - t0
    md = format_md(tables, models, args, seconds)
    from _common import write_outputs

    write_outputs(args.out, {"weights": models, "steps": args.steps, "pairs": args.pairs,
                             "seconds": seconds, "records": raw}, md)
    print(md)


if __name__ == "__main__":
    from stereodiff_jax.runtime import configure_cpu

    configure_cpu()
    main()
