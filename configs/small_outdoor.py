"""The outdoor recipe: the shipped real-image weights trained on with outdoor scenes mixed in.

Starts from weights/small_real (configs/small_real.py's model) and trains every part on the
same photo-textured scenes with 30 % of the pairs from the "outdoor" family
(stereodiff_jax.data.natural: a road ramping over the scene's range to a horizon, things
standing on it, façades, a driving camera's exposure), at a lower learning rate, since the
weights are trained already. docs/kitti.md says why. weights/small_outdoor is this recipe's
100 training minutes on 2 CPU cores (3,499 of the 4,000 steps, 1.3-2.0 s each; the learning
rate is then at about 9 % of its peak), run in resumable pieces of any length:

    python benchmarks/learning_curve.py --config configs/small_outdoor.py --minutes 100 \\
        --eval_every_minutes 34 --datasets real --workdir runs/outdoor \\
        --out benchmarks/results/learning_curve_outdoor
    python -m stereodiff_jax.cli.weights --checkpoint runs/outdoor --out weights/small_outdoor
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
