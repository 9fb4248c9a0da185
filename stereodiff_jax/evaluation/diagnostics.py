"""Does the refinement listen? Diagnostics of the diffusion U-Net on held-out pairs.

For each pair (padded to a multiple of 64 as `predict` pads), one compiled program computes:

- the sampler's own trajectory: the y0_hat of every evaluation (largest index first), scored
  as EPE against the ground truth, so a user sees whether later steps improve the map;
- teacher-forced EPE at fixed indices j: y^[j] = q_sample(norm(gt), j, eps), the prediction
  f(y^[j], j, x) scored, the quantity training optimises at that j;
- sensitivity to y at each of those j: mean |f(norm(gt), j, x) - f(0, j, x)| in px, i.e.
  how far the output moves when the input goes from zeros to the ground truth (about 0
  means the U-Net ignores its noisy input);
- dependence on the condition's features at the largest index: mean |f(y, j, x) -
  f(y, j, x with C' zeroed)| in px (about 0 means C' is ignored);
- refined - initial EPE on all, edge and non-edge pixels (positive = refinement helps).

Everything is pooled over the valid pixels (0 < gt < D) of all pairs.
"""

from __future__ import annotations

import functools
from typing import Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from stereodiff_jax.evaluation import metrics
from stereodiff_jax.diffusion import schedule as sched_lib
from stereodiff_jax.data.geometry import pad_to_multiple, unpad
from stereodiff_jax.inference import SamplerSettings, prepare_pair, start_state
from stereodiff_jax.models.regression import denormalize_disparity, normalize_disparity, resize_map
from stereodiff_jax.models.stereodiffuer import SIZE_MULTIPLE, StereoDiffuer
from stereodiff_jax.diffusion.sampler import reverse_sample

TEACHER_FORCED_INDICES = (0, 88, 355, 800)


@functools.partial(jax.jit, static_argnames=("settings", "tf_indices"))
def _diagnose_core(variables, left, right, gt, key, *, settings: SamplerSettings,
                   tf_indices: tuple):
    cfg = settings.model
    model = StereoDiffuer(cfg)
    out = model.apply(variables, left, right, train=False)
    B, H, W, _ = left.shape
    cond = out.condition[-1]
    hr, wr = cond.shape[1], cond.shape[2]
    schedule = sched_lib.cosine_schedule(settings.num_timesteps, settings.cosine_s)
    noise = jax.random.normal(key, (B, hr, wr), jnp.float32)

    def den(y, j, c=cond):
        jv = jnp.full((B,), j, jnp.int32)
        return model.apply(variables, y, jv, c, method=StereoDiffuer.denoise)

    def px(y):  # [N, hr, wr] in the diffusion's space -> [N, H, W] pixels
        return denormalize_disparity(resize_map(y, H, W), cfg.max_disp)

    clip = (-1.0, 1.0) if settings.clip_y0 else None
    y_init = start_state(settings, schedule, cond, noise)
    final, traj = reverse_sample(lambda y, jv, c: model.apply(
        variables, y, jv, c, method=StereoDiffuer.denoise), schedule, settings.indices, y_init,
        cond, clip_y0=clip, return_all=True)
    gt_n = resize_map(normalize_disparity(jnp.clip(gt, 0.0, cfg.max_disp), cfg.max_disp), hr, wr)
    # The probes' 3 x len(tf_indices) + 2 U-Net calls run as ONE batch (a network traced
    # once instead of once per call: a fraction of the compile): per j, y^[j] teacher-forced,
    # norm(gt) and zeros; then the noise at j_max with C and with C' zeroed.
    jmax = max(settings.indices)
    no_cprime = cond.at[..., :-1].set(0.0)
    ys, js, cs = [], [], []
    for j in tf_indices:
        y_j = sched_lib.q_sample(schedule, gt_n, jnp.full((B,), j, jnp.int32), noise)
        ys += [y_j, gt_n, jnp.zeros_like(gt_n)]
        js += [j] * 3
        cs += [cond] * 3
    ys += [noise, noise]
    js += [jmax, jmax]
    cs += [cond, no_cprime]
    jv = jnp.concatenate([jnp.full((B,), j, jnp.int32) for j in js])
    probe = px(model.apply(variables, jnp.concatenate(ys), jv, jnp.concatenate(cs),
                           method=StereoDiffuer.denoise)).reshape((len(ys), B, H, W))
    tf = [probe[3 * t] for t in range(len(tf_indices))]
    sens = [jnp.abs(probe[3 * t + 1] - probe[3 * t + 2]) for t in range(len(tf_indices))]
    dep_c = jnp.abs(probe[-2] - probe[-1])
    return {
        "initial": out.disp_init[-1],
        "refined": px(final),
        "trajectory": jnp.stack([px(t) for t in traj]),  # [n, B, H, W]
        "teacher_forced": jnp.stack(tf),  # [len(tf_indices), B, H, W]
        "sensitivity_y": jnp.stack(sens),
        "dependence_cprime": dep_c,
    }


class _Sums:
    def __init__(self):
        self.s, self.n = {}, {}

    def add(self, key, values, mask):
        self.s[key] = self.s.get(key, 0.0) + float(np.sum(values[mask], dtype=np.float64))
        self.n[key] = self.n.get(key, 0) + int(mask.sum())

    def mean(self, key):
        return self.s[key] / max(self.n[key], 1)


def diagnose(variables, config, source, *, max_pairs: Optional[int] = None,
             num_steps: Optional[int] = None,
             tf_indices: Sequence[int] = TEACHER_FORCED_INDICES, seed: Optional[int] = None) -> dict:
    """Runs the diagnostics over the first `max_pairs` pairs of `source` (with ground truth).

    Returns a JSON-able dict: {"indices", "trajectory_epe": [{index, epe}],
    "teacher_forced_epe": [{index, epe}], "sensitivity_y_px": [{index, px}],
    "dependence_cprime_px", "gain": {region: initial - refined EPE}, "epe": {method: {region}}}.
    """
    if str(config.model.get("refinement", "diffusion")) != "diffusion":
        raise ValueError(f"the refinement diagnostics are for the diffusion refinement; this "
                         f"config's model.refinement is {config.model.refinement!r}")
    steps = int(num_steps or config.diffusion.num_steps)
    settings = SamplerSettings.from_config(config, steps)
    D = float(config.model.max_disp)
    key = jax.random.PRNGKey(int(config.diffusion.eval_seed if seed is None else seed))
    tf_indices = tuple(int(j) for j in tf_indices)
    n = len(source) if max_pairs is None else min(len(source), int(max_pairs))
    desc = sorted(settings.indices, reverse=True)
    sums = _Sums()
    for i in range(n):
        s = source[i]
        lp, rp, pad = prepare_pair(s["left"], s["right"])
        gt = np.where(np.isfinite(s["disp"]), s["disp"], 0.0).astype(np.float32)
        gtp, _ = pad_to_multiple(gt, SIZE_MULTIPLE)
        r = jax.device_get(_diagnose_core(variables, jnp.asarray(lp), jnp.asarray(rp),
                                          jnp.asarray(gtp[None]), key, settings=settings,
                                          tf_indices=tf_indices))
        valid = s["valid"].astype(bool) & (gt > 0) & (gt < D)
        regions = metrics.region_masks(np.where(valid, gt, 0.0), valid, max_disp=D)
        crop = lambda a: unpad(np.asarray(a)[0], pad)  # noqa: E731
        for method in ("initial", "refined"):
            err = np.abs(crop(r[method]) - gt)
            for reg in ("all", "edge", "non_edge"):
                sums.add((method, reg), err, regions[reg])
        for t, j in enumerate(desc):
            sums.add(("traj", j), np.abs(crop(r["trajectory"][t]) - gt), valid)
        for t, j in enumerate(tf_indices):
            sums.add(("tf", j), np.abs(crop(r["teacher_forced"][t]) - gt), valid)
            sums.add(("sens", j), crop(r["sensitivity_y"][t]), valid)
        sums.add("dep_c", crop(r["dependence_cprime"]), valid)
    epe = {m: {reg: sums.mean((m, reg)) for reg in ("all", "edge", "non_edge")}
           for m in ("initial", "refined")}
    return {
        "num_pairs": n,
        "indices": desc,
        "trajectory_epe": [{"index": j, "epe": sums.mean(("traj", j))} for j in desc],
        "teacher_forced_epe": [{"index": j, "epe": sums.mean(("tf", j))} for j in tf_indices],
        "sensitivity_y_px": [{"index": j, "px": sums.mean(("sens", j))} for j in tf_indices],
        "dependence_cprime_px": sums.mean("dep_c"),
        "epe": epe,
        "gain": {reg: epe["initial"][reg] - epe["refined"][reg] for reg in ("all", "edge", "non_edge")},
    }


def format_diagnostics(name: str, d: dict) -> str:
    """Markdown tables of `diagnose`'s result."""
    lines = [f"### Refinement diagnostics: {name} ({d['num_pairs']} pairs)", "",
             "| sampler evaluation at index | " + " | ".join(str(j) for j in d["indices"]) + " |",
             "|---|" + "---|" * len(d["indices"]),
             "| EPE of y0_hat (px) | " + " | ".join(f"{t['epe']:.3f}" for t in d["trajectory_epe"])
             + " |", "",
             "| fixed index j | " + " | ".join(str(t["index"]) for t in d["teacher_forced_epe"]) + " |",
             "|---|" + "---|" * len(d["teacher_forced_epe"]),
             "| teacher-forced EPE (px) | "
             + " | ".join(f"{t['epe']:.3f}" for t in d["teacher_forced_epe"]) + " |",
             "| sensitivity to y: mean abs(f(gt) - f(0)) (px) | "
             + " | ".join(f"{t['px']:.3g}" for t in d["sensitivity_y_px"]) + " |", "",
             f"Dependence on C' at index {d['indices'][0]} (C' zeroed): "
             f"{d['dependence_cprime_px']:.3g} px mean change.", "",
             "| region | initial EPE | refined EPE | gain (initial - refined) |",
             "|---|---|---|---|"]
    for reg in ("all", "edge", "non_edge"):
        lines.append(f"| {reg} | {d['epe']['initial'][reg]:.3f} | {d['epe']['refined'][reg]:.3f} "
                     f"| {d['gain'][reg]:+.3f} |")
    return "\n".join(lines) + "\n"
