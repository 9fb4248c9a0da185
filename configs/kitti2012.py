"""Stage 3 (KITTI 2012): 500 epochs on the 160-pair training split, lr 1e-3 then 1e-4 after 200.

    python train.py --config configs/kitti2012.py --workdir runs/kitti2012 \
        --config.train.init_from=runs/kitti_mix/checkpoints --config.data.kitti2012_root=/data/kitti2012

Paper (Table 4, test server): 2-px 1.78 / 2.31 %, 3-px 1.12 / 1.49 % (Noc / All), mean error
0.4 / 0.5 px.
"""

from configs import kitti2015


def get_config():
    c = kitti2015.get_config()
    c.name = "kitti2012"
    c.data.train = "kitti2012"
    c.data.val = "kitti2012"
    c.data.val_size = 34
    return c
