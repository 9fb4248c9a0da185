"""Train StereoDiffuer (`stereodiff-train`, or `python train.py` in the repository).

    stereodiff-train --config small --workdir runs/small
    stereodiff-train --config configs/smoke.py --workdir /tmp/run --config.train.num_steps=20

`--config` takes a file path, or the name of a packaged config (default, small, small_long,
smoke, sceneflow, kitti_mix, kitti2015, kitti2012), so the tool works from any folder. Any
config field can be overridden on the command line (`--config.section.field=value`).
Running again with the same --workdir resumes from its latest checkpoint.

Several processes (hosts, or processes on one machine): add --distributed to every one;
jax.distributed.initialize auto-detects SLURM / Open MPI / Kubernetes, or pass
--coordinator host:port, --num_processes and --process_id. The --workdir must be on a
filesystem every process sees (only process 0 writes config.json and the logs).
"""

from __future__ import annotations

import sys

from absl import app, flags
from ml_collections import config_flags

from stereodiff_jax.config import resolve_config_path

config_flags.DEFINE_config_file("config", None, "config file or packaged config name",
                                lock_config=True)
flags.DEFINE_string("workdir", None, "run folder (checkpoints, config.json, metrics.jsonl)")
flags.DEFINE_bool("distributed", False, "call jax.distributed.initialize() first")
flags.DEFINE_string("coordinator", None, "coordinator address host:port (multi-host)")
flags.DEFINE_integer("num_processes", None, "number of processes (multi-host)")
flags.DEFINE_integer("process_id", None, "this process's id (multi-host)")
flags.mark_flag_as_required("workdir")
FLAGS = flags.FLAGS

DEFAULT_CONFIG = "small"


def resolve_argv(argv: list[str]) -> list[str]:
    """argv with --config's value made a file path (packaged configs found by name) and the
    default config added when none is given."""
    out, seen = [], False
    i = 0
    while i < len(argv):
        a = argv[i]
        if a.startswith("--config="):
            out.append("--config=" + resolve_config_path(a.split("=", 1)[1]))
            seen = True
        elif a == "--config" and i + 1 < len(argv):
            out += ["--config", resolve_config_path(argv[i + 1])]
            seen = True
            i += 1
        else:
            out.append(a)
        i += 1
    if not seen:
        out.insert(1, "--config=" + resolve_config_path(DEFAULT_CONFIG))
    return out


def main(argv):
    del argv
    import jax
    from absl import logging

    logging.set_verbosity(logging.WARNING)  # orbax logs every save at INFO

    if FLAGS.distributed:
        # Cross-process collectives on CPU need gloo (GPU / TPU use their own transports).
        jax.config.update("jax_cpu_collectives_implementation", "gloo")
        kw = {}
        if FLAGS.coordinator:
            kw = dict(coordinator_address=FLAGS.coordinator, num_processes=FLAGS.num_processes,
                      process_id=FLAGS.process_id)
        jax.distributed.initialize(**kw)
    from stereodiff_jax.train.loop import train

    result = train(FLAGS.config, FLAGS.workdir)
    if jax.process_index() == 0:
        print(f"finished at step {result.step}; checkpoints in {FLAGS.workdir}/checkpoints")


def run():
    """Console entry point."""
    from stereodiff_jax.runtime import configure_cpu

    configure_cpu()  # the package's XLA:CPU and malloc settings, before JAX starts
    try:
        argv = resolve_argv(sys.argv)
    except FileNotFoundError as e:
        raise SystemExit(f"--config: {e}")
    app.run(main, argv=argv)


if __name__ == "__main__":
    run()
