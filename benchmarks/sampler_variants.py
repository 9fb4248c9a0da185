"""Inference-only sampler variants of one checkpoint on synthetic pairs (issue 7 diagnostics).

    python benchmarks/sampler_variants.py CHECKPOINT [PAIRS] [SEED]

SEED defaults to the held-out seed (data.synthetic_seed + 1); pass the training seed to score
frames of the training distribution. Prints the mean per-pair EPE (padded 160 x 320 frames)
of the initial map and of: n reverse steps from the usual start noise, from a noise-free
start (noise scaled by 0), and the mean of K start noises.
"""
import os
sys_path_root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
import sys, functools, numpy as np, jax, jax.numpy as jnp
sys.path.insert(0, sys_path_root)
from stereodiff_jax.checkpoint import restore_variables
from stereodiff_jax import inference, schedule as sched_lib
from stereodiff_jax.data.synthetic import SyntheticStereo
from stereodiff_jax.geometry import unpad
from stereodiff_jax.models.stereodiffuer import StereoDiffuer, disparity_from_target, initial_target
from stereodiff_jax.models.regression import resize_map
from stereodiff_jax.sampler import reverse_sample
variables, config = restore_variables(sys.argv[1])
npairs = int(sys.argv[2]) if len(sys.argv) > 2 else 4
cfg_m = inference.model_config(config)
src = SyntheticStereo(size=npairs, height=160, width=320, max_disp=64, seed=int(sys.argv[3]) if len(sys.argv) > 3 else int(config.data.synthetic_seed)+1,
                      object_range=tuple(config.data.synthetic_object_range))

@functools.partial(jax.jit, static_argnames=("n", "noise_scale", "K"))
def run(v, l, r, key, n, noise_scale, K):
    model = StereoDiffuer(cfg_m)
    out = model.apply(v, l, r)
    cond = out.condition[-1]
    B, H, W, _ = l.shape
    sch = sched_lib.cosine_schedule(1000, 0.008)
    idx = sched_lib.sampling_indices(n, 1000, single_step="start")
    maps = []
    for k in range(K):
        noise = jax.random.normal(jax.random.fold_in(key, k), cond.shape[:-1]) * noise_scale
        j0 = jnp.full((B,), max(idx), jnp.int32)
        y = sched_lib.q_sample(sch, initial_target(cfg_m, cond), j0, noise)
        y0 = reverse_sample(lambda y, j, c: model.apply(v, y, j, c, method=StereoDiffuer.denoise), sch, idx, y, cond, clip_y0=(-1., 1.))
        maps.append(disparity_from_target(cfg_m, resize_map(y0, H, W), out.disp_init[-1]))
    return out.disp_init[-1], jnp.mean(jnp.stack(maps), 0)

variants = [(4, 1.0, 1), (1, 1.0, 1), (2, 1.0, 1), (4, 0.0, 1), (1, 0.0, 1), (4, 1.0, 4)]
sums = {}
for i in range(npairs):
    s = src[i]
    l, r, pad = inference.prepare_pair(s["left"], s["right"])
    gt = s["disp"]; valid = (gt > 0) & (gt < 64)
    for (n, ns, K) in variants:
        init, ref = run(variables, jnp.asarray(l), jnp.asarray(r), jax.random.PRNGKey(0), n=n, noise_scale=ns, K=K)
        init = unpad(np.asarray(init[0]), pad); ref = unpad(np.asarray(ref[0]), pad)
        sums.setdefault("initial", []).append(np.abs(init - gt)[valid].mean())
        sums.setdefault(f"n{n}_noise{ns}_K{K}", []).append(np.abs(ref - gt)[valid].mean())
for k, v in sums.items():
    print(f"{k:22s} {np.mean(v):.3f}")
