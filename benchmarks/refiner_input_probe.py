"""Does the refinement keep a better initial map? The same weights refine three initial maps
of a KITTI pair: their own, SGBM's, and the ground truth's.

    python benchmarks/refiner_input_probe.py --weights runs/w_outdoor4 \
        --out benchmarks/results/refiner_input_probe_outdoor4

On KITTI 2012 the road's error is the initial map's (the refinement takes 0.07 px of it
and SGBM is 0.4 px better there). If a finer cost volume gave a better initial map, would the
refinement pass it on? Here the initial map in the refinement's condition (norm(D_ini) and
the start state, its local detail, the guided cue minus it) is replaced by another map, at
the protocol's scale, while C', the image and the pad region around the pair stay the
network's own (the refined map moves with what the pad holds: the network's own map
re-padded by reflection refined KITTI 2012 to 0.987 px instead of 0.866):
  own          the network's initial map (what `evaluate.py --dataset real` scores);
  sgbm         OpenCV SGBM's map of the downscaled pair (holes filled as the baseline does);
  sgbm + 0.5   SGBM's map, 0.5 px too near everywhere: does the refinement undo a shift?
  gt           the sparse ground truth where it exists, the network's own map elsewhere: a
               perfect initial map on every scored pixel.
Each is scored as "initial" (the map given) and "refined" (the sampler's output) against
the ground truth at the pair's size, on every valid pixel. Writes OUT.json and OUT.md.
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


def refine_program(variables, config, num_steps):
    """jit(left, right, d_px) -> refined [B, H, W]: `predict_padded`'s sampler with the
    condition built on the initial map d_px [B, H, W] (px, the padded size) instead of the
    network's own."""
    import jax
    import jax.numpy as jnp

    from stereodiff_jax import inference
    from stereodiff_jax.diffusion import schedule as sched_lib
    from stereodiff_jax.diffusion.sampler import reverse_sample
    from stereodiff_jax.models.regression import (denormalize_disparity, normalize_disparity,
                                                  resize_map)
    from stereodiff_jax.models.stereodiffuer import StereoDiffuer, local_detail

    settings = inference.SamplerSettings.from_config(config, num_steps)
    cfg = settings.model
    if not (cfg.refine_stride == 1 and cfg.cond_image and cfg.cond_dini_detail
            and cfg.cond_dini_guided and cfg.condition == "dini_and_cprime"):
        raise SystemExit("the probe rebuilds the small recipe's condition (C', image, local "
                         "detail, guided cue, norm(D_ini)); this config differs")
    model = StereoDiffuer(cfg)
    key = jax.random.PRNGKey(int(config.diffusion.eval_seed))

    @jax.jit
    def run(left, right, d_px):
        out = model.apply(variables, left, right, train=False)
        cond = out.condition[-1]
        n_c = cfg.cond_channels
        assert cond.shape[-1] == n_c + 3 + len(cfg.detail_radii) + 2, cond.shape
        img = cond[..., n_c:n_c + 3]
        guided = out.guided[-1]
        new = jnp.concatenate([cond[..., :n_c], img,
                               local_detail(d_px, cfg.detail_radii),
                               (guided - d_px)[..., None],
                               normalize_disparity(d_px, cfg.max_disp)[..., None]], axis=-1)
        B, H, W = d_px.shape
        schedule = sched_lib.cosine_schedule(settings.num_timesteps, settings.cosine_s)
        noise = jax.random.normal(inference.sample_keys(key, 1)[0], (1, H, W), jnp.float32)
        noise = jnp.broadcast_to(noise, (B, H, W))
        y_init = inference.start_state(settings, schedule, new, noise)

        def denoise_fn(y, j, c):
            return model.apply(variables, y, j, c, method=StereoDiffuer.denoise)

        clip = (-1.0, 1.0) if settings.clip_y0 else None
        y0 = reverse_sample(denoise_fn, schedule, settings.indices, y_init, new, clip_y0=clip)
        return (denormalize_disparity(resize_map(y0, H, W), cfg.max_disp), out.disp_init[-1],
                cond)

    return run


def probe_pair(sample, variables, config, steps) -> dict:
    import cv2
    import jax.numpy as jnp

    from kitti_probes import score
    from stereodiff_jax import inference
    from stereodiff_jax.data.geometry import unpad
    from stereodiff_jax.evaluation import baselines, scoring

    D = float(config.model.max_disp)
    gt, valid = sample["disp"], sample["valid"].astype(bool) & np.isfinite(sample["disp"])
    H, W = gt.shape
    s = scoring.protocol_scale(sample["gt_max"], D)
    h, w = int(round(H * s)), int(round(W * s))
    sx = w / W
    small = [cv2.resize(np.ascontiguousarray(x), (w, h), interpolation=cv2.INTER_AREA)
             for x in (sample["left"], sample["right"])]
    lp, rp, pad = inference.prepare_pair(small[0], small[1])
    run = refine_program(variables, config, steps)

    base = None  # the network's own padded initial map: its pad region stays in every input

    def padded(d):  # a map at the downscaled size inside the network's own padded map
        p = np.array(base)
        p[0, pad.top:p.shape[1] - pad.bottom, pad.left:p.shape[2] - pad.right] = d
        return jnp.asarray(p)

    def up(x):  # back to the pair's size, in its pixels
        x = np.asarray(unpad(np.asarray(x)[0], pad), np.float32)
        return cv2.resize(x, (W, H), interpolation=cv2.INTER_LINEAR) / np.float32(sx)

    zero = jnp.zeros(lp.shape[:3], jnp.float32)
    t = time.perf_counter()
    _, own_pad, _ = run(jnp.asarray(lp), jnp.asarray(rp), zero)
    base = np.asarray(own_pad, np.float32)
    own = np.asarray(unpad(base[0], pad), np.float32)  # downscaled size, px
    sg = baselines.sgbm(small[0], small[1], scoring.sgbm_range(sample["gt_max"] * s))
    gt_small = cv2.resize(np.where(valid, gt, 0).astype(np.float32), (w, h),
                          interpolation=cv2.INTER_NEAREST) * np.float32(sx)
    v_small = cv2.resize(valid.astype(np.uint8), (w, h), interpolation=cv2.INTER_NEAREST) > 0
    inputs = {"own": own, "sgbm": sg, "sgbm + 0.5": sg + 0.5,
              "gt": np.where(v_small, gt_small, own)}
    rows = {}
    for name, d in inputs.items():
        ref, _, _ = run(jnp.asarray(lp), jnp.asarray(rp), padded(d))
        rows[name] = {"initial": score(up(padded(d)), gt, valid),
                      "refined": score(up(ref), gt, valid)}
        print(f"{sample['id']} {name}: initial {rows[name]['initial']['epe']:.3f} refined "
              f"{rows[name]['refined']['epe']:.3f} ({time.perf_counter() - t:.0f} s)",
              flush=True)
    return {"id": sample["id"], "scale": s, "rows": rows}


def format_md(results, args, seconds) -> str:
    from _common import epe_bias_d1

    lines = [f"# The refinement on other initial maps: `{args.weights}`, {args.steps} steps", "",
             f"`python benchmarks/refiner_input_probe.py --weights {args.weights}` "
             f"({seconds:.0f} s). EPE / bias / D1 on every valid pixel at the pair's size; "
             "the network runs at the protocol's scale.", "",
             "| pair | initial map | given: EPE / bias / D1 | refined: EPE / bias / D1 |",
             "|---|---|---|---|"]
    for r in results:
        for name, row in r["rows"].items():
            lines.append(f"| {r['id']} | {name} | {epe_bias_d1(row['initial'])} | "
                         f"{epe_bias_d1(row['refined'])} |")
    return "\n".join(lines) + "\n"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    from _common import add_pair_probe_arguments, run_pair_probe

    add_pair_probe_arguments(ap, weights="weights/small_outdoor3",
                             pairs="kitti2012_000000,kitti2015_000000",
                             out="benchmarks/results/refiner_input_probe")
    args = ap.parse_args(argv)
    run_pair_probe(args, lambda sample, variables, config: probe_pair(
        sample, variables, config, args.steps), format_md)


if __name__ == "__main__":
    from stereodiff_jax.runtime import configure_cpu

    configure_cpu()
    main()
