"""Stage 2: joint fine-tuning on the KITTI 2012 + 2015 training splits (160 + 160 pairs).

300 epochs, lr 1e-3 for the first 200 and 1e-4 after; starts from the Scene Flow checkpoint.

    python train.py --config configs/kitti_mix.py --workdir runs/kitti_mix \
        --config.train.init_from=runs/sceneflow/checkpoints \
        --config.data.kitti2012_root=/data/kitti2012 --config.data.kitti2015_root=/data/kitti2015
"""

from configs import default


def kitti_stage(name: str, train: str, val: str, val_size: int, num_pairs: int, epochs: int):
    """A KITTI fine-tuning stage: lr 1e-3, divided by 10 after epoch 200 (the paper's rule)."""
    c = default.get_config()
    c.name = name
    c.data.train = train
    c.data.val = val
    c.data.val_size = val_size
    t = c.train
    t.num_epochs = epochs
    t.steps_per_epoch = num_pairs // t.batch_size  # full batches per epoch (drop_remainder)
    t.num_steps = t.num_epochs * t.steps_per_epoch
    t.lr_boundaries_epochs = (200,)
    t.lr_decay = 0.1
    t.checkpoint_every_steps = 1000
    t.eval_every_steps = 1000
    return c


def get_config():
    return kitti_stage("kitti_mix", "kitti_mix", "kitti2015", 40, 320, 300)
