"""Inference weights as a small, portable folder: variables.npz + config.json + info.json.

A training checkpoint (Orbax) holds the optimiser state and the data-iterator state too; to
ship a model only the variables are needed. The folder written here holds the parameters
(the EMA parameters when the run kept them) and the batch statistics, one array per
`/`-joined path in `variables.npz`, the run's config and a free-form info record (what it
was trained on, steps, the command). `checkpoint.restore_variables` reads such a folder as
well as a training checkpoint, so `evaluate.py --checkpoint weights/small_synthetic` works.

    python -m stereodiff_jax.cli.weights --checkpoint runs/curve_long --out weights/small_synthetic \
        --info "trained_on=procedural synthetic pairs (configs/small.py)"
"""

from __future__ import annotations

import json
import os
from typing import Optional

import jax
import ml_collections
import numpy as np

WEIGHTS_FILE = "variables.npz"
CONFIG_FILE = "config.json"
INFO_FILE = "info.json"


def is_weights_folder(path: str) -> bool:
    return os.path.isfile(os.path.join(path, WEIGHTS_FILE))


def _flatten(tree) -> dict:
    out = {}
    for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]:
        key = "/".join(str(getattr(p, "key", p)) for p in path)
        out[key] = np.asarray(leaf)
    return out


def save_weights(variables: dict, config: ml_collections.ConfigDict, out_dir: str,
                 info: Optional[dict] = None) -> str:
    """Writes variables ({"params", "batch_stats"}) and config to `out_dir` (atomic rename)."""
    os.makedirs(out_dir, exist_ok=True)
    flat = _flatten({"params": variables["params"],
                     "batch_stats": variables.get("batch_stats", {})})
    tmp = os.path.join(out_dir, WEIGHTS_FILE + ".tmp.npz")
    np.savez_compressed(tmp, **flat)
    os.replace(tmp, os.path.join(out_dir, WEIGHTS_FILE))
    with open(os.path.join(out_dir, CONFIG_FILE), "w") as f:
        json.dump(config.to_dict(), f, indent=2, default=list)
    with open(os.path.join(out_dir, INFO_FILE), "w") as f:
        json.dump(dict(info or {}, num_parameters=int(sum(
            v.size for k, v in flat.items() if k.startswith("params/")))), f, indent=2)
    return out_dir


def load_weights(path: str):
    """(variables, config) from a folder written by `save_weights`.

    The arrays are checked against the variable tree the saved config builds: a missing,
    extra or mis-shaped array is an error naming it.
    """
    from stereodiff_jax.config import drop_removed_options, model_config
    from stereodiff_jax.models.stereodiffuer import abstract_variables

    wfile = os.path.join(path, WEIGHTS_FILE)
    try:
        with open(os.path.join(path, CONFIG_FILE)) as f:
            config = ml_collections.ConfigDict(drop_removed_options(json.load(f), path))
        data = np.load(wfile)
    except (OSError, ValueError) as e:
        raise ValueError(f"cannot read the weights folder {path}: {e}") from e
    h, w = (int(v) for v in config.train.crop_size)
    abstract = abstract_variables(model_config(config), h, w)
    abstract = {"params": abstract["params"], "batch_stats": abstract.get("batch_stats", {})}
    leaves, treedef = jax.tree_util.tree_flatten_with_path(abstract)
    keys = ["/".join(str(getattr(p, "key", p)) for p in path_) for path_, _ in leaves]
    missing = sorted(set(keys) - set(data.files))
    extra = sorted(set(data.files) - set(keys))
    if missing or extra:
        raise ValueError(f"{wfile} does not match its config's network: missing {missing[:5]}, "
                         f"unexpected {extra[:5]}")
    for k, (_, leaf) in zip(keys, leaves):
        if tuple(data[k].shape) != tuple(leaf.shape):
            raise ValueError(f"{wfile}: array {k} has shape {data[k].shape}, the config's "
                             f"network needs {tuple(leaf.shape)}")
    variables = jax.tree_util.tree_unflatten(treedef, [data[k] for k in keys])
    return variables, config
