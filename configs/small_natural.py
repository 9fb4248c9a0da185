"""The demo recipe on natural image statistics (`make demo`): configs/small.py's model with a
fourth U-Net level and its schedule, trained from scratch on photo-textured scenes instead
of the procedural noise textures, for 600 steps that read each scene twice, at twice the
peak learning rate (2e-3).

The fourth level puts the U-Net's self-attention at H/8 instead of H/4: over four pairs of
runs (two seeds, two machines) the real set ties the three-level network (2.752 vs 2.722
px), Motorcycle is better in all four, the step costs 0.93x and
the real set's evaluation 0.5-0.7x (docs/experiments.md).
Each scene read twice (`data.scene_reuse = 2`, each use its own crop and augmentations)
halves the rendering, which the loop paid almost in full beside the step: 480 steps took
0.87-0.88x the training time at the same score within the seeds' spread, and 600 of them
take about the time 480 took: real set 2.326 / 2.834 / 2.856 px at seeds 0 / 1 / 2
against 2.908 / 2.794 / 3.232, Motorcycle better with every seed (docs/experiments.md).
The peak learning rate of 2e-3 (configs/small.py's 1e-3) trains a better stereo part in
the same steps: real set 2.221 / 2.281 / 2.263 px at seeds 0 / 1 / 2 against 2.326 / 2.834
/ 2.856, every held-out set better with every seed (docs/experiments.md).
The shipped weights and the recipes that fine-tune them keep configs/small.py's three
levels and read each scene once.

Half FlyingThings-like "objects" scenes, half single-image stereo (stereodiff_jax.data.natural),
each scene's largest disparity in 0.2-0.95 D, with the RAFT-Stereo / IGEV augmentations;
the same data as configs/small_real.py, which fine-tunes the shipped weights for hours.

    python -m stereodiff_jax.cli.demo --config configs/small_natural.py --out runs/demo
"""

from configs import small


def get_config():
    c = small.get_config()
    c.name = "small_natural"
    c.model.unet_mults = (1, 2, 4, 4)  # the self-attention at H/8
    c.train.num_steps = 600  # 480 steps of configs/small.py's budget, plus what reuse saves
    c.train.learning_rate = 2e-3  # twice configs/small.py's peak: better with every seed
    da = c.data
    da.train = "natural"
    da.val = "natural"
    da.natural_family = "objects"
    da.natural_mix = 0.5
    da.natural_size = 40000
    da.natural_max_disp_range = (0.2, 0.95)
    da.synthetic_hw = (192, 384)  # larger than the crop, so a downscaled scene still fills it
    da.aug_scale = (-0.3, 0.3)
    da.aug_stretch = 0.1
    da.aug_color = 0.5
    da.aug_noise_blur = 0.3
    da.aug_eraser = 0.3
    da.scene_reuse = 2  # each scene rendered once for two crops
    return c
