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

from stereodiff_jax import baselines, inference, metrics, viz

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
                    uncertainty_samples: int = 0) -> dict:
    """Scores `source` and returns {"methods": {method: summary}, "runtime_s", "num_pairs",
    "gt_beyond_max_disp_fraction", "ndisp_above_max_disp"}.

    Each summary is `ErrorAccumulator.summary()`: pooled and image_mean, per region.
    With `variables=None` only SGBM is scored (a reference computed once).
    progress: a progress bar over the pairs (stderr).
    uncertainty_samples: K > 0 runs K samplers per pair (`predict(num_samples=K)`; the
      refined row is then their mean) and adds "uncertainty": the sparsification / AUSE /
      Spearman summary (`uncertainty.UncertaintyAccumulator`) of three maps: the seed
      spread, 1 - confidence and abs(refined - initial), against the refined map's error.
    """
    if variables is None:
        if not with_sgbm:
            raise ValueError("variables=None scores SGBM only; with_sgbm must be True")
        return _score_sgbm_only(config, source, name=name, max_pairs=max_pairs)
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
        from stereodiff_jax.uncertainty import UncertaintyAccumulator

        unc = UncertaintyAccumulator()
    pairs = range(n)
    if progress:
        from tqdm import tqdm

        pairs = tqdm(pairs, desc=f"evaluate {name}", unit="pair", dynamic_ncols=True)
    for i in pairs:
        s = source[i]
        range_check.update(s)
        pred = inference.predict(variables, s["left"], s["right"], config=config,
                                 num_steps=steps, key=key, pad_fill=pad_fill,
                                 num_samples=max(K, 1), with_guided="guided" in accs)
        sg = baselines.sgbm(s["left"], s["right"], max_disp=int(D)) if with_sgbm else None
        if "disp" in s:
            m = _masks(s, D, bounded)
            gt = np.where(m["all"], s["disp"], 0.0)
            accs["initial"].update(pred.initial, gt, m)
            accs["refined"].update(pred.refined, gt, m)
            if "guided" in accs:
                accs["guided"].update(pred.guided, gt, m)
            if unc is not None:
                unc.update(uncertainty_maps(pred), np.abs(pred.refined - gt), m["all"])
            if with_sgbm:
                accs["sgbm"].update(sg, gt, m)
        if out_dir and i < num_figures:
            from stereodiff_jax.data.io import write_image

            write_image(os.path.join(out_dir, f"{name}_{i:03d}.png"), figure(s, pred, sg, D))
    report = {"num_pairs": n, "num_steps": steps,
              "methods": {m: a.summary() for m, a in accs.items()},
              **range_check.finish()}
    if unc is not None:
        report["uncertainty"] = unc.summary()
        report["uncertainty_samples"] = K
    if runtime_steps and n:
        s = source[0]
        rt = {}
        for k in runtime_steps:
            inference.predict(variables, s["left"], s["right"], config=config, num_steps=k)
            t = time.perf_counter()
            reps = 2
            for _ in range(reps):
                inference.predict(variables, s["left"], s["right"], config=config, num_steps=k)
            rt[str(k)] = (time.perf_counter() - t) / reps
        report["runtime_s"] = {"per_pair": rt, "image_size": list(s["left"].shape[:2]),
                               "device": str(jax.devices()[0].device_kind)}
    return report


def _score_sgbm_only(config, source, *, name: str, max_pairs: Optional[int]) -> dict:
    D = float(config.model.max_disp)
    n = len(source) if max_pairs is None else min(len(source), int(max_pairs))
    acc = metrics.ErrorAccumulator()
    for i in range(n):
        s = source[i]
        m = _masks(s, D, name in BOUNDED_SOURCES)
        acc.update(baselines.sgbm(s["left"], s["right"], max_disp=int(D)),
                   np.where(m["all"], s["disp"], 0.0), m)
    return {"num_pairs": n, "methods": {"sgbm": acc.summary()}}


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
