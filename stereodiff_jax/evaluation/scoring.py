"""Evaluation of a model on a dataset: the paper's metrics, SGBM reference, figures, runtime.

For every pair the initial (soft-argmin) and the refined (diffusion) maps come from one
`predict` call, and OpenCV SGBM runs on the same pair; all three are scored on the same
masks. Regions: all (the dataset's valid GT), noc (where the dataset has it), bg / fg (KITTI
2015 obj_map) and the paper's edge / non-edge regions (0 < gt < D). The accumulator keeps
per-image counts, so both pooled numbers (KITTI 2015 devkit, the paper's edge table) and
per-image means (KITTI 2012 devkit) are reported.

Valid-pixel rules: Scene Flow and the synthetic set score 0 < gt < D (GwcNet's rule); the
real benchmarks score every pixel with ground truth.
"""

from __future__ import annotations

import os
import time
import warnings
from typing import Optional, Sequence

import jax
import numpy as np

from stereodiff_jax.evaluation import baselines, metrics, viz
from stereodiff_jax import inference

METHODS = ("initial", "refined", "sgbm")
BOUNDED_SOURCES = ("sceneflow", "synthetic", "planes")


def _masks(sample: dict, max_disp: float, bounded: bool) -> dict:
    gt = sample["disp"]
    valid = sample["valid"].astype(bool) & np.isfinite(gt) & (gt > 0)
    if bounded:
        valid = valid & (gt < max_disp)
    return metrics.region_masks(np.where(valid, gt, 0.0), valid, noc_valid=sample.get("noc"),
                                obj_map=sample.get("obj_map"), max_disp=max_disp)


def figure(sample: dict, pred: inference.Prediction, sgbm: Optional[np.ndarray],
           max_disp: float) -> np.ndarray:
    """The paper's Figure 5 layout: input, initial, refined (+ GT, errors, SGBM)."""
    gt = sample.get("disp")
    vmax = float(np.nanmax(gt[sample["valid"]])) if gt is not None and sample["valid"].any() \
        else float(np.nanmax(pred.refined))
    vmax = min(max(vmax, 1.0), max_disp)
    panels = [("left", sample["left"]),
              ("initial", viz.disparity_to_color(pred.initial, vmax)),
              ("refined", viz.disparity_to_color(pred.refined, vmax))]
    if gt is not None:
        valid = sample["valid"]
        panels += [("ground truth", viz.disparity_to_color(gt, vmax, valid)),
                   ("initial error", viz.error_to_color(pred.initial, gt, valid)),
                   ("refined error", viz.error_to_color(pred.refined, gt, valid))]
    if sgbm is not None:
        panels.append(("SGBM", viz.disparity_to_color(sgbm, vmax)))
        if gt is not None:
            panels.append(("SGBM error", viz.error_to_color(sgbm, gt, sample["valid"])))
    return viz.compose(panels, columns=3 if gt is not None else len(panels))


class _RangeCheck:
    """Ground truth the model cannot reach: disparities >= max_disp, and Middlebury / ETH3D
    calib `ndisp` above max_disp. Warned once per dataset, with the fraction, and reported."""

    def __init__(self, name: str, max_disp: float, bounded: bool):
        self.name, self.max_disp, self.bounded = name, max_disp, bounded
        self.beyond = self.valid = 0
        self.ndisp_over = []

    def update(self, sample: dict) -> None:
        if "disp" in sample:
            gt = sample["disp"]
            v = sample["valid"].astype(bool) & np.isfinite(gt) & (gt > 0)
            self.valid += int(v.sum())
            self.beyond += int((v & (gt >= self.max_disp)).sum())
        if int(sample.get("ndisp", 0)) > self.max_disp:
            self.ndisp_over.append((str(sample.get("id", "?")), int(sample["ndisp"])))

    def finish(self) -> dict:
        frac = self.beyond / max(self.valid, 1)
        if self.beyond:
            what = ("left out of the scores (this dataset scores 0 < gt < max_disp)"
                    if self.bounded else "scored, although the model cannot predict them")
            warnings.warn(f"{self.name}: {frac:.3%} of the valid ground-truth pixels "
                          f"({self.beyond}) have disparity >= the model's max_disp "
                          f"{self.max_disp:g}; they are {what}", stacklevel=3)
        if self.ndisp_over:
            shown = ", ".join(f"{i} (ndisp {d})" for i, d in self.ndisp_over[:5])
            warnings.warn(f"{self.name}: {len(self.ndisp_over)} pair(s) have a calib ndisp above "
                          f"the model's max_disp {self.max_disp:g}: {shown}"
                          + (" ..." if len(self.ndisp_over) > 5 else ""), stacklevel=3)
        return {"gt_beyond_max_disp_fraction": frac,
                "ndisp_above_max_disp": [list(x) for x in self.ndisp_over]}


def uncertainty_maps(pred: inference.Prediction) -> dict:
    """The three per-pixel uncertainty maps we compare (larger = less sure)."""
    return {"seed spread": pred.samples_std,
            "1 - confidence": 1.0 - pred.confidence,
            "abs(refined - initial)": np.abs(pred.refined - pred.initial)}


def evaluate_source(variables, config, source, *, name: str, num_steps: Optional[int] = None,
                    max_pairs: Optional[int] = None, out_dir: Optional[str] = None,
                    num_figures: int = 4, with_sgbm: bool = True,
                    runtime_steps: Sequence[int] = (), key=None,
                    pad_fill: Optional[str] = None, progress: bool = False,
                    uncertainty_samples: int = 0, rescale: bool = False,
                    shape_buckets: bool = False, shared_sizes: Sequence = ()) -> dict:
    """Scores `source` and returns {"methods": {method: summary}, "per_pair", "runtime_s",
    "num_pairs", "gt_beyond_max_disp_fraction", "ndisp_above_max_disp"}.

    Each summary is `ErrorAccumulator.summary()`: pooled and image_mean, per region.
    With `variables=None` only SGBM is scored (a reference computed once).
    progress: a progress bar over the pairs (stderr).
    uncertainty_samples: K > 0 runs K samplers per pair (`predict(num_samples=K)`; the
      refined row is then their mean) and adds "uncertainty": the sparsification / AUSE /
      Spearman summary (`uncertainty.UncertaintyAccumulator`) of three maps: the seed
      spread, 1 - confidence and abs(refined - initial), against the refined map's error.
    rescale: the real-set protocol for pairs whose disparities exceed the model's range D:
      each pair is downscaled (area) by s = `protocol_scale(max GT, D)`, predicted, and the
      maps upsampled back (bilinear) and divided by s, so every error is in pixels of the
      stored pair; every pixel with ground truth is scored, and SGBM runs at the native
      size over `sgbm_range(max GT)` disparities.
    shape_buckets: pairs of several sizes padded to a few shared sizes
      (`inference.shape_buckets`), so fewer programs are compiled: for sets like the real
      one, where most pairs have a padded size of their own (the maps move a little with
      the wider pad, so the option is off by default; the report says which it was).
    shared_sizes: with `shape_buckets`, padded sizes another set compiles anyway (its
      `bucket_sizes`), which this set's pairs may be padded up to at no compile cost.
    "per_pair": one `_pair_record` per pair with ground truth (EPE, bad-2, bad-3 on all and
    noc pixels per method); `real_summary` turns it into means over pairs and SGBM wins.
    """
    if variables is None:
        if not with_sgbm:
            raise ValueError("variables=None scores SGBM only; with_sgbm must be True")
        return _score_sgbm_only(config, source, name=name, max_pairs=max_pairs,
                                rescale=rescale)
    D = float(config.model.max_disp)
    steps = int(num_steps or config.diffusion.num_steps)
    n = len(source) if max_pairs is None else min(len(source), int(max_pairs))
    accs = {m: metrics.ErrorAccumulator() for m in METHODS if m != "sgbm" or with_sgbm}
    if bool(config.model.get("cond_dini_guided", False)):
        # the refinement's non-learned cue on its own (model.cond_dini_guided): what the
        # learned refinement must beat to have added anything to it
        accs["guided"] = metrics.ErrorAccumulator()
    bounded = name in BOUNDED_SOURCES
    if out_dir:
        os.makedirs(out_dir, exist_ok=True)
    range_check = _RangeCheck(name, D, bounded)
    K = int(uncertainty_samples)
    unc = None
    if K > 0:
        from stereodiff_jax.evaluation.uncertainty import UncertaintyAccumulator

        unc = UncertaintyAccumulator()
    buckets = None
    if shape_buckets and n:
        sizes = padded_sizes(source, rescale, D, n)
        table = inference.shape_buckets(sizes, shared=shared_sizes)
        buckets = [table[hw] for hw in sizes]
    pairs = range(n)
    if progress:
        from tqdm import tqdm

        pairs = tqdm(pairs, desc=f"evaluate {name}", unit="pair", dynamic_ncols=True)
    per_pair = []
    for i in pairs:
        s = source[i]
        scale = protocol_scale(_gt_max(s), D) if rescale else 1.0
        if not rescale:
            range_check.update(s)
        pred = predict_rescaled(variables, s["left"], s["right"], scale, config=config,
                                num_steps=steps, key=key, pad_fill=pad_fill,
                                num_samples=max(K, 1), with_guided="guided" in accs,
                                pad_size=None if buckets is None else buckets[i])
        sg = None
        if with_sgbm:
            sg = baselines.sgbm(s["left"], s["right"],
                                max_disp=sgbm_range(_gt_max(s)) if rescale else int(D))
        if "disp" in s:
            m = _masks(s, np.inf if rescale else D, bounded)
            gt = np.where(m["all"], s["disp"], 0.0)
            maps = {"initial": pred.initial, "refined": pred.refined, "guided": pred.guided,
                    "sgbm": sg}
            for meth, acc in accs.items():
                acc.update(maps[meth], gt, m)
            if unc is not None:
                unc.update(uncertainty_maps(pred), np.abs(pred.refined - gt), m["all"])
            per_pair.append(_pair_record(s, scale, {k: maps[k] for k in accs}, gt, m))
        if out_dir and i < num_figures:
            from stereodiff_jax.data.io import write_image

            write_image(os.path.join(out_dir, f"{name}_{i:03d}.png"), figure(s, pred, sg, D))
    report = {"num_pairs": n, "num_steps": steps,
              "methods": {m: a.summary() for m, a in accs.items()},
              "per_pair": per_pair, "rescaled": bool(rescale),
              "padded_sizes": (None if buckets is None
                               else sorted({f"{h}x{w}" for h, w in buckets})),
              **({} if rescale else range_check.finish())}
    if unc is not None:
        report["uncertainty"] = unc.summary()
        report["uncertainty_samples"] = K
    if runtime_steps and n:
        s = source[0]
        rt = {}
        # the program the scoring ran (every step count shares it; the guided map with it)
        kw = dict(config=config, with_guided="guided" in accs,
                  pad_size=None if buckets is None else buckets[0])
        for k in runtime_steps:
            inference.predict(variables, s["left"], s["right"], num_steps=k, **kw)
            t = time.perf_counter()
            reps = 2
            for _ in range(reps):
                inference.predict(variables, s["left"], s["right"], num_steps=k, **kw)
            rt[str(k)] = (time.perf_counter() - t) / reps
        report["runtime_s"] = {"per_pair": rt, "image_size": list(s["left"].shape[:2]),
                               "device": str(jax.devices()[0].device_kind)}
    return report


PROTOCOL_FILL = 0.94  # the rescaled pair's largest disparity as a fraction of D


def protocol_scale(gt_max: float, max_disp: float) -> float:
    """s = min(1, 0.94 D / max GT): the downscaling that brings a pair inside the model's
    range (1 for a pair without ground truth)."""
    if not np.isfinite(gt_max) or gt_max <= 0:
        return 1.0
    return float(min(1.0, PROTOCOL_FILL * float(max_disp) / float(gt_max)))


def sgbm_range(gt_max: float) -> int:
    """SGBM's numDisparities for a pair: the next multiple of 16 above 1.1 x max GT."""
    return int(16 * (int(1.1 * max(float(gt_max), 0.0)) // 16 + 1))


def _gt_max(sample: dict) -> float:
    if "gt_max" in sample:
        return float(sample["gt_max"])
    if "disp" not in sample:
        return 0.0
    v = sample["valid"].astype(bool) & np.isfinite(sample["disp"])
    return float(sample["disp"][v].max()) if v.any() else 0.0


def _scaled_size(height: int, width: int, scale: float) -> tuple[int, int]:
    """(h, w) that `predict_rescaled` predicts a height x width pair at."""
    if scale >= 1.0:
        return int(height), int(width)
    return max(1, int(round(height * scale))), max(1, int(round(width * scale)))


def padded_sizes(source, rescale: bool, max_disp: float, n: Optional[int] = None) -> list:
    """The padded (H, W) of the first `n` pairs of `source` (all when None) as `predict`
    gets them (downscaled first when `rescale`)."""
    n = len(source) if n is None else n
    return [inference.padded_size(*_input_size(source[i], rescale, max_disp))
            for i in range(n)]


def bucket_sizes(source, rescale: bool, max_disp: float) -> list:
    """The padded sizes `evaluate_source(..., shape_buckets=True)` compiles for `source`."""
    return sorted(set(inference.shape_buckets(padded_sizes(source, rescale,
                                                           max_disp)).values()))


def _input_size(sample: dict, rescale: bool, max_disp: float) -> tuple[int, int]:
    """(h, w) of the pair as the network gets it: downscaled by the protocol's factor when
    `rescale`."""
    H, W = sample["left"].shape[:2]
    return _scaled_size(H, W, protocol_scale(_gt_max(sample), max_disp) if rescale else 1.0)


def predict_rescaled(variables, left: np.ndarray, right: np.ndarray, scale: float,
                     **predict_kw) -> inference.Prediction:
    """`inference.predict` on the pair downscaled by `scale` (area interpolation), every
    map upsampled back to the pair's size (bilinear) and the disparities divided by the
    horizontal factor actually used; `scale` 1 is `predict` itself."""
    if scale >= 1.0:
        return inference.predict(variables, left, right, **predict_kw)
    import cv2

    H, W = left.shape[:2]
    h, w = _scaled_size(H, W, scale)
    small = [cv2.resize(np.ascontiguousarray(x), (w, h), interpolation=cv2.INTER_AREA)
             for x in (left, right)]
    pred = inference.predict(variables, small[0], small[1], **predict_kw)
    sx = w / W

    def up(x, disparity: bool):
        if x is None:
            return None
        y = cv2.resize(np.asarray(x, np.float32), (W, H), interpolation=cv2.INTER_LINEAR)
        return y / np.float32(sx) if disparity else y

    return inference.Prediction(refined=up(pred.refined, True), initial=up(pred.initial, True),
                                confidence=up(pred.confidence, False),
                                samples_std=up(pred.samples_std, True),
                                guided=up(pred.guided, True))


PAIR_METRICS = ("epe", "bad_2px", "bad_3px", "d1")  # d1: KITTI's rule, > 3 px and > 5 %


def _pair_record(sample: dict, scale: float, maps: dict, gt: np.ndarray, masks: dict) -> dict:
    """{"id", "dataset", "scale", method: {region: {metric: value}}} for one pair, on the
    all and (where the pair has a mask) noc regions."""
    rec = {"id": str(sample.get("id", "?")), "dataset": str(sample.get("dataset", "")),
           "scale": float(scale)}
    for meth, pred in maps.items():
        rec[meth] = {}
        for region in ("all", "noc"):
            if region in masks and np.asarray(masks[region]).any():
                e = metrics.disparity_errors(pred, gt, masks[region])
                rec[meth][region] = {k: float(e[k]) for k in PAIR_METRICS}
    return rec


def real_summary(report: dict) -> dict:
    """Means over pairs from `report["per_pair"]`, per dataset and over all pairs.

    Returns {group: {"num_pairs", method: {region: {metric: mean}}, "beats_sgbm": {method:
    pairs whose all-pixel EPE is below SGBM's}}}, group "all" plus one per dataset name.
    """
    recs = report.get("per_pair", [])
    groups = {"all": recs}
    for r in recs:
        groups.setdefault(r.get("dataset") or "unknown", []).append(r)
    methods = [m for m in report["methods"]]
    out = {}
    for g, rs in groups.items():
        summ = {"num_pairs": len(rs)}
        for meth in methods:
            summ[meth] = {}
            for region in ("all", "noc"):
                vals = [r[meth][region] for r in rs if region in r.get(meth, {})]
                if vals:  # (reports written before d1 was recorded lack it)
                    summ[meth][region] = {k: float(np.mean([v[k] for v in vals]))
                                          for k in PAIR_METRICS if all(k in v for v in vals)}
                    summ[meth][region]["num_pairs"] = len(vals)
        if "sgbm" in methods:
            summ["beats_sgbm"] = {
                meth: int(sum(r[meth]["all"]["epe"] < r["sgbm"]["all"]["epe"] for r in rs))
                for meth in methods if meth != "sgbm"}
        out[g] = summ
    return out


def format_real(name: str, report: dict) -> str:
    """The real set's tables: per pair (EPE / bad-3 / D1 per method) and the means over pairs
    per dataset, with the number of pairs each method beats SGBM on. D1 is KITTI's outlier
    rate (> 3 px and > 5 % of the true disparity), on every dataset alike."""
    methods = list(report["methods"])
    lines = [f"### {name}: {report['num_pairs']} pairs, {report['num_steps']} steps, means "
             "over pairs (all pixels with ground truth; noc where a mask exists)"
             + (f"; padded to the shared sizes {', '.join(report['padded_sizes'])}"
                if report.get("padded_sizes") else ""), "",
             "| dataset | pairs | method | EPE | bad-2 (%) | bad-3 (%) | D1 (%) | noc EPE "
             "| noc bad-3 (%) | noc D1 (%) | beats SGBM |", "|" + "---|" * 11]
    for g, summ in real_summary(report).items():
        for meth in methods:
            a, nc = summ[meth].get("all", {}), summ[meth].get("noc", {})
            wins = summ.get("beats_sgbm", {}).get(meth)
            lines.append(f"| {g} | {summ['num_pairs']} | {meth} | {_num(a.get('epe'))} "
                         f"| {_pct(a.get('bad_2px'))} | {_pct(a.get('bad_3px'))} "
                         f"| {_pct(a.get('d1'))} | {_num(nc.get('epe'))} "
                         f"| {_pct(nc.get('bad_3px'))} | {_pct(nc.get('d1'))} "
                         f"| {'-' if wins is None else wins} |")
    lines += ["", "| pair | scale | " + " | ".join(f"{m} EPE" for m in methods) + " | "
              + " | ".join(f"{m} bad-3 (%)" for m in methods) + " | "
              + " | ".join(f"{m} D1 (%)" for m in methods) + " |",
              "|" + "---|" * (2 + 3 * len(methods))]
    for r in report.get("per_pair", []):
        lines.append(f"| {r['id']} | {r['scale']:.3f} | "
                     + " | ".join(_num(r[m]["all"]["epe"]) for m in methods) + " | "
                     + " | ".join(_pct(r[m]["all"]["bad_3px"]) for m in methods) + " | "
                     + " | ".join(_pct(r[m]["all"].get("d1")) for m in methods) + " |")
    return "\n".join(lines) + "\n"


def _score_sgbm_only(config, source, *, name: str, max_pairs: Optional[int],
                     rescale: bool = False) -> dict:
    D = float(config.model.max_disp)
    n = len(source) if max_pairs is None else min(len(source), int(max_pairs))
    acc = metrics.ErrorAccumulator()
    per_pair = []
    for i in range(n):
        s = source[i]
        m = _masks(s, np.inf if rescale else D, name in BOUNDED_SOURCES)
        gt = np.where(m["all"], s["disp"], 0.0)
        sg = baselines.sgbm(s["left"], s["right"],
                            max_disp=sgbm_range(_gt_max(s)) if rescale else int(D))
        acc.update(sg, gt, m)
        per_pair.append(_pair_record(s, 1.0, {"sgbm": sg}, gt, m))
    return {"num_pairs": n, "methods": {"sgbm": acc.summary()}, "per_pair": per_pair,
            "rescaled": bool(rescale)}


def headline(report: dict) -> dict:
    """{method: disparity_errors-style dict} of the pooled all-pixels metrics."""
    return {m: dict(v["pooled"]["all"]) for m, v in report["methods"].items()
            if "all" in v["pooled"]}


def _pct(v):
    return "-" if v is None or not np.isfinite(v) else f"{100 * v:.2f}"


def _num(v):
    return "-" if v is None or not np.isfinite(v) else f"{v:.3f}"


def format_tables(name: str, report: dict) -> str:
    """The paper's tables for one dataset, rows initial / refined / SGBM (and guided, the
    refinement's guided-upsampling cue alone, with model.cond_dini_guided)."""
    lines = [f"### {name} ({report['num_pairs']} pairs, {report['num_steps']} steps)", ""]
    meth = report["methods"]

    def get(m, pool, region, key):
        return meth[m][pool].get(region, {}).get(key)

    regions = next(iter(meth.values()))["pooled"].keys() if meth else []
    lines += ["| method | EPE | bad-1 (%) | bad-2 (%) | bad-3 (%) | D1 (%) | edge EPE | edge bad-3 (%) "
              "| non-edge EPE | non-edge bad-3 (%) |", "|" + "---|" * 10]
    for m in meth:
        lines.append(
            f"| {m} | {_num(get(m, 'pooled', 'all', 'epe'))} | {_pct(get(m, 'pooled', 'all', 'bad_1px'))} "
            f"| {_pct(get(m, 'pooled', 'all', 'bad_2px'))} | {_pct(get(m, 'pooled', 'all', 'bad_3px'))} "
            f"| {_pct(get(m, 'pooled', 'all', 'd1'))} | {_num(get(m, 'pooled', 'edge', 'epe'))} "
            f"| {_pct(get(m, 'pooled', 'edge', 'bad_3px'))} | {_num(get(m, 'pooled', 'non_edge', 'epe'))} "
            f"| {_pct(get(m, 'pooled', 'non_edge', 'bad_3px'))} |")
    lines += ["", "All numbers pooled over the split's pixels (EPE in px)."]
    if "fg" in regions:
        lines += ["", "KITTI 2015 (pooled, as the devkit): D1-bg / D1-fg / D1-all, All and Noc pixels",
                  "", "| method | D1-bg | D1-fg | D1-all | D1-all Noc |", "|---|---|---|---|---|"]
        for m in meth:
            lines.append(f"| {m} | {_pct(get(m, 'pooled', 'bg', 'd1'))} | {_pct(get(m, 'pooled', 'fg', 'd1'))} "
                         f"| {_pct(get(m, 'pooled', 'all', 'd1'))} | {_pct(get(m, 'pooled', 'noc', 'd1'))} |")
    if "noc" in regions:
        lines += ["", "KITTI 2012 style (per-image mean, as the 2012 devkit): Out-2/Out-3 and "
                  "mean error, Noc and All", "",
                  "| method | 2px Noc | 2px All | 3px Noc | 3px All | Avg Noc | Avg All |",
                  "|---|---|---|---|---|---|---|"]
        for m in meth:
            lines.append(
                f"| {m} | {_pct(get(m, 'image_mean', 'noc', 'bad_2px'))} | {_pct(get(m, 'image_mean', 'all', 'bad_2px'))} "
                f"| {_pct(get(m, 'image_mean', 'noc', 'bad_3px'))} | {_pct(get(m, 'image_mean', 'all', 'bad_3px'))} "
                f"| {_num(get(m, 'image_mean', 'noc', 'epe'))} | {_num(get(m, 'image_mean', 'all', 'epe'))} |")
    if "runtime_s" in report:
        rt = report["runtime_s"]
        lines += ["", f"Runtime per pair ({rt['image_size'][0]} x {rt['image_size'][1]}, "
                  f"{rt['device']}, after compilation):", "",
                  "| steps | " + " | ".join(rt["per_pair"]) + " |",
                  "|---|" + "---|" * len(rt["per_pair"]),
                  "| seconds | " + " | ".join(f"{v:.3f}" for v in rt["per_pair"].values()) + " |"]
    return "\n".join(lines) + "\n"
