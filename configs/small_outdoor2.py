"""The outdoor recipe's second piece: weights/small_outdoor trained on with 40 % outdoor scenes.

configs/small_outdoor.py (30 % of the pairs from the "outdoor" family) ended with its
learning rate at about 9 % of its peak and the real set still improving by 0.01-0.03 px per
half hour. This piece starts from its shipped weights, raises the outdoor share to 40 % (the
KITTI pairs are where the set's error is) and runs a fresh warm-up and cosine over 1,500
steps at half the first piece's peak. Whether it ships is decided on the whole real set,
indoor pairs included (docs/kitti.md, "The outdoor recipe"):

    python train.py --config configs/small_outdoor2.py --workdir runs/outdoor2
"""

from configs import small_outdoor


def get_config():
    c = small_outdoor.get_config()
    c.name = "small_outdoor2"
    t = c.train
    t.init_from = "weights/small_outdoor"
    t.learning_rate = 1e-4
    t.num_steps = 1500
    t.steps_per_epoch = 1500
    t.warmup_steps = 20
    c.data.natural_outdoor = 0.4
    return c
