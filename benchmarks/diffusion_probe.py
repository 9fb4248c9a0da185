"""What should the training step noise? The diffusion U-Net trained on a frozen stereo part.

Same data as `refiner_probe.py` (the stereo part of a weights folder run once over
training-seed and held-out crops of our generator). The conditions get the initial map's
local detail (`model.cond_dini_detail`), and a fresh U-Net of the weights' config learns
y0_hat = norm(D_ini) + U(y^[j], j, cond) with smooth L1 in pixels, for each way of forming
the training input y^[j]:

  target   q_sample(norm(gt), j, eps), j uniform in [0, T) (the paper's forward process);
  initial  q_sample(norm(D_ini), j, eps), j uniform (`diffusion.train_noised = "initial"`);
  chain    as `target`, but half of the examples sit at a sampler index and take the
           state the reverse chain itself reaches there from the "dini" start (no gradient;
           `diffusion.train_sampler_chain`).
  perturbed q_sample(norm(P(gt)), j, eps), j uniform, P a random structured degradation of the
           ground truth (`perturbation.perturb_disparity`: the x4 upsampling ramp, a sideways
           shift of the edges, a smooth offset; `diffusion.train_noised = "perturbed"`);
  perturbed_mix  as `perturbed` for half of the examples and `initial` for the others;
  unroll   the sampler's whole chain from the "dini" start (800, 355, 88, 0) with the gradient
           through every step, a smooth-L1 term on each step's y0_hat weighted 0.8^(3 - t)
           (t = 0 first), as RAFT trains its updates; 4 U-Net calls per example;
  selfcond as `initial`, and the U-Net also sees its previous estimate E (self-conditioning,
           Chen et al. 2022, "Analog Bits"): E - D_ini in px and the photometric error
           left - right(x - E), so that a later step can check the earlier one against the
           images. E = D_ini on a first pass; in training, half of the examples take E from a
           first pass of the same (y, j) without gradient; in the sampler, E is the previous
           step's y0_hat.

Each is scored on the held-out crops: 1 step (index 800), 2 steps (800, 0) and 4 steps
(800, 355, 88, 0) of the deterministic sampler from the "dini" start, and teacher-forced at
each index (y^[j] noised from the ground truth: how much the U-Net reads the target out of y).

`--extremes 0,1` runs each mode without and with the initial map's local extremes
(`model.cond_dini_extremes`) in the condition.

    python benchmarks/diffusion_probe.py --weights weights/small_synthetic \\
        --modes target,initial --out benchmarks/results/diffusion_probe_small
"""

from __future__ import annotations

import argparse
import functools
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import optax  # noqa: E402

from benchmarks.refiner_probe import add_probe_args, errors, probe_data, write_result  # noqa: E402
from stereodiff_jax import schedule as sched_lib  # noqa: E402
from stereodiff_jax.perturbation import perturb_disparity  # noqa: E402
from stereodiff_jax.models.stereodiffuer import local_detail, local_extremes, warp_right  # noqa: E402
from stereodiff_jax.models.unet import ConditionalUNet  # noqa: E402
from stereodiff_jax.sampler import reverse_sample  # noqa: E402

INDICES = (0, 88, 355, 800)
MODES = ("target", "initial", "chain", "selfcond", "perturbed", "perturbed_mix", "unroll")


def with_detail(d: dict, cfg, extremes: bool = False) -> jnp.ndarray:
    """The stored condition with the initial map's local detail (unless the weights' config
    already has it) and, with `extremes`, its local extremes (`model.cond_dini_extremes`),
    before norm(D_ini), the last channel."""
    c, dini = jnp.asarray(d["cond"]), jnp.asarray(d["dini"])
    extra = [] if cfg.cond_dini_detail else [local_detail(dini, cfg.detail_radii)]
    if extremes and not cfg.cond_dini_extremes:
        extra.append(local_extremes(dini, cfg.extreme_radii))
    return jnp.concatenate([c[..., :-1]] + extra + [c[..., -1:]], axis=-1)


def self_cond(c, right, left, est, D):
    """The condition plus the previous estimate's channels (before norm(D_ini), the last):
    est - D_ini in px and left - right(x - est)."""
    dini = (c[..., -1] + 1.0) * D / 2.0
    extra = jnp.concatenate([(est - dini)[..., None], left - warp_right(right, est)], axis=-1)
    return jnp.concatenate([c[..., :-1], extra, c[..., -1:]], axis=-1)


def probe(train, val, mode, cfg, *, steps, lr, batch, seed, extremes=False,
          perturb=None) -> dict:
    perturb = dict(perturb or {})
    D = float(cfg.max_disp)
    norm = lambda d: 2.0 * d / D - 1.0  # noqa: E731
    denorm = lambda y: (y + 1.0) * D / 2.0  # noqa: E731
    sch = sched_lib.cosine_schedule(1000, 0.008)
    c_tr, g_tr = with_detail(train, cfg, extremes), jnp.asarray(train["gt"])
    c_va, g_va = with_detail(val, cfg, extremes), np.asarray(val["gt"])
    sc = mode == "selfcond"
    # Images for the self-conditioning warp (indexed with the conditions).
    im_tr = jnp.asarray(np.stack([train["left"], train["right"]], 1))
    im_va = jnp.asarray(np.stack([val["left"], val["right"]], 1))
    net = ConditionalUNet(cfg.unet_base, cfg.unet_mults, cfg.unet_res_blocks, cfg.unet_groups,
                          cfg.time_dim, cfg.time_hidden)
    h, w = c_tr.shape[1:3]
    c0 = c_tr[:1]
    if sc:
        c0 = self_cond(c0, im_tr[:1, 1], im_tr[:1, 0], denorm(c0[..., -1]), D)
    params = net.init(jax.random.PRNGKey(seed), jnp.zeros((1, h, w)), jnp.zeros((1,), jnp.int32),
                      c0)
    opt = optax.adam(optax.warmup_cosine_decay_schedule(0.0, lr, 30, steps, 0.05 * lr))
    ost = opt.init(params)
    _denoise = lambda p, y, j, c: c[..., -1] + net.apply(p, y, j, c)  # noqa: E731

    def denoise(p, y, j, c, im=None, est=None):
        """y0_hat; for selfcond, `est` (px) is the previous estimate (None: D_ini)."""
        if not sc:
            return _denoise(p, y, j, c)
        est = denorm(c[..., -1]) if est is None else est
        return _denoise(p, y, j, self_cond(c, im[:, 1], im[:, 0], est, D))
    a = lambda t: sch.sqrt_alpha_bar[t][:, None, None]  # noqa: E731
    b = lambda t: sch.sqrt_one_minus_alpha_bar[t][:, None, None]  # noqa: E731

    def loss(p, c, gt, im, key):
        k1, k2, k3 = jax.random.split(key, 3)
        n = gt.shape[0]
        j = jax.random.randint(k1, (n,), 0, 1000)
        eps = jax.random.normal(k2, gt.shape)
        src = c[..., -1] if mode in ("initial", "selfcond") else norm(gt)
        if mode.startswith("perturbed"):
            pert = jnp.clip(perturb_disparity(jax.random.fold_in(k3, 2), gt, **perturb), 0.0, D)
            src = norm(pert)
            if mode == "perturbed_mix":
                on = jax.random.uniform(jax.random.fold_in(k3, 3), (n,)) < 0.5
                src = jnp.where(on[:, None, None], c[..., -1], src)
        y = sched_lib.q_sample(sch, src, j, eps)
        if sc:
            first = jax.lax.stop_gradient(denorm(jnp.clip(denoise(p, y, j, c, im), -1.0, 1.0)))
            on = jax.random.uniform(k3, (n,)) < 0.5
            est = jnp.where(on[:, None, None], first, denorm(c[..., -1]))
            return optax.huber_loss(denorm(denoise(p, y, j, c, im, est)), gt, delta=1.0).mean()
        if mode == "unroll":
            desc = INDICES[::-1]
            yy = sched_lib.q_sample(sch, c[..., -1], jnp.full((n,), desc[0]), eps)
            total, wsum = 0.0, 0.0
            for t, (jc, jn) in enumerate(zip(desc, desc[1:] + desc[-1:])):
                jc_, jn_ = jnp.full((n,), jc), jnp.full((n,), jn)
                y0p = denoise(p, yy, jc_, c)
                wt = 0.8 ** (len(desc) - 1 - t)
                total = total + wt * optax.huber_loss(denorm(y0p), gt, delta=1.0).mean()
                wsum += wt
                y0c = jnp.clip(y0p, -1.0, 1.0)
                yy = a(jn_) * y0c + b(jn_) * (yy - a(jc_) * y0c) / b(jc_)
            return total / wsum
        if mode == "chain":
            pos = jax.random.randint(k3, (n,), 0, len(INDICES))
            on = jax.random.uniform(jax.random.fold_in(k3, 1), (n,)) < 0.5
            frozen = jax.lax.stop_gradient(p)
            desc = INDICES[::-1]
            yy = sched_lib.q_sample(sch, c[..., -1], jnp.full((n,), desc[0]), eps)
            states = [yy]
            for jc, jn in zip(desc[:-1], desc[1:]):
                jc_, jn_ = jnp.full((n,), jc), jnp.full((n,), jn)
                y0p = jnp.clip(jax.lax.stop_gradient(denoise(frozen, yy, jc_, c)), -1.0, 1.0)
                yy = a(jn_) * y0p + b(jn_) * (yy - a(jc_) * y0p) / b(jc_)
                states.append(yy)
            states = jnp.stack(states)
            at = jnp.take_along_axis(states, (len(INDICES) - 1 - pos)[None, :, None, None],
                                     axis=0)[0]
            y = jnp.where(on[:, None, None], at, y)
            j = jnp.where(on, jnp.asarray(INDICES)[pos], j)
        return optax.huber_loss(denorm(denoise(p, y, j, c)), gt, delta=1.0).mean()

    @jax.jit
    def step(p, s, c, gt, im, key):
        grads = jax.grad(loss)(p, c, gt, im, key)
        upd, s = opt.update(grads, s, p)
        return optax.apply_updates(p, upd), s

    rng = np.random.default_rng(seed)
    key = jax.random.PRNGKey(seed + 1)
    t0 = time.time()
    for _ in range(steps):
        idx = rng.integers(0, c_tr.shape[0], batch)
        key, k = jax.random.split(key)
        params, ost = step(params, ost, c_tr[idx], g_tr[idx], im_tr[idx], k)
    seconds = time.time() - t0

    @functools.partial(jax.jit, static_argnums=3)
    def sample(p, c, im, indices):
        n = c.shape[0]
        noise = jax.random.normal(jax.random.PRNGKey(7), c.shape[:-1])
        y = sched_lib.q_sample(sch, c[..., -1], jnp.full((n,), max(indices)), noise)
        if not sc:
            return denorm(reverse_sample(lambda y_, j_, c_: denoise(p, y_, j_, c_), sch,
                                         indices, y, c, clip_y0=(-1.0, 1.0)))
        # The same deterministic steps as reverse_sample, carrying the previous y0_hat.
        desc, est = sorted(indices)[::-1], None
        for jc, jn in zip(desc, desc[1:] + desc[-1:]):
            jc_, jn_ = jnp.full((n,), jc), jnp.full((n,), jn)
            y0 = jnp.clip(denoise(p, y, jc_, c, im, est), -1.0, 1.0)
            y = a(jn_) * y0 + b(jn_) * (y - a(jc_) * y0) / b(jc_)
            est = denorm(y0)
        return est

    out = {"mode": mode, "extremes": bool(extremes), "train_seconds": seconds,
           **({"perturb": perturb} if mode.startswith("perturbed") else {}),
           "initial": errors(np.asarray(val["dini"]), g_va, D),
           "1_step": errors(np.asarray(sample(params, c_va, im_va, (800,))), g_va, D),
           "2_steps": errors(np.asarray(sample(params, c_va, im_va, (0, 800))), g_va, D),
           "4_steps": errors(np.asarray(sample(params, c_va, im_va, INDICES)), g_va, D),
           "teacher_forced": {}}
    n = g_va.shape[0]
    for jj in INDICES:
        jv = jnp.full((n,), jj)
        y = sched_lib.q_sample(sch, norm(jnp.asarray(g_va)), jv,
                               jax.random.normal(jax.random.PRNGKey(3), g_va.shape))
        out["teacher_forced"][str(jj)] = errors(
            np.asarray(denorm(denoise(params, y, jv, c_va, im_va))), g_va, D)
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--modes", default=",".join(MODES))
    ap.add_argument("--extremes", default="0",
                    help="comma-separated 0/1 per run: add the initial map's local extremes "
                         "(model.cond_dini_extremes) to the condition; each mode runs for each")
    ap.add_argument("--perturb", default="1.0,2,2.0",
                    help="ramp_max,shift_px,offset_px of the perturbed modes")
    add_probe_args(ap, steps=400, batch=2)
    a = ap.parse_args(argv)
    modes = a.modes.split(",")
    bad = [m for m in modes if m not in MODES]
    if bad:
        raise SystemExit(f"--modes: unknown {bad}; choose from {MODES}")
    cfg, train, val = probe_data(a)
    rows = []
    for mode, ex in [(m, e) for m in modes for e in a.extremes.split(",")]:
        rm, sp, op = a.perturb.split(",")
        r = probe(train, val, mode, cfg, steps=a.steps, lr=a.lr, batch=a.batch, seed=a.seed,
                  extremes=ex == "1",
                  perturb=dict(ramp_max=float(rm), shift_px=int(sp), offset_px=float(op)))
        rows.append(r)
        fmt = lambda e: f"{e['all']:.3f} (edge {e['edge']:.3f}, non-edge {e['non_edge']:.3f})"  # noqa: E731
        tf = " ".join(f"{j}: {e['all']:.3f}" for j, e in r["teacher_forced"].items())
        print(f"{mode:8s}{' +ext' if ex == '1' else ''} initial {fmt(r['initial'])} | 1 step {fmt(r['1_step'])} | 2 steps "
              f"{fmt(r['2_steps'])} | 4 steps {fmt(r['4_steps'])} | teacher-forced {tf}  "
              f"({r['train_seconds']:.0f} s)",
              flush=True)
    write_result(a, rows)

if __name__ == "__main__":
    main()
