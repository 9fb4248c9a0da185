"""Can a refiner learn from a given condition? A probe with the stereo part held fixed.

The stereo part of a weights folder runs once over training-seed crops and held-out crops of
our generator; a small CNN refiner (3 convs, the last zero-initialised: refined = initial at
the start) is then trained on the stored conditions alone, with smooth L1 in pixels, for each
choice of input channels. Because nothing else trains, a refiner that stays at the identity
here cannot blame a moving initial map (issue 7: in the joint runs every refiner stayed at
the identity).

Input codes (letters, combined): c = C' (the layer-normalised cross-attention output),
i = the left image, n = norm(D_ini) (the paper's condition is c + n), q = D_ini / 8 px,
l = D_ini - box5(D_ini) in px, m = D_ini - box_{2r+1}(D_ini) in px for r = 1, 2, 4 (what
`model.cond_dini_detail` adds), w = left - right(x - D_ini), x = the local extremes of D_ini
in px, max_9x9(D_ini) - D_ini and D_ini - min_9x9(D_ini) (the two sides of a discontinuity
that bilinear upsampling from H/4 turns into a ramp; `model.cond_dini_extremes`), X = the same
at r = 2, 4, 8.

    python benchmarks/refiner_probe.py --weights weights/small_synthetic \\
        --inputs cin,cinq,cinl,cinm --out benchmarks/results/refiner_probe_small
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import flax.linen as nn  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import optax  # noqa: E402

from stereodiff_jax import metrics, weights  # noqa: E402
from stereodiff_jax.config_utils import model_config  # noqa: E402
from stereodiff_jax.data.synthetic import SyntheticStereo  # noqa: E402
from stereodiff_jax.models.stereodiffuer import (  # noqa: E402
    StereoDiffuer,
    local_detail,
    local_extremes,
    warp_right,
)

CROP = (128, 256)


def stereo_outputs(variables, config, seed: int, n: int) -> dict:
    """n random crops of our generator (seed) -> conditions, D_ini, gt, images (NumPy)."""
    cfg = model_config(config)
    model = StereoDiffuer(cfg)
    run = jax.jit(lambda l, r: model.apply(variables, l, r, train=False))
    hw = tuple(int(v) for v in config.data.synthetic_hw)
    src = SyntheticStereo(size=n, height=hw[0], width=hw[1], max_disp=float(cfg.max_disp),
                          seed=seed, object_range=tuple(config.data.synthetic_object_range),
                          scale_range=tuple(config.data.synthetic_scale_range))
    rng = np.random.default_rng(seed)
    keep = {"cond": [], "dini": [], "gt": [], "left": [], "right": []}
    for i in range(n):
        s = src[i]
        H, W = s["disp"].shape
        y0 = int(rng.integers(0, H - CROP[0] + 1))
        x0 = int(rng.integers(0, W - CROP[1] + 1))
        crop = lambda a: a[y0:y0 + CROP[0], x0:x0 + CROP[1]]  # noqa: E731
        l = crop(s["left"]).astype(np.float32) / 127.5 - 1.0
        r = crop(s["right"]).astype(np.float32) / 127.5 - 1.0
        o = run(jnp.asarray(l[None]), jnp.asarray(r[None]))
        keep["cond"].append(np.asarray(o.condition[-1, 0]))
        keep["dini"].append(np.asarray(o.disp_init[-1, 0]))
        keep["gt"].append(crop(s["disp"]))
        keep["left"].append(l)
        keep["right"].append(r)
    return {k: np.stack(v) for k, v in keep.items()}


def inputs(d: dict, code: str, cfg) -> jnp.ndarray:
    cond, dini = jnp.asarray(d["cond"]), jnp.asarray(d["dini"])
    cc = cfg.cond_channels if cfg.condition == "dini_and_cprime" else 0
    parts = []
    if "c" in code:
        parts.append(cond[..., :cc])
    if "i" in code:
        if not cfg.cond_image:
            raise ValueError("input code 'i' needs weights trained with model.cond_image")
        parts.append(cond[..., cc:cc + 3])
    if "n" in code:
        parts.append(cond[..., -1:])
    if "q" in code:
        parts.append((dini / 8.0)[..., None])
    if "l" in code:
        parts.append(local_detail(dini, (2,)))
    if "m" in code:
        parts.append(local_detail(dini, (1, 2, 4)))
    if "x" in code:
        parts.append(local_extremes(dini, (4,)))
    if "X" in code:
        parts.append(local_extremes(dini, (2, 4, 8)))
    if "w" in code:
        parts.append(jnp.asarray(d["left"]) - warp_right(jnp.asarray(d["right"]), dini))
    return jnp.concatenate(parts, axis=-1)


class ProbeCNN(nn.Module):
    channels: int = 16

    @nn.compact
    def __call__(self, x):
        h = nn.relu(nn.Conv(self.channels, (3, 3))(x))
        h = nn.relu(nn.Conv(self.channels, (3, 3))(h))
        return nn.Conv(1, (3, 3), kernel_init=nn.initializers.zeros)(h)[..., 0]


def errors(pred, gt, D) -> dict:
    edge, non_edge = metrics.edge_region_masks(gt, max_disp=D)
    e = np.abs(pred - gt)
    return {"all": float(e.mean()), "edge": float(e[edge].mean()),
            "non_edge": float(e[non_edge].mean())}


def probe(train: dict, val: dict, code: str, cfg, *, steps: int, lr: float, batch: int,
          seed: int) -> dict:
    x, d0, g = inputs(train, code, cfg), jnp.asarray(train["dini"]), jnp.asarray(train["gt"])
    xv = inputs(val, code, cfg)
    net = ProbeCNN()
    params = net.init(jax.random.PRNGKey(seed), x[:1])
    opt = optax.adam(optax.warmup_cosine_decay_schedule(0.0, lr, 30, steps, 0.05 * lr))
    ost = opt.init(params)

    def loss(p, xb, db, gb):
        return optax.huber_loss(db + net.apply(p, xb), gb, delta=1.0).mean()

    @jax.jit
    def step(p, s, xb, db, gb):
        grads = jax.grad(loss)(p, xb, db, gb)
        upd, s = opt.update(grads, s, p)
        return optax.apply_updates(p, upd), s

    refine = jax.jit(lambda p, xb, db: db + net.apply(p, xb))
    rng = np.random.default_rng(seed)
    t0 = time.time()
    for _ in range(steps):
        idx = rng.integers(0, x.shape[0], batch)
        params, ost = step(params, ost, x[idx], d0[idx], g[idx])
    D = float(cfg.max_disp)
    out = {"inputs": code, "channels": int(x.shape[-1]), "train_seconds": time.time() - t0}
    for name, data, xx in (("held_out", val, xv), ("train", train, x)):
        n = min(len(data["gt"]), 24)
        ref = np.asarray(refine(params, xx[:n], jnp.asarray(data["dini"][:n])))
        out[name] = {"initial": errors(data["dini"][:n], data["gt"][:n], D),
                     "refined": errors(ref, data["gt"][:n], D)}
    return out


def upsampling_floor(data: dict, D: float) -> dict:
    """Errors of the ground truth sampled at H/4 (every 4th pixel, phase 1) and upsampled back
    bilinearly as the initial map is: what a perfect H/4 estimate would still lose, mostly at
    depth edges, before any refinement."""
    from stereodiff_jax.models.regression import upsample_disparity

    gt = np.asarray(data["gt"])
    H, W = gt.shape[1:]
    up = np.asarray(upsample_disparity(jnp.asarray(gt[:, 1::4, 1::4] / 4.0), H, W))
    return errors(up, gt, D)


def add_probe_args(ap: argparse.ArgumentParser, steps: int, batch: int) -> None:
    """The arguments both probes take (data, budget, output)."""
    ap.add_argument("--weights", default="weights/small_synthetic")
    ap.add_argument("--train_pairs", type=int, default=160)
    ap.add_argument("--val_pairs", type=int, default=24)
    ap.add_argument("--steps", type=int, default=steps)
    ap.add_argument("--batch", type=int, default=batch)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=None, help="path without extension (.json)")


def probe_data(a):
    """(model config, training-seed outputs, held-out outputs) of the weights' stereo part."""
    variables, config = weights.load_weights(a.weights)
    seed = int(config.data.synthetic_seed)
    return (model_config(config), stereo_outputs(variables, config, seed, a.train_pairs),
            stereo_outputs(variables, config, seed + 1, a.val_pairs))


def write_result(a, rows: list, **extra) -> None:
    if not a.out:
        return
    os.makedirs(os.path.dirname(a.out) or ".", exist_ok=True)
    with open(a.out + ".json", "w") as f:
        json.dump({"weights": a.weights, "steps": a.steps, "batch": a.batch, "lr": a.lr,
                   "train_pairs": a.train_pairs, "val_pairs": a.val_pairs, **extra,
                   "rows": rows}, f, indent=1)
    print("wrote", a.out + ".json")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--inputs", default="cin,cinq,cinl,cinm",
                    help="comma-separated input codes (see the module docstring)")
    add_probe_args(ap, steps=600, batch=4)
    a = ap.parse_args(argv)
    cfg, train, val = probe_data(a)
    floor = upsampling_floor(val, float(cfg.max_disp))
    print(f"ground truth through H/4 and bilinear upsampling (held out): EPE {floor['all']:.3f}, "
          f"edge {floor['edge']:.3f}, non-edge {floor['non_edge']:.3f}", flush=True)
    rows = []
    for code in a.inputs.split(","):
        r = probe(train, val, code, cfg, steps=a.steps, lr=a.lr, batch=a.batch, seed=a.seed)
        rows.append(r)
        h, t = r["held_out"], r["train"]
        print(f"{code:6s} ({r['channels']:2d} ch): held-out EPE {h['initial']['all']:.3f} -> "
              f"{h['refined']['all']:.3f}, edge {h['initial']['edge']:.3f} -> "
              f"{h['refined']['edge']:.3f}, non-edge {h['initial']['non_edge']:.3f} -> "
              f"{h['refined']['non_edge']:.3f} | train {t['initial']['all']:.3f} -> "
              f"{t['refined']['all']:.3f}  ({r['train_seconds']:.0f} s)", flush=True)
    write_result(a, rows, crop=CROP, upsampling_floor=floor)

if __name__ == "__main__":
    main()
