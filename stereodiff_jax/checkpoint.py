"""Orbax checkpoints: train state + resolved config (JSON) + data-iterator state.

Layout: <dir>/<step>/{state/, config/, data/, ...}, written by orbax to a temporary folder
and renamed when complete, so a crash mid-save leaves the previous checkpoint intact (an
unfinished `*.orbax-checkpoint-tmp` folder is ignored on restart).

A checkpoint is refused, with the differing fields named, when its `model` or `diffusion`
section differs from the config it is loaded with.
"""

from __future__ import annotations

import json
import os
from typing import Any, Optional

import jax
import ml_collections
import orbax.checkpoint as ocp

COMPATIBILITY_SECTIONS = ("model", "diffusion")
# Fields that may differ between the run that wrote a checkpoint and the one reading it.
RUNTIME_FIELDS = {("model", "conv3d_impl"), ("model", "remat"), ("diffusion", "num_steps"),
                  ("diffusion", "eval_seed"), ("diffusion", "start"), ("diffusion", "clip_y0"),
                  ("diffusion", "single_step")}


class ConfigMismatchError(ValueError):
    """The checkpoint was written with another architecture or schedule."""


def _normalise(v):
    return json.loads(json.dumps(v, default=list))


def config_differences(saved: dict, current: dict) -> list[str]:
    """'section.field: saved != current' for every architecture/schedule difference."""
    diffs = []
    for sec in COMPATIBILITY_SECTIONS:
        a, b = _normalise(saved.get(sec, {})), _normalise(current.get(sec, {}))
        for k in sorted(set(a) | set(b)):
            if (sec, k) in RUNTIME_FIELDS:
                continue
            if a.get(k, "<missing>") != b.get(k, "<missing>"):
                diffs.append(f"{sec}.{k}: checkpoint {a.get(k, '<missing>')!r} != "
                             f"config {b.get(k, '<missing>')!r}")
    return diffs


def check_compatible(saved: dict, current: dict, where: str) -> None:
    diffs = config_differences(saved, current)
    if diffs:
        raise ConfigMismatchError(
            f"checkpoint {where} was written with a different configuration:\n  "
            + "\n  ".join(diffs)
            + "\nUse the config it was trained with (saved next to it) or a new --workdir.")


class Checkpointer:
    """A thin wrapper of `ocp.CheckpointManager` for (state, config, data-iterator state)."""

    def __init__(self, directory: str, *, max_to_keep: int = 3, async_save: bool = True):
        self.directory = os.path.abspath(directory)
        self.manager = ocp.CheckpointManager(
            self.directory,
            options=ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, create=True,
                                                 enable_async_checkpointing=async_save),
            item_names=("state", "config", "data"),
        )

    def latest_step(self) -> Optional[int]:
        return self.manager.latest_step()

    def all_steps(self) -> list[int]:
        return list(self.manager.all_steps())

    def save(self, step: int, state: Any, config: ml_collections.ConfigDict,
             data_state: Optional[bytes] = None) -> None:
        data = {"iterator": data_state.decode() if isinstance(data_state, bytes) else data_state}
        self.manager.save(int(step), args=ocp.args.Composite(
            state=ocp.args.StandardSave(state),
            config=ocp.args.JsonSave(_normalise(config.to_dict())),
            data=ocp.args.JsonSave(data)))

    def read_config(self, step: Optional[int] = None) -> dict:
        step = self.latest_step() if step is None else step
        if step is None:
            raise FileNotFoundError(f"no checkpoint in {self.directory}")
        return self.manager.restore(step, args=ocp.args.Composite(
            config=ocp.args.JsonRestore())).config

    def restore(self, abstract_state: Any, config: ml_collections.ConfigDict,
                step: Optional[int] = None):
        """Restores (state, data_state bytes or None, step); refuses another config."""
        step = self.latest_step() if step is None else step
        if step is None:
            raise FileNotFoundError(f"no checkpoint in {self.directory}")
        saved_cfg = self.read_config(step)
        check_compatible(saved_cfg, config.to_dict(), f"{self.directory}/{step}")
        r = self.manager.restore(step, args=ocp.args.Composite(
            state=ocp.args.StandardRestore(abstract_state), data=ocp.args.JsonRestore()))
        it = r.data.get("iterator") if r.data else None
        return r.state, (it.encode() if isinstance(it, str) else it), step

    def wait(self) -> None:
        self.manager.wait_until_finished()

    def close(self) -> None:
        self.manager.close()


def _abstract_train_state(config: ml_collections.ConfigDict, sharding=None):
    from stereodiff_jax import training

    abstract = jax.eval_shape(lambda k: training.create_train_state(config, k),
                              jax.random.PRNGKey(0))
    if sharding is None:
        return abstract
    return jax.tree_util.tree_map(
        lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sharding), abstract)


def restore_variables(checkpoint_dir: str, step: Optional[int] = None):
    """Loads a checkpoint for inference: (variables {"params", "batch_stats"}, config).

    The parameters are the run's EMA weights when it kept them (`train.ema_decay` > 0).

    `checkpoint_dir` is the folder holding the numbered steps (a run's `<workdir>/checkpoints`),
    a run's workdir, or a weights folder written by `stereodiff_jax.weights.save_weights`.
    """
    d = os.path.abspath(checkpoint_dir)
    from stereodiff_jax import weights

    if weights.is_weights_folder(d):  # shipped inference weights (stereodiff_jax.weights)
        return weights.load_weights(d)
    if os.path.isdir(os.path.join(d, "checkpoints")):
        d = os.path.join(d, "checkpoints")
    if not os.path.isdir(d):
        raise FileNotFoundError(f"checkpoint folder {d} does not exist")
    ck = Checkpointer(d, async_save=False)
    try:
        saved = ck.read_config(step)
        config = ml_collections.ConfigDict(saved)
        state, _, _ = ck.restore(_abstract_train_state(config), config, step)
    finally:
        ck.close()
    from stereodiff_jax.training import inference_variables

    return inference_variables(state), config
