"""The outdoor recipe: the shipped real-image weights trained on with outdoor scenes mixed in.

Starts from weights/small_real (configs/small_real.py's model) and trains every part on the
same photo-textured scenes with 30 % of the pairs from the "outdoor" family
(stereodiff_jax.data.natural: a road ramping over the scene's range to a horizon, things
standing on it, façades, a driving camera's exposure), at a lower learning rate, since the
weights are trained already. docs/kitti.md says why. A budget of hours on 2 CPU cores
(4,000 steps, 2.0-2.5 s each), run in resumable pieces:

    python benchmarks/learning_curve.py --config configs/small_outdoor.py --minutes 25 \\
        --eval_every_minutes 25 --datasets real --workdir runs/outdoor \\
        --out benchmarks/results/learning_curve_outdoor
"""

from configs import small_real


def get_config():
    c = small_real.get_config()
    c.name = "small_outdoor"
    t = c.train
    t.init_from = "weights/small_real"
    t.learning_rate = 2e-4
    t.num_steps = 4000
    t.steps_per_epoch = 4000
    t.warmup_steps = 20
    c.data.natural_outdoor = 0.3
    return c
