"""The outdoor recipe's third piece: weights/small_outdoor2 trained on with 50 % outdoor scenes.

The second piece (configs/small_outdoor2.py: 40 % outdoor, 1,500 steps at a peak of 1e-4)
gained 0.08 px on the whole real set, most of it indoors, and left KITTI 2012 where it was.
This piece tests the share once more (50 %) over a longer cosine, 3,000 steps at the same
peak, run in resumable pieces. The result, weights/small_outdoor3, is better on both KITTI
pairs, ETH3D and generated road scenes and a little worse indoors, so the whole real set
did not improve (1.309 against 1.294 px) and it ships beside the default as the weights for
driving scenes (docs/kitti.md, "The third piece"):

    python train.py --config configs/small_outdoor3.py --workdir runs/outdoor3
"""

from configs import small_outdoor2


def get_config():
    c = small_outdoor2.get_config()
    c.name = "small_outdoor3"
    t = c.train
    t.init_from = "weights/small_outdoor2"
    t.learning_rate = 1e-4
    t.num_steps = 3000
    t.steps_per_epoch = 3000
    t.warmup_steps = 20
    c.data.natural_outdoor = 0.5
    return c
