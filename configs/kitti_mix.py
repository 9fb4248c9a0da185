"""Stage 2: joint fine-tuning on the KITTI 2012 + 2015 training splits (160 + 160 pairs).

300 epochs, lr 1e-3 for the first 200 and 1e-4 after; starts from the Scene Flow checkpoint.

    python train.py --config configs/kitti_mix.py --workdir runs/kitti_mix \
        --config.train.init_from=runs/sceneflow/checkpoints \
        --config.data.kitti2012_root=/data/kitti2012 --config.data.kitti2015_root=/data/kitti2015
"""

from configs import default


def get_config():
    c = default.get_config()
    c.name = "kitti_mix"
    c.data.train = "kitti_mix"
    c.data.val = "kitti2015"
    c.data.val_size = 40
    t = c.train
    t.num_epochs = 300
    t.steps_per_epoch = 320 // 6  # 53 full batches of 6 per epoch (drop_remainder)
    t.num_steps = t.num_epochs * t.steps_per_epoch
    t.lr_boundaries_epochs = (200,)
    t.lr_decay = 0.1
    t.checkpoint_every_steps = 1000
    t.eval_every_steps = 1000
    return c
