"""Stage 3 (KITTI 2015): 500 epochs on the 160-pair training split, lr 1e-3 then 1e-4 after 200.

    python train.py --config configs/kitti2015.py --workdir runs/kitti2015 \
        --config.train.init_from=runs/kitti_mix/checkpoints --config.data.kitti2015_root=/data/kitti2015

Paper (Table 4, test server): D1-bg 1.39 %, D1-fg 2.50 %, D1-all 1.57 %; Table 2 (40-pair
validation split): 3-px error 1.52 %.
"""

from configs.kitti_mix import kitti_stage


def get_config():
    return kitti_stage("kitti2015", "kitti2015", "kitti2015", 40, 160, 500)
