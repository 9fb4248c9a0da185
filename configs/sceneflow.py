"""Stage 1 of the paper's recipe: Scene Flow pre-training (20 epochs, lr 1e-3 halved at 14/16/18).

    python train.py --config configs/sceneflow.py --workdir runs/sceneflow \
        --config.data.sceneflow_root=/data/sceneflow

Paper (Table 3, 12 reverse steps): Scene Flow test EPE 0.47; 0.51 with the default 4 steps.
"""

from configs import default


def get_config():
    c = default.get_config()
    c.name = "sceneflow"
    return c
