"""Stage 3 (KITTI 2012): 500 epochs on the 160-pair training split, lr 1e-3 then 1e-4 after 200.

    python train.py --config configs/kitti2012.py --workdir runs/kitti2012 \
        --config.train.init_from=runs/kitti_mix/checkpoints --config.data.kitti2012_root=/data/kitti2012

Paper (Table 4, test server): 2-px 1.78 / 2.31 %, 3-px 1.12 / 1.49 % (Noc / All), mean error
0.4 / 0.5 px.
"""

from configs.kitti_mix import kitti_stage


def get_config():
    return kitti_stage("kitti2012", "kitti2012", "kitti2012", 34, 160, 500)
