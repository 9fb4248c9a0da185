"""The paper's ablation tables, one config switch per row, trained and scored by one command.

    python -m stereodiff_jax.cli.ablations --table all --recipe configs/small.py \
        --out runs/ablations --seeds 0,1 [--train_steps N] [--only ROW,ROW]

Every row of a table is the recipe plus that row's overrides, trained with the same seed(s),
data order and budget (the recipe's `train.num_steps`, or `--train_steps`), then scored on
the same held-out data (`stereodiff_jax.evaluation.heldout`: held-out synthetic pairs and the real
Motorcycle pair; OpenCV SGBM is scored once as a reference and kept apart from the rows).
Rows with the same overrides are one run shared by every table that has them (the full
model is in all five). Resumable: a finished row's `result.json` is reused, an unfinished
row's training resumes from its checkpoint, so a long table completes over several runs.

Writes OUT/table_<name>.json ({"rows": [{"name", "overrides", "ours": {...},
"spread": {...}, "paper": {...}}], "kendall_tau": {...}, "seeds": [...], "sgbm": {...}}),
OUT/table_<name>.md (our EPE / 3-px error beside the paper's KITTI 2015 3-px error and
Scene Flow EPE) and OUT/table_<name>.png. "ours" is the model's output (the refined map;
for refinement = "none", the initial map), pooled over pixels, averaged over seeds;
"spread" is max - min over seeds; bad-3 is a fraction in the JSON, a percentage in the
markdown. "initial" is the same run's initial map and "gain" = initial - ours (the
refinement's own effect, without the stereo part's run-to-run spread). `kendall_tau`
compares our ordering of the rows by held-out EPE (and by gain) on each set with the
paper's by Scene Flow EPE and KITTI 2015 3-px error (tau-b; 1 = same order).

Paper numbers: Tables "Ablation results", "attention mechanisms", "refinement strategies"
and "reverse diffusion steps" of the paper. Two of its rows are one run here: the SAP table's
"no SSB, no CSB" row and the attention table's "Baseline (None)" are the same configuration
(S = F; SAP with both blocks off would add only its fuse conv's bias) with the same numbers
in the paper (1.74 / 0.90).
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import math
import os
import time
from typing import Optional, Sequence

PAPER_COLUMNS = ("kitti2015_3px", "sceneflow_epe")


@dataclasses.dataclass(frozen=True)
class Row:
    key: str  # short name, for --only
    name: str
    overrides: tuple  # ((field, value), ...) on top of the recipe
    paper: tuple  # (KITTI 2015 3-px error %, Scene Flow EPE px)
    eval_steps: Optional[int] = None  # reverse steps at evaluation (None: the recipe's)

    @property
    def paper_dict(self) -> dict:
        return dict(zip(PAPER_COLUMNS, self.paper))


FULL = ()  # the full model: the recipe unchanged

TABLES = {
    "pyramid": ("Cost-volume pyramid (Table 'Ablation results', rows 1-3)", (
        Row("large", "Large (H/4)", (("model.scales", 1),), (2.03, 1.30)),
        Row("large_middle", "Large + Middle (H/4, H/8)", (("model.scales", 2),), (1.91, 1.22)),
        Row("all_scales", "Large + Middle + Small (all three)", FULL, (1.81, 1.08)),
    )),
    "sap": ("Saliency Attention Perception blocks (Table 'Ablation results', rows 4-6 and last)", (
        Row("no_sap_blocks", "no SSB, no CSB", (("model.attention", "none"),), (1.74, 0.90)),
        Row("ssb", "SSB only", (("model.use_csb", False),), (1.69, 0.81)),
        Row("csb", "CSB only", (("model.use_ssb", False),), (1.63, 0.76)),
        Row("ssb_csb", "SSB + CSB (full)", FULL, (1.52, 0.51)),
    )),
    "attention": ("Attention module in place of SAP (Table 'attention mechanisms')", (
        Row("none", "Baseline (None)", (("model.attention", "none"),), (1.74, 0.90)),
        Row("se", "SE", (("model.attention", "se"),), (1.70, 0.85)),
        Row("cbam", "CBAM", (("model.attention", "cbam"),), (1.67, 0.80)),
        Row("gc", "GC block", (("model.attention", "gc"),), (1.65, 0.76)),
        Row("nonlocal", "Non-local", (("model.attention", "nonlocal"),), (1.61, 0.70)),
        Row("sap", "SAP", FULL, (1.52, 0.51)),
    )),
    "refinement": ("Refinement operator (Table 'refinement strategies')", (
        Row("none", "Initial disparity, no refinement", (("model.refinement", "none"),), (1.95, 1.25)),
        Row("cnn", "CNN, D_ini + C', 1 update", (("model.refinement", "cnn"),), (1.82, 1.02)),
        Row("convgru", "ConvGRU, D_ini + C', 4 updates", (("model.refinement", "convgru"),), (1.73, 0.81)),
        Row("dini_only", "Diffusion without SAP, D_ini, 4 steps", (("model.condition", "dini_only"),),
            (1.74, 0.90)),
        Row("diffusion", "SAP-conditioned diffusion, D_ini + C', 4 steps", FULL, (1.52, 0.51)),
    )),
    "steps": ("Reverse diffusion steps at evaluation (Table 'reverse diffusion steps')", (
        Row("1", "1 step", FULL, (1.82, 1.03), eval_steps=1),
        Row("2", "2 steps", FULL, (1.64, 0.74), eval_steps=2),
        Row("4", "4 steps", FULL, (1.52, 0.51), eval_steps=4),
        Row("8", "8 steps", FULL, (1.50, 0.48), eval_steps=8),
        Row("12", "12 steps", FULL, (1.49, 0.47), eval_steps=12),
    )),
}
TABLE_NAMES = tuple(TABLES)
# What a row is scored on: the held-out sets of `stereodiff_jax.evaluation.heldout`.
DATASETS = ("synthetic", "motorcycle")
SCORES = ("all_epe", "all_bad_3px", "edge_epe", "non_edge_epe")


# ----------------------------------------------------------------------------- statistics


def kendall_tau(a: Sequence[float], b: Sequence[float]) -> float:
    """Kendall's tau-b between two score lists over the same items (ties allowed).

    tau_b = (concordant - discordant) / sqrt((n0 - ties_a) (n0 - ties_b)), n0 = n(n-1)/2;
    NaN when either list is constant or has fewer than two items.
    """
    if len(a) != len(b):
        raise ValueError(f"kendall_tau: {len(a)} vs {len(b)} items")
    n = len(a)
    conc = disc = ties_a = ties_b = 0
    for i in range(n):
        for j in range(i + 1, n):
            da, db = a[i] - a[j], b[i] - b[j]
            if da == 0:
                ties_a += 1
            if db == 0:
                ties_b += 1
            if da * db > 0:
                conc += 1
            elif da * db < 0:
                disc += 1
    n0 = n * (n - 1) // 2
    den = math.sqrt((n0 - ties_a) * (n0 - ties_b))
    return float("nan") if den == 0 else (conc - disc) / den


def aggregate(per_seed: Sequence[dict]) -> tuple[dict, dict]:
    """[{dataset: {score: v}}] over seeds -> (mean, max - min), same nesting."""
    mean, spread = {}, {}
    for ds in per_seed[0]:
        mean[ds], spread[ds] = {}, {}
        for k in per_seed[0][ds]:
            vals = [s[ds][k] for s in per_seed]
            mean[ds][k] = sum(vals) / len(vals)
            spread[ds][k] = max(vals) - min(vals)
    return mean, spread


# ----------------------------------------------------------------------------- rows


def row_id(overrides: tuple, seed: int, train_steps: int, config_text: str = "") -> str:
    """A stable folder name for one training run: its overrides, seed and budget, and the
    resolved config it trains (`config_text`), so that an edited recipe or another `--set`
    starts new rows instead of reusing results and checkpoints of the old one."""
    text = json.dumps([list(map(list, overrides)), seed, train_steps, config_text],
                      sort_keys=True)
    tag = "-".join(f"{k.split('.')[-1]}_{v}" for k, v in overrides) or "full"
    return f"{tag}__seed{seed}__steps{train_steps}__{hashlib.sha1(text.encode()).hexdigest()[:8]}"


def scale_budget(config, steps: int) -> None:
    """Sets train.num_steps; a warm-up is scaled with the budget (same fraction), so a
    shorter `--train_steps` keeps the recipe's schedule shape."""
    t = config.train
    old = int(t.num_steps)
    if steps != old and int(t.get("warmup_steps", 0)):
        t.warmup_steps = max(0, min(steps - 1, round(int(t.warmup_steps) * steps / old)))
    t.num_steps = int(steps)


def _output_scores(scores: dict, method: str = "refined") -> dict:
    """{dataset: {method: metrics}} -> {dataset: metrics of one method} (default: the
    model's output; "initial": the stereo part's map of the same run)."""
    return {ds: {k: m[method][k] for k in SCORES if k in m[method]}
            for ds, m in scores.items()}


def run_row(recipe: str, overrides: tuple, seed: int, train_steps: Optional[int], out: str,
            sources: dict, eval_steps: Sequence[int], set_: Sequence[tuple] = ()) -> dict:
    """Trains one row (or resumes it) and scores it at each reverse-step count in
    `eval_steps`; the result is cached in OUT/rows/<row_id>/result.json."""
    from stereodiff_jax.config import apply_overrides, config_to_json, load_config
    from stereodiff_jax.evaluation.heldout import score
    from stereodiff_jax.train.loop import train
    from stereodiff_jax.train.step import inference_variables

    config = load_config(recipe)
    apply_overrides(config, tuple(set_))
    config.seed = int(seed)
    steps = int(train_steps if train_steps is not None else config.train.num_steps)
    scale_budget(config, steps)
    apply_overrides(config, overrides)
    rid = row_id(overrides, seed, steps, config_to_json(config))
    folder = os.path.join(out, "rows", rid)
    path = os.path.join(folder, "result.json")
    result = None
    if os.path.exists(path):
        with open(path) as f:
            result = json.load(f)
    missing = [n for n in eval_steps if result is None or str(n) not in result["by_steps"]]
    if not missing:
        print(f"[ablations] {rid}: done, skipped", flush=True)
        return result
    t0 = time.perf_counter()
    run = train(config, os.path.join(folder, "train"), progress=False)
    train_s = time.perf_counter() - t0
    variables = inference_variables(run.state)
    if result is None:
        result = {"row_id": rid, "overrides": [list(o) for o in overrides], "seed": int(seed),
                  "train_steps": steps, "recipe": recipe, "set": [list(s) for s in set_],
                  "train_seconds_this_run": train_s,
                  "final_loss": float(run.last_metrics.get("loss", float("nan")))
                  if run.last_metrics else None, "by_steps": {}}
    for n in missing:
        print(f"[ablations] {rid}: scoring with {n} reverse steps", flush=True)
        result["by_steps"][str(n)] = score(variables, config, sources, with_sgbm=False,
                                           num_steps=n)
    os.makedirs(folder, exist_ok=True)
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        json.dump(result, f, indent=1)
    os.replace(tmp, path)
    return result


# ----------------------------------------------------------------------------- tables


def build_table(name: str, rows: Sequence[Row], results: dict, seeds: Sequence[int],
                default_steps: int, sgbm: dict) -> dict:
    """The table's JSON from results {(overrides, seed): row result} of its rows."""
    title = TABLES[name][0]
    out_rows = []
    for row in rows:
        n = str(row.eval_steps or default_steps)
        per_seed = [_output_scores(results[(row.overrides, s)]["by_steps"][n]) for s in seeds]
        mean, spread = aggregate(per_seed)
        # The same run's initial map: the refinement's own gain (initial - output) does not
        # carry the run-to-run spread of the stereo part, which every row also trains.
        initial, _ = aggregate([_output_scores(results[(row.overrides, s)]["by_steps"][n],
                                               "initial") for s in seeds])
        gain = {ds: {k: initial[ds][k] - v for k, v in mean[ds].items() if k in initial[ds]}
                for ds in mean}
        out_rows.append({"key": row.key, "name": row.name, "overrides": [list(o) for o in row.overrides],
                         "eval_steps": int(n), "ours": mean, "spread": spread,
                         "initial": initial, "gain": gain, "paper": row.paper_dict})
    tau = {}
    for ds in DATASETS:
        if all(ds in r["ours"] for r in out_rows):
            ours = [r["ours"][ds]["all_epe"] for r in out_rows]
            tau[f"{ds}_epe_vs_sceneflow_epe"] = kendall_tau(
                ours, [r["paper"]["sceneflow_epe"] for r in out_rows])
            tau[f"{ds}_epe_vs_kitti2015_3px"] = kendall_tau(
                ours, [r["paper"]["kitti2015_3px"] for r in out_rows])
            # The same against the refinement's own gain (a larger gain ranks like a lower
            # paper EPE), which does not carry the stereo part's run-to-run spread.
            tau[f"{ds}_gain_vs_sceneflow_epe"] = kendall_tau(
                [-r["gain"][ds]["all_epe"] for r in out_rows],
                [r["paper"]["sceneflow_epe"] for r in out_rows])
    return {"table": name, "title": title, "rows": out_rows, "kendall_tau": tau,
            "seeds": list(seeds), "sgbm": sgbm}


def _f(v, pct=False):
    """Two decimals, or a fraction as a percentage with one (pct)."""
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else (
        f"{100 * v:.1f}" if pct else f"{v:.2f}")


def table_markdown(t: dict, recipe: str, train_steps: int) -> str:
    ds = [d for d in DATASETS if d in t["rows"][0]["ours"]]
    head = ["Row"]
    for d in ds:
        head += [f"{d} EPE", f"{d} 3-px %"]
    head += ["seed spread (EPE)", "refinement gain (initial - ours, EPE)",
             "paper KITTI 2015 3-px %", "paper Scene Flow EPE"]
    lines = [f"### {t['title']}", "",
             f"Recipe `{recipe}`, {train_steps} training steps per row, seeds "
             f"{', '.join(map(str, t['seeds']))}; ours = mean over seeds, pooled over pixels.",
             "", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in t["rows"]:
        cells = [r["name"]]
        for d in ds:
            cells += [_f(r["ours"][d]["all_epe"]), _f(r["ours"][d]["all_bad_3px"], True)]
        cells.append(" / ".join(_f(r["spread"][d]["all_epe"]) for d in ds)
                     if len(t["seeds"]) > 1 else "- (one seed)")
        cells.append(" / ".join(_f(r.get("gain", {}).get(d, {}).get("all_epe")) for d in ds))
        cells += [f"{r['paper']['kitti2015_3px']:.2f}", _f(r["paper"]["sceneflow_epe"])]
        lines.append("| " + " | ".join(cells) + " |")
    if t.get("sgbm"):
        cells = ["OpenCV SGBM (reference)"]
        for d in ds:
            s = t["sgbm"].get(d, {})
            cells += [_f(s.get("all_epe")), _f(s.get("all_bad_3px"), True)]
        cells += ["-", "-", "-", "-"]
        lines.append("| " + " | ".join(cells) + " |")
    lines += ["", "Kendall's tau-b of our row order against the paper's (1 = same order): "
              + ", ".join(f"{k} {_f(v)}" for k, v in t["kendall_tau"].items()), ""]
    return "\n".join(lines)


def table_plot(t: dict, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    names = [r["name"] for r in t["rows"]]
    ds = [d for d in DATASETS if d in t["rows"][0]["ours"]]
    fig, axes = plt.subplots(1, len(ds) + 1, figsize=(4.5 * (len(ds) + 1), 3.6), squeeze=False)
    x = np.arange(len(names))
    for ax, d in zip(axes[0], ds):
        v = [r["ours"][d]["all_epe"] for r in t["rows"]]
        e = [r["spread"][d]["all_epe"] / 2 for r in t["rows"]]
        ax.bar(x, v, yerr=e, color="tab:blue", capsize=3)
        if t.get("sgbm") and d in t["sgbm"]:
            ax.axhline(t["sgbm"][d]["all_epe"], color="k", lw=1, label="SGBM")
            ax.legend(fontsize=7)
        ax.set_title(f"ours: held-out {d} EPE (px)")
    axes[0][-1].bar(x, [r["paper"]["sceneflow_epe"] for r in t["rows"]], color="tab:gray")
    axes[0][-1].set_title("paper: Scene Flow EPE (px)")
    for ax in axes[0]:
        ax.set_xticks(x)
        ax.set_xticklabels(names, rotation=35, ha="right", fontsize=7)
    fig.suptitle(t["title"], fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--table", required=True, choices=TABLE_NAMES + ("all",))
    ap.add_argument("--recipe", required=True, help="the config every row starts from")
    ap.add_argument("--out", required=True, help="folder of rows/ and the table files")
    ap.add_argument("--seeds", default="0", help="comma-separated training seeds")
    ap.add_argument("--train_steps", type=int, default=None,
                    help="per-row budget (default: the recipe's train.num_steps)")
    ap.add_argument("--only", default="", help="comma-separated row keys to run (Row.key: e.g. "
                                                "none,cnn); the table is then marked partial")
    ap.add_argument("--eval_pairs", type=int, default=8, help="held-out synthetic pairs")
    ap.add_argument("--datasets", default=",".join(DATASETS))
    ap.add_argument("--eval_steps", default="1,2,4,8,12",
                    help="the steps table's reverse-step counts")
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                    help="recipe override for every row (e.g. data.synthetic_hw=(64,128))")
    args = ap.parse_args(argv)

    import jax
    from absl import logging

    logging.set_verbosity(logging.WARNING)
    from stereodiff_jax.config import apply_overrides, load_config, parse_overrides
    from stereodiff_jax.evaluation.heldout import held_out_sources, score

    seeds = [int(s) for s in args.seeds.split(",") if s != ""]
    set_ = parse_overrides(args.set)
    base = load_config(args.recipe)
    apply_overrides(base, set_)
    steps = int(args.train_steps if args.train_steps is not None else base.train.num_steps)
    default_eval = int(base.diffusion.num_steps)
    names = list(TABLE_NAMES) if args.table == "all" else [args.table]
    only = {s.strip() for s in args.only.split(",") if s.strip()}
    wanted_ds = [d for d in args.datasets.split(",") if d]
    sources = held_out_sources(base, args.eval_pairs)
    unknown = set(wanted_ds) - set(sources)
    if unknown:
        raise SystemExit(f"--datasets: unknown {sorted(unknown)}; choose from {sorted(sources)}")
    sources = {d: sources[d] for d in wanted_ds}
    os.makedirs(args.out, exist_ok=True)

    sgbm_path = os.path.join(args.out, "sgbm.json")
    key = {"datasets": wanted_ds, "eval_pairs": args.eval_pairs, "set": [list(s) for s in set_]}
    sgbm = None
    if os.path.exists(sgbm_path):
        with open(sgbm_path) as f:
            cached = json.load(f)
        if cached.get("key") == key:
            sgbm = cached["sgbm"]
    if sgbm is None:
        sgbm = {d: v["sgbm"] for d, v in score(None, base, sources, with_sgbm=True).items()}
        with open(sgbm_path + ".tmp", "w") as f:
            json.dump({"key": key, "sgbm": sgbm}, f, indent=1)
        os.replace(sgbm_path + ".tmp", sgbm_path)

    # Which runs each table needs, and at which reverse-step counts they are scored.
    needs: dict = {}
    eval_list = [int(s) for s in args.eval_steps.split(",") if s]
    for name in names:
        for row in TABLES[name][1]:
            if only and row.key not in only:
                continue
            if name == "steps" and row.eval_steps not in eval_list:
                continue
            needs.setdefault(row.overrides, set()).add(row.eval_steps or default_eval)
    results = {}
    for overrides, ev in needs.items():
        for s in seeds:
            results[(overrides, s)] = run_row(args.recipe, overrides, s, steps, args.out,
                                              sources, sorted(ev), set_)
    tables = {}
    for name in names:
        title, rows = TABLES[name]
        kept = tuple(r for r in rows if (not only or r.key in only)
                     and (name != "steps" or r.eval_steps in eval_list))
        if not kept:
            continue
        t = build_table(name, kept, results, seeds, default_eval, sgbm)
        t.update({"recipe": args.recipe, "train_steps": steps, "set": [list(s) for s in set_],
                  "partial": len(kept) != len(rows), "device": str(jax.devices()[0].device_kind)})
        base_path = os.path.join(args.out, f"table_{name}")
        with open(base_path + ".json", "w") as f:
            json.dump(t, f, indent=1)
        with open(base_path + ".md", "w") as f:
            f.write(table_markdown(t, args.recipe, steps))
        table_plot(t, base_path + ".png")
        print(table_markdown(t, args.recipe, steps), flush=True)
        tables[name] = t
    return tables


if __name__ == "__main__":
    from stereodiff_jax.runtime import configure_cpu

    configure_cpu()  # the package's XLA:CPU and malloc settings, before JAX starts
    main()
