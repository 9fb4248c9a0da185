"""The longer CPU recipe, stage 1 of the shipped weights (weights/small_synthetic; stage 2 is
configs/small_long_refine.py): configs/small.py trained for 1,100 steps (about 30-45 minutes
on 2 CPU cores) instead of the demo's 480, without the guided-upsampling cue.

    python benchmarks/learning_curve.py --config configs/small_long.py --minutes 48 \
        --workdir runs/curve_long_v4 --out benchmarks/results/learning_curve_small_long
"""

from configs import small


def get_config():
    c = small.get_config()
    c.name = "small_long"
    t = c.train
    t.num_steps = 1100
    t.steps_per_epoch = 1100
    t.warmup_steps = 60
    t.ema_decay = 0.998
    t.checkpoint_every_steps = 100
    c.data.synthetic_size = 40000
    # Stage 1 of the shipped weights was trained before the demo recipe took the
    # guided-upsampling cue (model.cond_dini_guided, 2026-12-17); this recipe keeps its
    # condition, so it still reproduces it. Stage 2 adds the cue.
    c.model.cond_dini_guided = False
    return c
