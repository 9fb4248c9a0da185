"""stereodiff-jax: a JAX/Flax implementation of StereoDiffuer.

Modules (imports point downwards only):
  schedule, sampler, metrics, geometry   the math, knowing nothing about models or data
  data/                                  file formats, datasets, pipelines (NumPy only)
  models/                                Flax Linen modules
  losses, train_step, inference          compose the model with the math
  train_loop, evaluation, cli/           the training loop, scoring, command-line tools
  checkpoint, viz, baselines             utilities
"""

__version__ = "0.1.0"

from stereodiff_jax import host_memory as _host_memory  # noqa: E402
from stereodiff_jax import xla_flags as _xla_flags  # noqa: E402

# XLA:CPU convolutions through Eigen rather than YNNPACK (1.8x faster training on CPU;
# see xla_flags.py), and XLA:CPU's per-call buffers kept in the heap rather than mapped and
# faulted in on every call (host_memory.py). Both must run before JAX creates its backend.
_xla_flags.apply_defaults()
_host_memory.apply_defaults()
