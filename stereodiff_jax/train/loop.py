"""The training loop behind `train.py`: data, sharded jit step, checkpoints, logs, resume.

One code path for 1 CPU, N (simulated) CPU devices, many GPUs and many hosts:
- a `Mesh` over all devices with one axis "data"; the batch is sharded along it and the
  train state replicated, and ONE jitted step with explicit in/out shardings runs everywhere
  (BatchNorm sees global-batch statistics without extra code);
- each process loads `global_batch / process_count` examples (its grain shard) and the
  global batch is assembled with `jax.make_array_from_process_local_data`;
- every process takes part in orbax saves and restores; only process 0 logs and writes
  `config.json`, so with several hosts the workdir must be on a filesystem all of them
  see (checked at start-up: a process that cannot see process 0's `config.json` stops
  with an error saying so).

Crash safety: checkpoints (state + config + one data-iterator state per process) are written
atomically by orbax; `--workdir` of an interrupted run resumes from its latest checkpoint and
continues with the same batches, so the result equals an uninterrupted run (steps re-run
after the resume replace their `metrics.jsonl` lines). Every step computes a finite flag
(loss, gradients, the new state) that stays on the device; it is read at each log and
checkpoint step, so a non-finite state is never saved. A failing save stops the run with
`CheckpointSaveError`, leaving the previous checkpoint intact.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from typing import Callable, Optional

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from stereodiff_jax.config import RunSettings, parse_run
from stereodiff_jax.train import step as step_lib
from stereodiff_jax.train.checkpoint import (
    REFINEMENT_FIELDS,
    Checkpointer,
    CheckpointSaveError,
    check_compatible,
    restore_variables,
)
from stereodiff_jax.data import datasets, pipeline
from stereodiff_jax.data.synthetic import SyntheticStereo, Variety


class TrainingDiverged(RuntimeError):
    """The loss became NaN or infinite."""


def build_source(config: ml_collections.ConfigDict, which: str = "train"):
    """The dataset named by `config.data.train` (or `.val`)."""
    d = config.data
    name = d.train if which == "train" else d.val
    hw = tuple(int(v) for v in d.synthetic_hw)
    if name == "synthetic":
        size = int(d.synthetic_size) if which == "train" else max(int(d.val_size), 1)
        seed = int(d.synthetic_seed) + (0 if which == "train" else 1)
        return SyntheticStereo(size=size, height=hw[0], width=hw[1],
                               max_disp=float(config.model.max_disp), seed=seed,
                               object_range=tuple(d.get("synthetic_object_range", (0.45, 0.95))),
                               scale_range=tuple(d.get("synthetic_scale_range", (1.0, 1.0)))
                               if which == "train" else (1.0, 1.0),
                               variety=synthetic_variety(config) if which == "train"
                               else Variety())
    if name == "natural":
        from stereodiff_jax.data.natural import NaturalStereo, SceneSettings, photo_bank

        try:
            settings = SceneSettings(
                family=str(d.get("natural_family", "objects")),
                max_disp_range=tuple(d.get("natural_max_disp_range", (0.3, 0.95))),
                specular=float(d.get("natural_specular", 0.0)),
                photos=str(d.get("photos", "") or ""))
            if settings.photos:  # read them here, so a bad file stops the run before it starts
                photo_bank(settings.photos)
        except ValueError as e:
            raise ValueError(f"config.data.natural_*: {e}") from None
        size = int(d.get("natural_size", 40000)) if which == "train" else max(int(d.val_size), 1)
        return NaturalStereo(size=size, height=hw[0], width=hw[1],
                             max_disp=float(config.model.max_disp),
                             seed=int(d.synthetic_seed) + (0 if which == "train" else 1),
                             settings=settings, mix=float(d.get("natural_mix", 0.0)),
                             outdoor=float(d.get("natural_outdoor", 0.0)))
    if name == "sceneflow":
        return datasets.SceneFlow(d.sceneflow_root, "train" if which == "train" else "test",
                                  passes=tuple(d.sceneflow_passes),
                                  list_file=d.sceneflow_list or None)
    split = "train" if which == "train" else "val"
    if name == "kitti2015":
        return datasets.Kitti2015(d.kitti2015_root, split)
    if name == "kitti2012":
        return datasets.Kitti2012(d.kitti2012_root, split)
    if name == "kitti_mix":
        return ConcatSource([datasets.Kitti2012(d.kitti2012_root, split),
                             datasets.Kitti2015(d.kitti2015_root, split)])
    if name == "tfds":
        from stereodiff_jax.data.tfds_pack import PackedSource

        return PackedSource(d.tfds_name, d.tfds_dir, "train" if which == "train" else "validation")
    raise ValueError(f"config.data.{which} = {name!r} is not a known source")


def synthetic_variety(config: ml_collections.ConfigDict) -> Variety:
    """The training scenes' `synthetic.Variety` from config.data.synthetic_{low_contrast,
    object_slant, ground} (absent: off). Validation and held-out scenes never use it."""
    d = config.data
    try:
        return Variety(low_contrast=float(d.get("synthetic_low_contrast", 0.0)),
                       object_slant=float(d.get("synthetic_object_slant", 0.0)),
                       ground=float(d.get("synthetic_ground", 0.0)))
    except ValueError as e:
        raise ValueError(f"config.data.synthetic_*: {e}") from None


class ConcatSource:
    """Several random-access sources one after another."""

    def __init__(self, sources):
        self.sources = list(sources)
        self.offsets = np.cumsum([0] + [len(s) for s in self.sources])

    def __len__(self):
        return int(self.offsets[-1])

    def __getitem__(self, i):
        k = int(np.searchsorted(self.offsets, i, side="right") - 1)
        return self.sources[k][int(i - self.offsets[k])]

    def __repr__(self):
        return f"ConcatSource({self.sources!r})"


@dataclasses.dataclass
class RunResult:
    state: step_lib.TrainState
    step: int
    last_metrics: dict


def make_mesh() -> Mesh:
    return Mesh(np.array(jax.devices()), ("data",))


def _to_global(batch: dict, sharding: NamedSharding) -> dict:
    return {k: jax.make_array_from_process_local_data(sharding, np.asarray(batch[k]))
            for k in pipeline.TRAIN_KEYS}


def _log(path: str, record: dict) -> None:
    with open(path, "a") as f:
        f.write(json.dumps(record) + "\n")


def _drop_log_after(path: str, step: int) -> None:
    """Removes the `metrics.jsonl` lines of steps after `step` (a resume re-runs them)."""
    if not os.path.exists(path):
        return
    with open(path) as f:
        lines = f.readlines()
    keep = []
    for line in lines:
        try:
            if int(json.loads(line).get("step", 0)) <= step:
                keep.append(line)
        except (ValueError, AttributeError):
            continue  # a line cut short by the kill
    if len(keep) != len(lines):
        tmp = path + ".tmp"
        with open(tmp, "w") as f:
            f.writelines(keep)
        os.replace(tmp, path)


def _write_config(workdir: str, config: ml_collections.ConfigDict, is_main: bool) -> None:
    """Process 0 writes config.json; every process then checks it sees the file."""
    path = os.path.join(workdir, "config.json")
    if is_main:
        tmp = path + ".tmp"
        with open(tmp, "w") as f:
            json.dump(config.to_dict(), f, indent=2, default=list)
        os.replace(tmp, path)
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices("stereodiff_jax: config.json written")
        if not os.path.exists(path):
            raise RuntimeError(
                f"process {jax.process_index()} cannot see {path}, which process 0 wrote: the "
                f"--workdir of a multi-host run must be on a filesystem shared by all hosts")


def _with_current_source(saved, it):
    """A saved grain iterator state with `it`'s sampler and source in place of the saved
    ones: the same position in the index order, read from the current source."""
    state, now = json.loads(saved), json.loads(it.get_state())
    state["sampler"], state["data_source"] = now["sampler"], now["data_source"]
    out = json.dumps(state, indent=4)
    return out.encode() if isinstance(saved, bytes) else out


@jax.jit
def _track_finite(ok, first_bad, finite, step):
    """Device-side: ok &= finite, remembering the first step where it failed."""
    first_bad = jnp.where(ok & ~finite, step, first_bad)
    return ok & finite, first_bad


def validate(state, run: RunSettings, source, max_pairs: int) -> dict:
    """EPE of the initial and refined maps on the first `max_pairs` pairs (predict path)."""
    from stereodiff_jax import inference
    from stereodiff_jax.evaluation import metrics

    variables = step_lib.inference_variables(state)
    acc_i, acc_r = metrics.ErrorAccumulator(), metrics.ErrorAccumulator()
    for i in range(min(max_pairs, len(source))):
        s = source[i]
        pred = inference.predict(variables, s["left"], s["right"], config=run.config,
                                 num_steps=len(run.sampler.indices))
        valid = s["valid"] & (s["disp"] > 0) & (s["disp"] < run.model.max_disp)
        acc_i.update(pred.initial, s["disp"], {"all": valid})
        acc_r.update(pred.refined, s["disp"], {"all": valid})
    pi, pr = acc_i.pooled()["all"], acc_r.pooled()["all"]
    return {"val_epe_init": pi["epe"], "val_epe_refined": pr["epe"],
            "val_bad3_init": pi["bad_3px"], "val_bad3_refined": pr["bad_3px"]}


CRASH_ENV = "STEREODIFF_CRASH_AFTER_STEP"


def train(config: ml_collections.ConfigDict, workdir: str, *, progress: bool = True,
          crash_after_step: Optional[int] = None,
          on_step: Optional[Callable[[int, step_lib.TrainState], bool]] = None) -> RunResult:
    """Trains (or resumes) a run in `workdir`; returns the final state.

    on_step: called as on_step(step, state) after every optimiser step (on every process);
    returning True saves a checkpoint at that step and ends the run early (a time budget).

    crash_after_step: testing hook; the process exits abruptly (os._exit) right after that
    step's checkpoint save was started, the way a killed job would. The environment
    variable STEREODIFF_CRASH_AFTER_STEP sets it for a `train.py` run (tests only).
    """
    if crash_after_step is None and os.environ.get(CRASH_ENV):
        crash_after_step = int(os.environ[CRASH_ENV])
    run = parse_run(config)  # the only reading of the config's fields; `run` goes down
    loop = run.loop
    os.makedirs(workdir, exist_ok=True)
    is_main = jax.process_index() == 0
    mesh = make_mesh()
    n_dev = mesh.devices.size
    global_batch = loop.batch_size
    if global_batch % n_dev:
        raise ValueError(f"train.batch_size={global_batch} must be divisible by the {n_dev} "
                         f"devices of the mesh")
    if global_batch % jax.process_count():
        raise ValueError(f"train.batch_size={global_batch} must be divisible by the "
                         f"{jax.process_count()} processes")
    local_batch = global_batch // jax.process_count()
    repl = NamedSharding(mesh, P())
    data_sh = NamedSharding(mesh, P("data"))

    settings = run.step
    key = jax.random.PRNGKey(loop.seed)
    init_key, step_key = jax.random.split(key)
    ckpt = Checkpointer(os.path.join(workdir, "checkpoints"),
                        max_to_keep=loop.keep_checkpoints)

    # The network's initialiser is traced here once; a fresh state below reuses the trace.
    abstract = jax.tree_util.tree_map(
        lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=repl),
        step_lib.abstract_train_state(run, init_key))
    data_state = None
    start = ckpt.latest_step()
    if start is not None:
        state, data_state, start = ckpt.restore(abstract, config)
        if is_main:
            print(f"resuming from {ckpt.directory}/{start}", flush=True)
    else:
        start = 0
        state = jax.device_put(step_lib.create_train_state(run, init_key), repl)
        if loop.init_from:
            fresh = loop.init_fresh
            variables, saved = restore_variables(loop.init_from)
            refines_fresh = any(k in step_lib.REFINEMENT_OPERATORS for k in fresh)
            check_compatible(saved.to_dict(), config.to_dict(), loop.init_from,
                             REFINEMENT_FIELDS if refines_fresh else frozenset())
            state = step_lib.start_from(state, jax.device_put(dict(variables), repl), fresh)
            if is_main:
                kept = f" ({', '.join(fresh)} freshly initialised)" if fresh else ""
                print(f"initialised from {loop.init_from}{kept}", flush=True)
    # Only now that a resumed checkpoint or init_from was accepted: a refused restore leaves
    # the workdir's config.json as the run that wrote it left it.
    _write_config(workdir, config, is_main)
    log_path = os.path.join(workdir, "metrics.jsonl")
    if is_main:
        _drop_log_after(log_path, start)

    source = build_source(config, "train")

    it = iter(pipeline.make_train_loader(
        source, batch_size=local_batch, crop=loop.crop_size, seed=loop.seed,
        worker_count=loop.worker_count, read_threads=loop.read_threads,
        read_buffer=loop.read_buffer, photometric=loop.photometric, augment=loop.augment,
        scene_reuse=loop.scene_reuse))
    if data_state is not None:
        try:
            it.set_state(data_state)
        except ValueError as e:  # grain compares the sampler and the source by their repr
            if "Worker count in checkpoint" in str(e):
                raise ValueError(f"data.worker_count is {loop.worker_count}, but checkpoint "
                                 f"{start} was written with another: resume with the worker "
                                 f"count that wrote it") from None
            if "DataSource in checkpoint" not in str(e) and "Sampler in checkpoint" not in str(e):
                raise
            # The run resumes with other training data (a changed data.* field): the loader
            # keeps its saved position in the index order and reads the new source from there.
            it.set_state(_with_current_source(data_state, it))
            if is_main:
                print(f"the training data changed since checkpoint {start}: the loader "
                      f"continues at its saved position with {source!r}", flush=True)
    val_source = build_source(config, "val") if loop.val_size > 0 else None

    step_fn = jax.jit(
        lambda s, b, k: step_lib.train_step(s, b, k, settings=settings),
        in_shardings=(repl, data_sh, repl), out_shardings=(repl, repl), donate_argnums=(0,))

    num_steps = loop.num_steps
    bar = None
    if progress and is_main:
        from tqdm import tqdm

        bar = tqdm(total=num_steps, initial=start, desc="train", dynamic_ncols=True)
    metrics = {}
    t_last, n_last = time.perf_counter(), start
    step = start
    ok = jax.device_put(jnp.asarray(True), repl)
    first_bad = jax.device_put(jnp.asarray(-1, jnp.int32), repl)
    failed = False
    try:
        while step < num_steps:
            batch = _to_global(next(it), data_sh)
            state, metrics = step_fn(state, batch, step_key)
            step += 1
            ok, first_bad = _track_finite(ok, first_bad, metrics["finite"], step)
            if bar is not None:
                bar.update(1)
            stop = bool(on_step(step, state)) if on_step is not None else False
            do_log = step % loop.log_every_steps == 0 or step == num_steps or stop
            do_ckpt = step % loop.checkpoint_every_steps == 0 or step == num_steps or stop
            if do_log or do_ckpt:
                host = {k: float(v) for k, v in jax.device_get(metrics).items()}
                if not bool(jax.device_get(ok)):
                    bad = int(jax.device_get(first_bad))
                    raise TrainingDiverged(
                        f"non-finite loss, gradients or parameters at step {bad} (loss now "
                        f"{host['loss']}, grad norm {host['grad_norm']}); nothing was saved "
                        f"after the last checkpoint ({ckpt.latest_complete_step()}). Lower the "
                        f"learning rate or check the data.")
                now = time.perf_counter()
                host["step"] = step
                host["pairs_per_s"] = (step - n_last) * global_batch / max(now - t_last, 1e-9)
                t_last, n_last = now, step
                if do_log and is_main:
                    _log(log_path, host)
                    if bar is not None:
                        bar.set_postfix(loss=f"{host['loss']:.3g}", epe=f"{host['epe_init']:.2f}")
                metrics = host
            if do_ckpt:
                ckpt.save(step, state, config, it.get_state())
                if crash_after_step is not None and step >= crash_after_step:
                    os._exit(17)
            if (val_source is not None and loop.eval_every_steps > 0
                    and step % loop.eval_every_steps == 0):
                rec = validate(state, run, val_source, loop.val_size)
                rec["step"] = step
                if is_main:
                    _log(log_path, rec)
            if stop:
                break
    except BaseException:
        failed = True
        raise
    finally:
        try:
            ckpt.wait()  # raises CheckpointSaveError when the last async save failed
        except CheckpointSaveError:
            if not failed:
                raise  # otherwise the first error is the one the user needs
        finally:
            ckpt.close()
            if bar is not None:
                bar.close()
    return RunResult(state=state, step=step, last_metrics=metrics)

