"""`predict` as a serialised computation (jax.export / StableHLO) for deployment.

    python -m stereodiff_jax.export --checkpoint weights/small_synthetic --height 500 \
        --width 741 --steps 4 --out motorcycle.jaxexport [--platforms cpu,cuda]

writes `motorcycle.jaxexport` (the serialised program), `motorcycle.jaxexport.weights.npz`
(the weights it takes as its first argument) and `motorcycle.jaxexport.json` (config name,
sizes, steps, indices, jax version, checkpoint step).
Loading needs only `jax` and `numpy`, not our model code:

    from stereodiff_jax import export
    run = export.load("motorcycle.jaxexport")
    refined, initial, confidence = run(left_u8, right_u8)   # [B, H, W, 3] -> 3 x [B, H, W]

What is exported is predict's core (H and W rounded up to multiples of 64): the stereo
part, the condition and the sampler over its static indices, with the start noise of
`config.diffusion.eval_seed`, so the output equals `predict` / `evaluate.py`'s own-pair
output for the same pair. The batch size is symbolic. Height and width are either fixed
(--height / --width: one export per padded size, output equal to predict's to float32
round-off, in practice bit for bit) or symbolic too (neither given: 64 h x 64 w, one
artifact for every size; XLA then compiles a shape-generic program whose output differs
from predict's by ~1e-4 px). `load` normalises and pads a pair (top and right, reflected)
in NumPy exactly as `predict` does, and crops the result.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
from typing import Callable, Optional, Sequence

import numpy as np

from stereodiff_jax.data.geometry import pad_to_multiple, padding_for, unpad

SIZE_MULTIPLE = 64  # models.stereodiffuer.SIZE_MULTIPLE, repeated to keep `load` model-free
PAD_FILL = "reflect"  # inference.PAD_FILL
FORMAT_VERSION = 1


def _padded_size(height: int, width: int) -> tuple[int, int]:
    """(H, W) after `predict`'s pad to multiples of 64 (geometry.padding_for)."""
    p = padding_for(int(height), int(width), SIZE_MULTIPLE)
    return int(height) + p.top + p.bottom, int(width) + p.left + p.right


def export_predict(variables, config, height: Optional[int], width: Optional[int],
                   num_steps: int, platforms: Sequence[str] = ("cpu",)):
    """A `jax.export.Exported` of predict's core for pairs that pad to the size of
    (height, width), or for any size when both are None (symbolic 64 h x 64 w). Returns
    (exported, weights: the flat list of arrays it takes first, metadata dict)."""
    import jax
    import jax.numpy as jnp

    from stereodiff_jax import inference

    settings = inference.SamplerSettings.from_config(config, int(num_steps))
    # XLA's own convolution forms: oneDNN's are custom calls, which jax.export does not
    # serialise (stereodiff_jax/runtime/onednn.py). Runtime fields only: the weights are the same.
    m = settings.model
    settings = dataclasses.replace(settings, model=dataclasses.replace(
        m, conv3d_impl="lax" if m.conv3d_impl == "lax" else "fast",
        conv2d_impl="xla"))
    keys = inference.sample_keys(jax.random.PRNGKey(int(config.diffusion.eval_seed)), 1)
    if (height is None) != (width is None):
        raise ValueError("give both height and width, or neither (any size)")
    any_size = height is None
    leaves, treedef = jax.tree_util.tree_flatten(variables)

    def core(weights, left, right):
        # The weights are arguments (a flat list), not constants folded into the program,
        # and the images arrive normalised by `load` with predict's own NumPy arithmetic
        # (XLA would turn x / 127.5 into a multiply and change the last bit).
        v = jax.tree_util.tree_unflatten(treedef, weights)
        refined, initial, conf, _ = inference.predict_padded(v, left, right, keys,
                                                             settings=settings)
        return refined, initial, conf

    if any_size:
        b, h, w = jax.export.symbolic_shape("b, h, w")
        H, W = SIZE_MULTIPLE * h, SIZE_MULTIPLE * w
    else:
        (b,) = jax.export.symbolic_shape("b")
        H, W = _padded_size(height, width)
    spec = jax.ShapeDtypeStruct((b, H, W, 3), jnp.float32)
    wspec = [jax.ShapeDtypeStruct(np.shape(x), x.dtype) for x in leaves]
    exported = jax.export.export(jax.jit(core), platforms=tuple(platforms))(wspec, spec, spec)
    weights = [np.asarray(x) for x in leaves]
    meta = {"format": FORMAT_VERSION, "config_name": str(config.get("name", "")),
            "any_size": any_size,
            "padded_height": None if any_size else H, "padded_width": None if any_size else W,
            "height": None if any_size else int(height), "width": None if any_size else int(width),
            "max_disp": int(config.model.max_disp), "num_steps": int(num_steps),
            "indices": [int(i) for i in settings.indices], "start": settings.start,
            "eval_seed": int(config.diffusion.eval_seed), "platforms": list(platforms),
            "jax_version": jax.__version__}
    return exported, weights, meta


def save(exported, weights: Sequence[np.ndarray], meta: dict, path: str) -> None:
    """Writes the program (`path`), its weights (`path`.weights.npz, the flat list the
    program takes first) and its JSON (`path`.json), each atomically."""
    import io as _io

    buf = _io.BytesIO()
    np.savez(buf, **{f"w{i:05d}": w for i, w in enumerate(weights)})
    for target, data, mode in ((path, exported.serialize(), "wb"),
                               (path + ".weights.npz", buf.getvalue(), "wb"),
                               (path + ".json", json.dumps(meta, indent=2), "w")):
        tmp = target + ".tmp"
        with open(tmp, mode) as f:
            f.write(data)
        os.replace(tmp, target)


def read_metadata(path: str) -> dict:
    meta_path = path + ".json"
    if not os.path.isfile(meta_path):
        raise FileNotFoundError(f"{meta_path}: the export's JSON is missing (written by "
                                f"stereodiff_jax.export next to {os.path.basename(path)})")
    with open(meta_path) as f:
        return json.load(f)


def load(path: str) -> Callable:
    """The exported predict as a callable (left, right uint8 [B, H, W, 3]) ->
    (refined, initial, confidence), each float32 [B, H, W] NumPy arrays. Needs jax and
    numpy only."""
    import jax

    if not os.path.isfile(path):
        raise FileNotFoundError(f"{path}: no such export")
    meta = read_metadata(path)
    with open(path, "rb") as f:
        exported = jax.export.deserialize(bytearray(f.read()))
    wpath = path + ".weights.npz"
    if not os.path.isfile(wpath):
        raise FileNotFoundError(f"{wpath}: the export's weights are missing")
    with np.load(wpath) as z:
        weights = [jax.numpy.asarray(z[k]) for k in sorted(z.files)]
    expected = len(exported.in_avals) - 2
    if len(weights) != expected:
        raise ValueError(f"{wpath} holds {len(weights)} arrays, the program takes {expected}")
    any_size = bool(meta.get("any_size", False))
    H, W = (None, None) if any_size else (int(meta["padded_height"]), int(meta["padded_width"]))

    def run(left, right):
        arrays = []
        for name, a in (("left", left), ("right", right)):
            a = np.asarray(a)
            if a.dtype != np.uint8:
                raise ValueError(f"{name} must be uint8 [B, H, W, 3], got dtype {a.dtype}")
            if a.ndim != 4 or a.shape[-1] != 3:
                raise ValueError(f"{name} must be uint8 [B, H, W, 3], got shape {a.shape}")
            arrays.append(a)
        if arrays[0].shape != arrays[1].shape:
            raise ValueError(f"left {arrays[0].shape} and right {arrays[1].shape} differ")
        h, w = arrays[0].shape[1:3]
        if not any_size and _padded_size(h, w) != (H, W):
            raise ValueError(
                f"this export is for pairs that pad to {W} x {H} (width {W - 63}-{W}, height "
                f"{H - 63}-{H}); got {w} x {h}. Export again with --height {h} --width {w}")
        # as inference.prepare_pair: normalise to [-1, 1], then pad (top / right, reflected)
        padded = [pad_to_multiple(np.asarray(a, np.float32) / 127.5 - 1.0, SIZE_MULTIPLE,
                                  fill=PAD_FILL) for a in arrays]
        pad = padded[0][1]
        outs = exported.call(weights, padded[0][0], padded[1][0])
        return tuple(np.asarray(unpad(np.asarray(o), pad, axes=(1, 2)), np.float32)
                     for o in outs)

    run.metadata = meta
    run.exported = exported
    return run


def main(argv: Optional[Sequence[str]] = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", required=True,
                    help="a run's workdir / checkpoints / step folder, or a weights folder")
    ap.add_argument("--height", type=int, default=None,
                    help="input height (px); with --width: one padded size, output equal to "
                         "predict's; without both: any size")
    ap.add_argument("--width", type=int, default=None, help="input width (px)")
    ap.add_argument("--steps", type=int, default=None, help="reverse steps (default: config)")
    ap.add_argument("--out", required=True, help="output file, e.g. model.jaxexport")
    ap.add_argument("--platforms", default="cpu",
                    help="comma-separated lowering platforms, e.g. cpu,cuda")
    args = ap.parse_args(argv)
    if (args.height is None) != (args.width is None):
        raise SystemExit("give both --height and --width (one size), or neither (any size)")
    if args.height is not None and (args.height < 1 or args.width < 1):
        raise SystemExit(f"--height and --width must be positive, got {args.height} x "
                         f"{args.width}")
    if args.steps is not None and args.steps < 1:
        raise SystemExit(f"--steps must be at least 1, got {args.steps}")
    from stereodiff_jax.train.checkpoint import restore_variables

    variables, config = restore_variables(args.checkpoint)
    steps = int(args.steps or config.diffusion.num_steps)
    platforms = [p.strip() for p in args.platforms.split(",") if p.strip()]
    exported, weights, meta = export_predict(variables, config, args.height, args.width,
                                             steps, platforms)
    meta["checkpoint"] = os.path.abspath(args.checkpoint)
    meta["checkpoint_step"] = _checkpoint_step(args.checkpoint)
    save(exported, weights, meta, args.out)
    size = os.path.getsize(args.out)
    sizes = ("any size" if meta["any_size"] else
             f"pairs padding to {meta['padded_width']} x {meta['padded_height']}")
    print(f"wrote {args.out} ({size / 2**20:.1f} MiB; {', '.join(platforms)}), "
          f"{args.out}.weights.npz and {args.out}.json: {sizes}, {steps} steps "
          f"{meta['indices']}")
    return meta


def _checkpoint_step(path: str) -> Optional[int]:
    """The training step of a checkpoint or weights folder, when it says."""
    p = os.path.abspath(path)
    info = os.path.join(p, "info.json")
    if os.path.isfile(info):
        with open(info) as f:
            step = json.load(f).get("step")
        return None if step is None else int(step)
    base = os.path.basename(p.rstrip(os.sep))
    if base.isdigit():
        return int(base)
    for d in (p, os.path.join(p, "checkpoints")):
        if os.path.isdir(d):
            steps = [int(n) for n in os.listdir(d) if n.isdigit()]
            if steps:
                return max(steps)
    return None


if __name__ == "__main__":
    from stereodiff_jax.runtime import configure_cpu

    configure_cpu()  # the package's XLA:CPU and malloc settings, before JAX starts
    main()
