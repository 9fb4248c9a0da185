"""Held-out data that no config trains on, and the compact scores of a model on it.

Used by the learning curves (benchmarks/learning_curve.py) and the ablation runner
(stereodiff_jax.cli.ablations), so both score a model on exactly the same pairs:
  - `synthetic`: our generator with another seed (synthetic_seed + 1), at the config's
    synthetic frame size;
  - `planes`: the second generator (`stereodiff_jax.data.synthetic_planes`), 240 x 480;
  - `motorcycle`: the real Middlebury 2014 pair that scikit-image ships (741 x 500);
  - `real`: the real evaluation set (20 pairs, `datasets.RealPairs`), when its folder
    exists: `REAL_ROOT` (../shared/data/real beside the repository, or the
    STEREODIFF_REAL_ROOT variable), scored with the rescaling protocol and reported as
    means over pairs;
  - `outdoor` (only when asked for, `with_outdoor`): driving-like scenes of the natural
    generator's "outdoor" family (a road ramping over the range to a horizon, things on it)
    with a seed no config trains or validates on (synthetic_seed + OUTDOOR_SEED_OFFSET), at
    a KITTI-like aspect (OUTDOOR_HW): where two real KITTI pairs are too few to tell two
    models apart;
  - `outdoor_specular` (with `outdoor`): the same scenes with specular highlights
    (`natural.specular_highlights`, every scene; each is its `outdoor` scene plus the
    spots): how far a model follows a highlight's own disparity.
"""

from __future__ import annotations

import os
from typing import Optional

REAL_ROOT = os.environ.get("STEREODIFF_REAL_ROOT") or os.path.join(
    os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))), "..", "shared", "data", "real")
RESCALED = ("real",)
OUTDOOR_SEED_OFFSET = 101  # training uses synthetic_seed, validation synthetic_seed + 1
OUTDOOR_HW = (192, 640)  # sources scored with the rescaling protocol, as means over pairs

METRICS = ("epe", "bad_3px", "d1")
REGIONS = ("all", "edge", "non_edge")


def held_out_sources(config, pairs: int, with_real: bool = False,
                     with_outdoor: bool = False) -> dict:
    """{name: source}; `with_real` adds "real" when its folder exists, `with_outdoor` adds
    "outdoor" and "outdoor_specular" (`pairs` scenes each)."""
    from stereodiff_jax.data.datasets import BundledMiddlebury
    from stereodiff_jax.data.synthetic import SyntheticStereo
    from stereodiff_jax.data.synthetic_planes import PlanesStereo

    D = float(config.model.max_disp)
    hw = tuple(int(v) for v in config.data.synthetic_hw)
    out = {
        "synthetic": SyntheticStereo(size=pairs, height=hw[0], width=hw[1], max_disp=D,
                                     seed=int(config.data.synthetic_seed) + 1,
                                     object_range=tuple(config.data.synthetic_object_range)),
        "planes": PlanesStereo(size=max(pairs // 2, 1), height=240, width=480, max_disp=D),
        "motorcycle": BundledMiddlebury(),
    }
    if with_real and os.path.isdir(REAL_ROOT):
        from stereodiff_jax.data.datasets import RealPairs

        out["real"] = RealPairs(REAL_ROOT)
    if with_outdoor:
        import dataclasses

        from stereodiff_jax.data.natural import NaturalStereo, SceneSettings

        out["outdoor"] = NaturalStereo(
            size=pairs, height=OUTDOOR_HW[0], width=OUTDOOR_HW[1], max_disp=D,
            seed=int(config.data.synthetic_seed) + OUTDOOR_SEED_OFFSET,
            settings=SceneSettings(family="outdoor",
                                   max_disp_range=tuple(config.data.get(
                                       "natural_max_disp_range", (0.3, 0.95)))))
        out["outdoor_specular"] = dataclasses.replace(
            out["outdoor"], settings=dataclasses.replace(out["outdoor"].settings, specular=1.0))
    return out


def summarise(report: dict, pool: str = "pooled") -> dict:
    """An `evaluation.evaluate_source` report -> {method: {"<region>_<metric>": value}}
    (pool "pooled": over pixels; "image_mean": means over pairs; bad_3px a fraction)."""
    out = {}
    for method, summ in report["methods"].items():
        pooled = summ[pool]
        out[method] = {f"{reg}_{m}": pooled[reg][m] for reg in REGIONS if reg in pooled
                       for m in METRICS}
    return out


def score(variables, config, sources: dict, *, with_sgbm: bool,
          num_steps: Optional[int] = None) -> dict:
    """{source name: summarise(report)}; `variables=None` scores SGBM alone."""
    from stereodiff_jax.evaluation import scoring as evaluation

    res = {}
    for name, src in sources.items():
        rescale = name in RESCALED
        rep = evaluation.evaluate_source(variables, config, src, name=name,
                                         num_steps=num_steps, num_figures=0,
                                         with_sgbm=with_sgbm, rescale=rescale)
        res[name] = summarise(rep, "image_mean" if rescale else "pooled")
        if rescale and with_sgbm and variables is not None:
            res[name]["beats_sgbm"] = evaluation.real_summary(rep)["all"]["beats_sgbm"]
    return res
