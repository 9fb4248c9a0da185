"""Training: losses, the train state and step, the loop, checkpoints, weights, memory estimates."""
