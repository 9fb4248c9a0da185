"""The diffusion: noise schedule, reverse sampler and the training input's degradations."""
