"""Learning curves: train a config and score it on held-out data at intervals of training time.

    python benchmarks/learning_curve.py --config configs/small.py --minutes 20 \
        --workdir runs/curve_small --out benchmarks/results/learning_curve_small

Every `--eval_every_minutes` of training (evaluation time is not counted) the current
weights (the EMA weights when the config keeps them) predict every held-out pair, and the
initial and refined maps (and, with model.cond_dini_guided, the initial map through guided
upsampling, the refinement's non-learned cue) are scored: EPE, bad-3 and the paper's edge / non-edge EPE, pooled.
Held-out data that no config trains on:
  - `synthetic`: our generator with another seed (synthetic_seed + 1), 160 x 320 frames;
  - `planes`: the second generator (`stereodiff_jax.data.synthetic_planes`), 240 x 480;
  - `motorcycle`: the real Middlebury 2014 pair that scikit-image ships (741 x 500);
  - `real`: the 20 real pairs of ../shared/data/real (when that folder exists), with the
    rescaling protocol, as means over pairs (`heldout.RESCALED`).
OpenCV SGBM is scored once on the same pairs and drawn as a line.

Writes OUT.json ({"config", "records": [{step, train_minutes, <dataset>: {method: metrics}}],
"sgbm": {...}}) and OUT.png (EPE and edge EPE against training minutes, one panel per dataset).
Resumable: the training resumes from the workdir's checkpoint and the curve from OUT.json;
training minutes continue from the checkpointed step's clock.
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

from stereodiff_jax.evaluation.heldout import held_out_sources, score, summarise  # noqa: E402


def plot(curve: dict, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    recs = curve["records"]
    names = [n for n in curve["sgbm"]]
    fig, axes = plt.subplots(1, len(names), figsize=(5 * len(names), 3.8), squeeze=False)
    for ax, name in zip(axes[0], names):
        x = [r["train_minutes"] for r in recs]
        for method, colour in (("initial", "tab:blue"), ("refined", "tab:red"),
                               ("guided", "tab:green")):
            if method not in recs[0][name]:
                continue  # "guided": only with model.cond_dini_guided
            ax.plot(x, [r[name][method]["all_epe"] for r in recs], "-o", color=colour, ms=3,
                    label=f"{method} EPE")
            ax.plot(x, [r[name][method]["edge_epe"] for r in recs], "--", color=colour,
                    label=f"{method} edge EPE")
        sg = curve["sgbm"][name]
        ax.axhline(sg["all_epe"], color="k", lw=1, label="SGBM EPE")
        ax.axhline(sg["edge_epe"], color="k", lw=1, ls="--", label="SGBM edge EPE")
        ax.set_title(name)
        ax.set_xlabel("training minutes (2 CPU cores)")
        ax.set_ylabel("px")
        ax.set_yscale("log")
        ax.grid(True, which="both", alpha=0.3)
    axes[0][0].legend(fontsize=7)
    fig.suptitle(f"{curve['config']}: held-out EPE against training time")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", required=True)
    ap.add_argument("--minutes", type=float, required=True,
                    help="the run's training time in minutes, counted over all its pieces (a "
                         "resumed run continues its clock: raise --minutes to train on)")
    ap.add_argument("--workdir", required=True, help="the run's folder (checkpoints, logs)")
    ap.add_argument("--out", required=True, help="output path without extension (.json, .png)")
    ap.add_argument("--eval_every_minutes", type=float, default=3.0)
    ap.add_argument("--eval_pairs", type=int, default=8, help="held-out synthetic pairs")
    ap.add_argument("--datasets", default=None,
                    help="comma-separated held-out sets to score (default: synthetic, planes, "
                         "motorcycle, and real when its folder exists; outdoor when named)")
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                    help="config override, e.g. --set train.num_steps=2000 (Python literal)")
    args = ap.parse_args(argv)

    import jax
    from absl import logging

    logging.set_verbosity(logging.WARNING)
    from stereodiff_jax.config import apply_overrides, load_config, parse_overrides
    from stereodiff_jax.train.step import inference_variables
    from stereodiff_jax.train.loop import train

    config = load_config(args.config)
    apply_overrides(config, parse_overrides(args.set))
    os.makedirs(os.path.dirname(os.path.abspath(args.out)) or ".", exist_ok=True)
    json_path = args.out + ".json"
    asked = [n for n in args.datasets.split(",") if n] if args.datasets is not None else None
    sources = held_out_sources(config, args.eval_pairs, with_real=True,
                               with_outdoor=asked is not None and "outdoor" in asked)
    wanted = asked if asked is not None else list(sources)
    unknown = set(wanted) - set(sources)
    if unknown:
        raise SystemExit(f"--datasets: unknown {sorted(unknown)}; choose from {sorted(sources)}")
    sources = {n: sources[n] for n in wanted}
    curve = {"config": os.path.relpath(os.path.abspath(args.config), _REPO),
             "overrides": args.set, "records": [], "clock": {}, "sgbm": None,
             "device": str(jax.devices()[0].device_kind)}
    if os.path.exists(json_path):
        with open(json_path) as f:
            curve = json.load(f)
    if curve["sgbm"] is None:
        from stereodiff_jax.evaluation import scoring as evaluation

        curve["sgbm"] = {}
        from stereodiff_jax.evaluation.heldout import RESCALED

        for name, src in sources.items():
            rep = evaluation.evaluate_source(None, config, src, name=name, num_figures=0,
                                             rescale=name in RESCALED)
            curve["sgbm"][name] = summarise(
                rep, "image_mean" if name in RESCALED else "pooled")["sgbm"]

    def save():
        tmp = json_path + ".tmp"
        with open(tmp, "w") as f:
            json.dump(curve, f, indent=1)
        os.replace(tmp, json_path)

    ckpt_dir = os.path.join(args.workdir, "checkpoints")
    from stereodiff_jax.train.checkpoint import Checkpointer

    ck = Checkpointer(ckpt_dir, async_save=False) if os.path.isdir(ckpt_dir) else None
    start = ck.latest_step() if ck is not None else None
    if ck is not None:
        ck.close()
    clock = {"train_s": curve["clock"].get(str(start), 0.0) if start else 0.0,
             "last_eval_s": curve["records"][-1]["train_minutes"] * 60 if curve["records"] else -1e9,
             "t": None}
    budget_s = args.minutes * 60.0
    if start and clock["train_s"] >= budget_s:
        raise SystemExit(f"{args.workdir} has trained {clock['train_s'] / 60:.1f} minutes "
                         f"(step {start}), not less than --minutes {args.minutes:g}: raise "
                         f"--minutes to train on")
    every_s = args.eval_every_minutes * 60.0
    ckpt_every = int(config.train.checkpoint_every_steps)

    def evaluate_now(step, state):
        jax.block_until_ready(state.params)
        t0 = time.perf_counter()
        rec = {"step": int(step), "train_minutes": clock["train_s"] / 60.0}
        rec.update(score(inference_variables(state), config, sources, with_sgbm=False))
        rec["eval_seconds"] = time.perf_counter() - t0
        curve["records"] = [r for r in curve["records"] if r["step"] < step] + [rec]
        save()
        plot(curve, args.out + ".png")
        line = "  ".join(f"{n}: init {rec[n]['initial']['all_epe']:.2f} ref "
                         f"{rec[n]['refined']['all_epe']:.2f}"
                         + (f" guided {rec[n]['guided']['all_epe']:.2f}" if "guided" in rec[n] else "")
                         + f" (sgbm {curve['sgbm'][n]['all_epe']:.2f})"
                         for n in sources)
        print(f"[curve] step {step}, {rec['train_minutes']:.1f} train min: {line}", flush=True)

    def on_step(step, state):
        jax.block_until_ready(state.step)  # the step is dispatched asynchronously
        now = time.perf_counter()
        if clock["t"] is not None:
            clock["train_s"] += now - clock["t"]
        if step % ckpt_every == 0:
            # saved with the checkpoint: a run killed later resumes at this step's clock
            curve["clock"][str(step)] = clock["train_s"]
            save()
        stop = clock["train_s"] >= budget_s or step >= int(config.train.num_steps)
        if stop:
            curve["clock"][str(step)] = clock["train_s"]
        if stop or clock["train_s"] - clock["last_eval_s"] >= every_s:
            evaluate_now(step, state)
            clock["last_eval_s"] = clock["train_s"]
        clock["t"] = time.perf_counter()  # evaluation time is not training time
        return stop

    result = train(config, args.workdir, on_step=on_step, progress=False)
    if not curve["records"] or curve["records"][-1]["step"] != result.step:
        evaluate_now(result.step, result.state)
    save()
    return curve


if __name__ == "__main__":
    from stereodiff_jax.runtime import configure_cpu

    configure_cpu()  # the package's XLA:CPU and malloc settings, before JAX starts
    main()
