"""Stage 3 (KITTI 2015): 500 epochs on the 160-pair training split, lr 1e-3 then 1e-4 after 200.

    python train.py --config configs/kitti2015.py --workdir runs/kitti2015 \
        --config.train.init_from=runs/kitti_mix/checkpoints --config.data.kitti2015_root=/data/kitti2015

Paper (Table 4, test server): D1-bg 1.39 %, D1-fg 2.50 %, D1-all 1.57 %; Table 2 (40-pair
validation split): 3-px error 1.52 %.
"""

from configs import default


def get_config():
    c = default.get_config()
    c.name = "kitti2015"
    c.data.train = "kitti2015"
    c.data.val = "kitti2015"
    c.data.val_size = 40
    t = c.train
    t.num_epochs = 500
    t.steps_per_epoch = 160 // 6
    t.num_steps = t.num_epochs * t.steps_per_epoch
    t.lr_boundaries_epochs = (200,)
    t.lr_decay = 0.1
    t.checkpoint_every_steps = 1000
    t.eval_every_steps = 1000
    return c
