"""Stage 2 of the shipped weights (weights/small_synthetic): a fresh diffusion U-Net with the
demo recipe's guided-upsampling cue (model.cond_dini_guided), trained for 400 steps on the
stereo part of the longer recipe (configs/small_long.py), which stays as it was.

    python train.py --config configs/small_long.py --workdir runs/small_long
    python train.py --config configs/small_long_refine.py --workdir runs/small_long_refine
    python -m stereodiff_jax.cli.weights --checkpoint runs/small_long_refine --out weights/small_synthetic

The shipped weights were made with train.init_from = the previous weights/small_synthetic
(commit 2767a78, the EMA weights of a configs/small_long.py run) and
benchmarks/learning_curve.py, which trains the same run and scores it on the held-out sets
(README, "The longer recipe"). The stereo part is held, SAP and the cross-attention train on
from stage 1's values, the U-Net starts fresh (its stem takes the cue's extra channel).
Training the same recipe from scratch for 1,100 steps (configs/small_long.py with the cue)
fitted our generator better (0.74 px) and the second generator worse (4.55 px): README.
"""

from configs import small


def get_config():
    c = small.get_config()  # the demo recipe: the cue on, 480-step cosine schedule
    c.name = "small_long_refine"
    t = c.train
    t.init_from = "runs/small_long"
    t.init_fresh = ("unet",)
    t.trainable = "refinement"
    t.num_steps = 400
    return c
