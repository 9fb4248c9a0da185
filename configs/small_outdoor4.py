"""The outdoor recipe's fourth piece: weights/small_outdoor3 trained on with specular highlights
in half of the outdoor scenes (`data.natural_specular`).

Highlights that move by their own disparity cost small_outdoor3 0.14 px on the generated
outdoor scenes (0.868 -> 1.006 px, the same 24 scenes with and without them; SGBM 2.371 ->
2.541; benchmarks/results/outdoor_specular_heldout.md). This piece asks whether training on
them closes that gap: 600 steps (about half an hour on 2 cores) at the third piece's share
of outdoor scenes and a cosine from 5e-5. It took a quarter of it away (the highlights'
cost 0.138 -> 0.103 px; the plain scenes 0.868 -> 0.853) and moved both KITTI pairs by
0.01-0.03 px; not shipped (docs/kitti.md, "The fourth piece"):

    python train.py --config configs/small_outdoor4.py --workdir runs/outdoor4
"""

from configs import small_outdoor3


def get_config():
    c = small_outdoor3.get_config()
    c.name = "small_outdoor4"
    t = c.train
    t.init_from = "weights/small_outdoor3"
    t.learning_rate = 5e-5
    t.num_steps = 600
    t.steps_per_epoch = 600
    t.warmup_steps = 20
    c.data.natural_specular = 0.5
    return c
