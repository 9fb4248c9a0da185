"""The CPU-friendly "small" configuration (architecture.md section 4): every component kept.

D = 64, halved widths, fewer blocks, a 3-level U-Net; 2.06 M parameters (backbone 0.379 M,
Gamma 0.980 M, SAP + attention 0.060 M, U-Net 0.639 M). Trains on 128 x 256 crops.

    python train.py --config configs/small.py --workdir runs/small
"""

from configs import default


def get_config():
    c = default.get_config()
    c.name = "small"
    m = c.model
    m.max_disp = 64
    m.stem_channels = 16
    m.channels = (16, 32, 64, 64)
    m.blocks = (1, 3, 1, 1)
    m.concat_channels = 8
    m.num_groups = 20
    m.gamma_channels = 16
    m.key_dim = 16
    m.num_heads = 2
    m.cond_channels = 16
    m.unet_base = 16
    m.unet_mults = (1, 2, 4)
    m.unet_res_blocks = 1
    m.unet_groups = 8
    m.time_dim = 16
    m.time_hidden = 64
    # On 2 CPU cores the three refined maps triple the U-Net cost of a step; the demo refines
    # only the finest scale in training (the option of architecture.md 1.13). The loss keeps
    # all three initial terms. Set (0, 1, 2) for the paper's six-term loss.
    c.diffusion.train_refine_scales = (2,)
    t = c.train
    t.batch_size = 2
    t.crop_size = (128, 256)
    t.lr_boundaries_epochs = ()
    t.num_epochs = 1
    t.steps_per_epoch = 400
    t.num_steps = 400  # the demo budget: about 11 minutes of training on 2 CPU cores
    t.checkpoint_every_steps = 100
    t.log_every_steps = 10
    t.eval_every_steps = 200
    da = c.data
    da.train = "synthetic"
    da.val = "synthetic"
    da.val_size = 4
    da.synthetic_hw = (160, 320)
    return c
