"""Held-out data that no config trains on, and the compact scores of a model on it.

Used by the learning curves (benchmarks/learning_curve.py) and the ablation runner
(stereodiff_jax.ablations), so both score a model on exactly the same pairs:
  - `synthetic`: our generator with another seed (synthetic_seed + 1), at the config's
    synthetic frame size;
  - `planes`: the second generator (`stereodiff_jax.data.synthetic_planes`), 240 x 480;
  - `motorcycle`: the real Middlebury 2014 pair that scikit-image ships (741 x 500).
"""

from __future__ import annotations

from typing import Optional

METRICS = ("epe", "bad_3px")
REGIONS = ("all", "edge", "non_edge")


def held_out_sources(config, pairs: int) -> dict:
    from stereodiff_jax.data.datasets import BundledMiddlebury
    from stereodiff_jax.data.synthetic import SyntheticStereo
    from stereodiff_jax.data.synthetic_planes import PlanesStereo

    D = float(config.model.max_disp)
    hw = tuple(int(v) for v in config.data.synthetic_hw)
    return {
        "synthetic": SyntheticStereo(size=pairs, height=hw[0], width=hw[1], max_disp=D,
                                     seed=int(config.data.synthetic_seed) + 1,
                                     object_range=tuple(config.data.synthetic_object_range)),
        "planes": PlanesStereo(size=max(pairs // 2, 1), height=240, width=480, max_disp=D),
        "motorcycle": BundledMiddlebury(),
    }


def summarise(report: dict) -> dict:
    """An `evaluation.evaluate_source` report -> {method: {"<region>_<metric>": value}}
    (pooled over pixels; bad_3px in %)."""
    out = {}
    for method, summ in report["methods"].items():
        pooled = summ["pooled"]
        out[method] = {f"{reg}_{m}": pooled[reg][m] for reg in REGIONS if reg in pooled
                       for m in METRICS}
    return out


def score(variables, config, sources: dict, *, with_sgbm: bool,
          num_steps: Optional[int] = None) -> dict:
    """{source name: summarise(report)}; `variables=None` scores SGBM alone."""
    from stereodiff_jax import evaluation

    res = {}
    for name, src in sources.items():
        rep = evaluation.evaluate_source(variables, config, src, name=name,
                                         num_steps=num_steps, num_figures=0,
                                         with_sgbm=with_sgbm)
        res[name] = summarise(rep)
    return res
