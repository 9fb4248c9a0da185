"""Train StereoDiffuer.

    python train.py --config configs/small.py --workdir runs/small
    python train.py --config configs/smoke.py --workdir /tmp/run --config.train.num_steps=20

Any config field can be overridden on the command line (`--config.section.field=value`).
Running again with the same --workdir resumes from its latest checkpoint. Multi-host: add
--distributed on every host (jax.distributed.initialize auto-detects SLURM / MPI / k8s, or
pass --coordinator, --num_processes and --process_id).
"""

from absl import app, flags
from ml_collections import config_flags

config_flags.DEFINE_config_file("config", "configs/small.py", "configuration file", lock_config=True)
flags.DEFINE_string("workdir", None, "run folder (checkpoints, config.json, metrics.jsonl)")
flags.DEFINE_bool("distributed", False, "call jax.distributed.initialize() first")
flags.DEFINE_string("coordinator", None, "coordinator address host:port (multi-host)")
flags.DEFINE_integer("num_processes", None, "number of processes (multi-host)")
flags.DEFINE_integer("process_id", None, "this process's id (multi-host)")
flags.DEFINE_integer("crash_after_step", None, "testing: exit abruptly after this checkpoint")
flags.mark_flag_as_required("workdir")
FLAGS = flags.FLAGS


def main(argv):
    del argv
    import jax
    from absl import logging

    logging.set_verbosity(logging.WARNING)  # orbax logs every save at INFO

    if FLAGS.distributed:
        kw = {}
        if FLAGS.coordinator:
            kw = dict(coordinator_address=FLAGS.coordinator, num_processes=FLAGS.num_processes,
                      process_id=FLAGS.process_id)
        jax.distributed.initialize(**kw)
    from stereodiff_jax.trainer import train

    result = train(FLAGS.config, FLAGS.workdir, crash_after_step=FLAGS.crash_after_step)
    if jax.process_index() == 0:
        print(f"finished at step {result.step}; checkpoints in {FLAGS.workdir}/checkpoints")


if __name__ == "__main__":
    app.run(main)
