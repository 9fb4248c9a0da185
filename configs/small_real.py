"""The real-image recipe: the shipped small model trained on natural image statistics.

Starts from the shipped weights (weights/small_synthetic, configs/small.py's architecture)
and trains every part on scenes textured with photographs (`stereodiff_jax.data.natural`:
half FlyingThings-like "objects" scenes, half Watson et al.'s single-image stereo), with
the RAFT-Stereo / IGEV augmentations (scale and stretch, per-view colour, blur, noise,
occluding patches). Each scene draws its own largest disparity in 0.2-0.95 D, so both
Middlebury 2001's 14-28 px and KITTI's full range (after the evaluation's rescaling to
0.94 D) are in the training distribution.

A budget of hours on 2 CPU cores, meant to run in pieces: 8,000 steps of about 1.6-2.1 s
(the model step alone moves between 1.3 and 2.1 s on this host; the loop adds 5-18 %,
docs/performance.md "Where a training second goes"), so 3.5-4.5 hours, where the scene
rendering of earlier code made it 2.8 s a step (about 6.2 hours). The learning-curve script
resumes the run and the curve, and scores the real set at intervals.

    python benchmarks/learning_curve.py --config configs/small_real.py --minutes 70 \\
        --eval_every_minutes 15 --workdir runs/real --out benchmarks/results/learning_curve_real
"""

from configs import small, small_natural


def get_config():
    c = small_natural.get_config()  # the natural data and augmentations
    c.name = "small_real"
    # the network of the weights it fine-tunes, whole: configs/small.py's (three U-Net
    # levels), not the demo's (four); only the data comes from small_natural
    c.model = small.get_config().model
    t = c.train
    t.init_from = "weights/small_synthetic"
    t.init_fresh = ()
    t.trainable = "all"
    t.learning_rate = 5e-4  # a fine-tune of trained weights: half configs/small.py's peak (1e-3)
    t.num_steps = 8000
    t.steps_per_epoch = 8000
    t.warmup_steps = 50
    t.ema_decay = 0.998
    t.checkpoint_every_steps = 50
    c.data.natural_size = 100000
    c.data.scene_reuse = 1  # each scene once, as the shipped weights were trained
    return c
