"""The plain-wall piece: weights/small_outdoor2 trained on with plain walls behind the objects.

Two Middlebury 2006 pairs carry a third of the real set's summed error (monopoly 8.2 px,
midd1 4.9 px with small_outdoor2), and there the error is a plain white wall behind the
objects, read 5-30 px too near (monopoly's wall: truth 4.7 px, small_outdoor2 33 px). No
training scene has such a wall: the "objects" and "single_image" backgrounds always wear a
photograph at full contrast, and only objects are ever weakly textured, so the network has
learnt that what cannot be matched is in front. This piece draws half of those scenes with a
plain wall behind a few objects (`data.natural_plain_background`, natural.plain_wall) and
keeps the second piece's outdoor share, from its shipped weights, at a cosine from 5e-5.
900 steps (61 minutes on 2 cores) taught the generated walls (24 held-out scenes with them:
2.213 -> 1.298 px) and moved the real walls back only part of the way (monopoly's from 33.5
to 25.7 px); the whole real set got worse (1.294 -> 1.337 px: lampshade1 and midd1 worse,
monopoly 8.12 -> 7.94), so it was not adopted (docs/experiments.md, "Plain walls"):

    python train.py --config configs/small_plain.py --workdir runs/plain
"""

from configs import small_outdoor2


def get_config():
    c = small_outdoor2.get_config()
    c.name = "small_plain"
    t = c.train
    t.init_from = "weights/small_outdoor2"
    t.learning_rate = 5e-5
    t.num_steps = 900
    t.steps_per_epoch = 900
    t.warmup_steps = 20
    c.data.natural_plain_background = 0.5
    return c
