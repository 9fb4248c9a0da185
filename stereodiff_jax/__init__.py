"""stereodiff-jax: a JAX/Flax implementation of StereoDiffuer.

The package by stage (imports point down this list only):
  runtime/      CPU settings (XLA flags, malloc) and the oneDNN convolution extension
  data/         file formats, datasets, scene generators, input pipelines (NumPy only)
  depth/        calibration files, depth in metres, point clouds (PLY), the rectification
                check (NumPy + OpenCV only)
  diffusion/    noise schedule, reverse sampler, the training input's degradations
  models/       the Flax Linen network: features, cost volumes, aggregation, SAP,
                cross-attention, condition, U-Net
  config        configs/*.py files -> the typed pieces the code uses
  inference     predict a disparity map from a pair (any size)
  evaluation/   metrics, benchmark scoring, diagnostics, uncertainty, baselines, figures
  train/        losses, train state and step, the loop, checkpoints, weights, memory estimates
  export        a trained model as a serialized JAX program
  cli/          the command-line tools: train, evaluate, demo, ablations, weights

Importing the package changes no global state; see `stereodiff_jax.runtime.configure_cpu`.
"""

__version__ = "0.1.0"
