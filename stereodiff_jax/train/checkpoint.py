"""Orbax checkpoints: train state + resolved config (JSON) + data-iterator states.

Layout: <dir>/<step>/{state/, config/, data/, ...}, written by orbax to a temporary folder
and renamed when complete, so a crash mid-save leaves the previous checkpoint intact; the
unfinished `*.orbax-checkpoint-tmp*` folders of an interrupted save are removed when a
writing `Checkpointer` opens the folder. `data` holds one iterator state per process
(grain's state names the process's shard), gathered to every process before the save.

A checkpoint is refused, with the differing fields named, when its `model` or `diffusion`
section differs from the config it is loaded with.
"""

from __future__ import annotations

import functools
import json
import os
import re
from typing import Any, Optional

import jax
import ml_collections
import numpy as np
import orbax.checkpoint as ocp

from stereodiff_jax.config import drop_removed_options
from stereodiff_jax.train import weights

COMPATIBILITY_SECTIONS = ("model", "diffusion")
# Fields that may differ between the run that wrote a checkpoint and the one reading it.
RUNTIME_FIELDS = {("model", "conv3d_impl"), ("model", "conv2d_impl"), ("model", "remat"),
                  ("diffusion", "num_steps"),
                  ("diffusion", "eval_seed"), ("diffusion", "start"), ("diffusion", "clip_y0"),
                  ("diffusion", "single_step")}


# Model fields that shape only the refinement (the U-Net / refiner) and the condition's extra
# channels, not the stereo part, SAP or the cross-attention: they may differ from an
# init_from checkpoint's when the refinement starts fresh (train.init_fresh).
REFINEMENT_FIELDS = frozenset({
    "refinement", "unet_base", "unet_mults", "unet_res_blocks", "unet_groups", "time_dim",
    "time_hidden", "residual_y0", "cond_image", "cond_dini_detail", "detail_radii",
    "cond_dini_guided", "guided_sigma_r", "guided_radius",
})


class ConfigMismatchError(ValueError):
    """The checkpoint was written with another architecture or schedule."""


class CheckpointReadError(RuntimeError):
    """A checkpoint step exists but cannot be read (empty, truncated or corrupt files)."""


class CheckpointSaveError(RuntimeError):
    """Writing a checkpoint failed (read-only or full disk, ...)."""


def _first_line(e: BaseException, limit: int = 200) -> str:
    lines = str(e).strip().splitlines()
    return (lines[0][:limit] if lines else "") or type(e).__name__


def _allgather_strings(text: str) -> list[str]:
    """Every process's `text`, in process order (a collective: all processes must call it)."""
    if jax.process_count() == 1:
        return [text]
    from jax.experimental import multihost_utils

    raw = np.frombuffer(text.encode(), np.uint8)
    lengths = np.asarray(multihost_utils.process_allgather(np.array([raw.size], np.int32)))
    width = int(lengths.max())
    padded = np.zeros((width,), np.uint8)
    padded[:raw.size] = raw
    rows = np.asarray(multihost_utils.process_allgather(padded)).reshape(len(lengths), width)
    return [bytes(rows[i, :int(n)]).decode() for i, n in enumerate(lengths.reshape(-1))]


def _normalise(v):
    return json.loads(json.dumps(v, default=list))


def _default_diffusion() -> dict:
    """configs/default.py's diffusion section ({} where the configs package is missing)."""
    try:
        from configs import default
    except ImportError:
        return {}
    return _normalise(default.get_config().diffusion.to_dict())


def config_differences(saved: dict, current: dict, ignore_model: frozenset = frozenset()
                       ) -> list[str]:
    """'section.field: saved != current' for every architecture/schedule difference (model
    fields in `ignore_model` excepted)."""
    import dataclasses

    from stereodiff_jax.models.stereodiffuer import ModelConfig

    # A field added after a checkpoint was written reads as its default there (the model's
    # dataclass defaults; the diffusion section's from configs/default.py, where every switch
    # added later defaults to the behaviour before it).
    defaults = {"model": _normalise({f.name: f.default for f in dataclasses.fields(ModelConfig)
                                     if f.default is not dataclasses.MISSING}),
                "diffusion": _default_diffusion()}
    diffs = []
    for sec in COMPATIBILITY_SECTIONS:
        a, b = _normalise(saved.get(sec, {})), _normalise(current.get(sec, {}))
        for k in sorted(set(a) | set(b)):
            if (sec, k) in RUNTIME_FIELDS or (sec == "model" and k in ignore_model):
                continue
            if k in defaults.get(sec, {}):
                a.setdefault(k, defaults[sec][k])
                b.setdefault(k, defaults[sec][k])
            if a.get(k, "<missing>") != b.get(k, "<missing>"):
                diffs.append(f"{sec}.{k}: checkpoint {a.get(k, '<missing>')!r} != "
                             f"config {b.get(k, '<missing>')!r}")
    return diffs


def check_compatible(saved: dict, current: dict, where: str,
                     ignore_model: frozenset = frozenset()) -> None:
    diffs = config_differences(saved, current, ignore_model)
    if diffs:
        raise ConfigMismatchError(
            f"checkpoint {where} was written with a different configuration:\n  "
            + "\n  ".join(diffs)
            + "\nUse the config it was trained with (saved next to it) or a new --workdir.")


class Checkpointer:
    """A thin wrapper of `ocp.CheckpointManager` for (state, config, data-iterator state)."""

    def __init__(self, directory: str, *, max_to_keep: int = 3, async_save: bool = True,
                 read_only: bool = False):
        self.directory = os.path.abspath(directory)
        from absl import logging as absl_logging

        # A read-only manager makes orbax log three WARNING lines (what it turns off, that
        # the folder is read-only) on every read of a run, which a user takes for errors.
        verbosity = absl_logging.get_verbosity()
        if read_only:
            absl_logging.set_verbosity(absl_logging.ERROR)
        try:
            self.manager = ocp.CheckpointManager(
                self.directory,
                options=ocp.CheckpointManagerOptions(
                    max_to_keep=max_to_keep, create=not read_only, read_only=read_only,
                    enable_async_checkpointing=async_save,
                    # leftovers of a save that was killed (they would otherwise stay forever)
                    cleanup_tmp_directories=not read_only),
                item_names=("state", "config", "data"),
            )
        finally:
            absl_logging.set_verbosity(verbosity)
        self._pending = None  # the step of the save in flight (its errors surface later)

    def latest_step(self) -> Optional[int]:
        return self.manager.latest_step()

    def all_steps(self) -> list[int]:
        return list(self.manager.all_steps())

    def save(self, step: int, state: Any, config: ml_collections.ConfigDict,
             data_state: Optional[bytes] = None) -> None:
        """Starts an (async) save; every process calls it. A failure to write raises
        `CheckpointSaveError` here or at the next `save` / `wait`."""
        text = data_state.decode() if isinstance(data_state, bytes) else (data_state or "")
        states = _allgather_strings(text)
        data = {"iterators": {str(i): s for i, s in enumerate(states)},
                "process_count": len(states)}
        self._pending = int(step)
        try:
            self.manager.save(int(step), args=ocp.args.Composite(
                state=ocp.args.StandardSave(state),
                config=ocp.args.JsonSave(_normalise(config.to_dict())),
                data=ocp.args.JsonSave(data)))
        except Exception as e:
            raise CheckpointSaveError(self._save_failure(step, e)) from e

    def _save_failure(self, step, e) -> str:
        return (f"could not write checkpoint step {step} in {self.directory}: "
                f"{type(e).__name__}: {e}. The last complete checkpoint is step "
                f"{self.latest_complete_step()}; free space or fix the folder's permissions "
                f"and run again with the same --workdir to resume from it.")

    def latest_complete_step(self) -> Optional[int]:
        """The newest finished step on disk (read from the folder, not orbax's cache)."""
        if not os.path.isdir(self.directory):
            return None
        steps = [int(n) for n in os.listdir(self.directory)
                 if re.fullmatch(r"\d+", n) and os.path.isdir(os.path.join(self.directory, n))]
        return max(steps) if steps else None

    def _unreadable(self, step, e) -> CheckpointReadError:
        older = [s for s in self.all_steps() if s < step]
        hint = (f" The previous step is {max(older)}: restore_variables(..., fallback=True) "
                f"uses it." if older else " There is no earlier step.")
        return CheckpointReadError(f"checkpoint step {step} in {self.directory} cannot be read "
                                   f"({type(e).__name__}: {_first_line(e)}).{hint}")

    def read_config(self, step: Optional[int] = None) -> dict:
        step = self.latest_step() if step is None else step
        if step is None:
            raise FileNotFoundError(f"no checkpoint in {self.directory}")
        try:
            saved = self.manager.restore(step, args=ocp.args.Composite(
                config=ocp.args.JsonRestore())).config
        except Exception as e:
            raise self._unreadable(step, e) from e
        return drop_removed_options(saved, f"checkpoint {self.directory}/{step}")

    def restore(self, abstract_state: Any, config: ml_collections.ConfigDict,
                step: Optional[int] = None, *, with_data: bool = True):
        """Restores (state, data_state bytes or None, step); refuses another config.
        with_data=False skips the data-iterator states (inference needs none)."""
        step = self.latest_step() if step is None else step
        if step is None:
            raise FileNotFoundError(f"no checkpoint in {self.directory}")
        saved_cfg = self.read_config(step)
        check_compatible(saved_cfg, config.to_dict(), f"{self.directory}/{step}")
        items = dict(state=ocp.args.StandardRestore(abstract_state))
        if with_data:
            items["data"] = ocp.args.JsonRestore()
        try:
            r = self.manager.restore(step, args=ocp.args.Composite(**items))
            state = r.state
        except Exception as e:
            # A run written before Adam's state became one vector keeps it per parameter
            # array: read it that way and flatten it (the same numbers).
            legacy = _per_array_adam(abstract_state)
            if legacy is None:
                raise self._unreadable(step, e) from e
            try:
                items["state"] = ocp.args.StandardRestore(legacy)
                r = self.manager.restore(step, args=ocp.args.Composite(**items))
                state = _flatten_adam(r.state, abstract_state)
            except Exception:
                raise self._unreadable(step, e) from e
        it = _iterator_state(r.data, f"{self.directory}/{step}") if with_data else None
        return state, (it.encode() if isinstance(it, str) else it), step

    def wait(self) -> None:
        """Waits for the pending save; raises `CheckpointSaveError` when it failed."""
        try:
            self.manager.wait_until_finished()
        except Exception as e:
            raise CheckpointSaveError(self._save_failure(self._pending, e)) from e

    def close(self) -> None:
        self.manager.close()


def _per_array_adam(abstract_state):
    """The abstract train state with Adam's moments per parameter array, as checkpoints
    before `step.flat_params` held them (with the flat state's sharding), or None for
    anything that is not a train state."""
    from stereodiff_jax.train import step as step_lib

    if not isinstance(abstract_state, step_lib.TrainState):
        return None
    sharding = getattr(jax.tree_util.tree_leaves(abstract_state.opt_state)[0], "sharding", None)
    per_array = jax.eval_shape(abstract_state.tx.init, abstract_state.params)
    per_array = jax.tree_util.tree_map(
        lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sharding), per_array)
    return abstract_state.replace(opt_state=per_array)


def _flatten_adam(state, abstract_state):
    """A restored state with per-array moments as the flat state `abstract_state` describes
    (placed with its shardings); refuses one whose structure still differs."""
    from stereodiff_jax.train import step as step_lib

    want = jax.tree_util.tree_structure(abstract_state.opt_state)
    leaves = jax.tree_util.tree_leaves(abstract_state.opt_state)
    placed = all(getattr(x, "sharding", None) is not None for x in leaves)
    flatten = functools.partial(step_lib.flat_optimizer_state, params=state.params)
    opt_state = jax.jit(flatten, out_shardings=jax.tree_util.tree_map(
        lambda x: x.sharding, abstract_state.opt_state) if placed else None)(state.opt_state)
    if jax.tree_util.tree_structure(opt_state) != want:
        raise ValueError(f"the optimiser state {jax.tree_util.tree_structure(opt_state)} does "
                         f"not flatten to this run's {want}")
    return state.replace(opt_state=opt_state)


def _iterator_state(data: Optional[dict], where: str) -> Optional[str]:
    """This process's data-iterator state from a checkpoint's `data` item."""
    if not data:
        return None
    if "iterators" not in data:  # written before per-process states: one process only
        if jax.process_count() > 1:
            raise ValueError(f"checkpoint {where} holds one data-iterator state; resume it "
                             f"with one process")
        return data.get("iterator")
    saved = int(data.get("process_count", len(data["iterators"])))
    if saved != jax.process_count():
        raise ValueError(f"checkpoint {where} was written by {saved} processes; resume it with "
                         f"{saved} (this run has {jax.process_count()}): each process "
                         f"continues its own part of the data stream")
    return data["iterators"][str(jax.process_index())] or None


def _abstract_train_state(config: ml_collections.ConfigDict, sharding=None):
    from stereodiff_jax.train import step as step_lib

    abstract = jax.eval_shape(lambda k: step_lib.create_train_state(config, k),
                              jax.random.PRNGKey(0))
    if sharding is None:
        return abstract
    return jax.tree_util.tree_map(
        lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sharding), abstract)


def restore_variables(checkpoint_dir: str, step: Optional[int] = None, *,
                      fallback: bool = False):
    """Loads a checkpoint for inference: (variables {"params", "batch_stats"}, config).

    The parameters are the run's EMA weights when it kept them (`train.ema_decay` > 0).

    `checkpoint_dir` is the folder holding the numbered steps (a run's `<workdir>/checkpoints`),
    a run's workdir, one step's folder (`.../checkpoints/400`), or a weights folder written
    by `stereodiff_jax.train.weights.save_weights`. An unreadable step raises
    `CheckpointReadError` naming the folder and the step; with `fallback=True` the newest
    earlier step that reads is used instead (and said on stderr).
    """
    d = os.path.abspath(checkpoint_dir)
    if weights.is_weights_folder(d):  # shipped inference weights (stereodiff_jax.train.weights)
        return weights.load_weights(d)
    if not os.path.exists(d):
        raise FileNotFoundError(f"checkpoint folder {d} does not exist")
    if not os.path.isdir(d):
        raise NotADirectoryError(f"checkpoint {d} is a file; pass a run's workdir, its "
                                 f"checkpoints/ folder or one step's folder")
    base = os.path.basename(d.rstrip(os.sep))
    if re.fullmatch(r"\d+", base) and os.path.isdir(os.path.join(d, "state")):
        if step is not None and int(step) != int(base):
            raise ValueError(f"{d} is the folder of step {base}, but step={step} was asked")
        d, step = os.path.dirname(d), int(base)  # one step's folder
    elif os.path.isdir(os.path.join(d, "checkpoints")):
        d = os.path.join(d, "checkpoints")
    ck = Checkpointer(d, async_save=False, read_only=True)
    try:
        steps = ck.all_steps()
        if not steps:
            raise FileNotFoundError(
                f"no checkpoint in {d} (no numbered step folder); pass a run's workdir, its "
                f"checkpoints/ folder, a step folder or a weights folder")
        if step is not None and int(step) not in steps:
            raise FileNotFoundError(f"no step {step} in {d}; it holds steps {sorted(steps)}")
        candidates = sorted((s for s in steps if step is None or s <= int(step)), reverse=True)
        if not fallback:
            candidates = candidates[:1]
        first_error = None
        for s in candidates:
            try:
                config = ml_collections.ConfigDict(ck.read_config(s))
                # onto this process's first device, whatever the devices or processes of
                # the run that wrote it (orbax refuses a restore into the saved topology)
                one = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
                state, _, _ = ck.restore(_abstract_train_state(config, one), config, s,
                                         with_data=False)
            except CheckpointReadError as e:
                first_error = first_error or e
                continue
            if first_error is not None:
                import sys

                print(f"warning: {first_error}\nusing step {s} instead", file=sys.stderr)
            break
        else:
            raise first_error
    finally:
        ck.close()
    from stereodiff_jax.train.step import inference_variables

    return inference_variables(state), config


def average_weights(paths, fractions=None):
    """(variables, config) of the weighted mean of weights folders of one network (a "model
    soup": Wortsman et al., 2022), every array averaged, the first folder's config.

    Meant for runs that fine-tuned one another (one lineage, so their weights lie in one
    basin); folders whose model or diffusion settings differ are refused, naming the fields.
    fractions: one per folder, summing to 1 (equal when None).
    """
    paths = list(paths)
    if len(paths) < 2:
        raise ValueError(f"averaging needs at least two weights folders, got {paths}")
    fractions = [1.0 / len(paths)] * len(paths) if fractions is None else [float(f) for f in fractions]
    if len(fractions) != len(paths) or min(fractions) < 0 or abs(sum(fractions) - 1.0) > 1e-6:
        raise ValueError(f"fractions {fractions} must be one non-negative number per folder "
                         f"({len(paths)}) summing to 1")
    loaded = [weights.load_weights(p) for p in paths]
    first_vars, first_cfg = loaded[0]
    for p, (_, cfg) in zip(paths[1:], loaded[1:]):
        diffs = config_differences(first_cfg.to_dict(), cfg.to_dict())
        if diffs:
            raise ValueError(f"{p} is another network than {paths[0]}:\n  " + "\n  ".join(diffs))
    trees = [v for v, _ in loaded]
    mean = jax.tree_util.tree_map(
        lambda *xs: np.sum([np.float64(f) * np.asarray(x, np.float64)
                            for f, x in zip(fractions, xs)], axis=0).astype(np.asarray(xs[0]).dtype),
        *trees)
    return mean, first_cfg
