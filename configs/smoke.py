"""The smallest shapes the tests use: the small architecture narrowed further, 64 x 128 crops."""

from configs import small


def get_config():
    c = small.get_config()
    c.name = "smoke"
    m = c.model
    m.stem_channels = 8
    m.channels = (8, 16, 16, 16)
    m.blocks = (1, 1, 1, 1)
    m.concat_hidden = 16
    m.concat_channels = 4
    m.num_groups = 6
    m.gamma_channels = 8
    m.key_dim = 8
    m.num_heads = 2
    m.cond_channels = 8
    m.unet_base = 8
    m.unet_mults = (1, 2)
    m.unet_groups = 4
    m.time_dim = 8
    m.time_hidden = 32
    t = c.train
    t.batch_size = 1
    t.crop_size = (64, 128)
    t.num_steps = 20
    t.warmup_steps = 2
    t.steps_per_epoch = 20
    t.checkpoint_every_steps = 10
    t.log_every_steps = 5
    t.eval_every_steps = 10
    c.data.synthetic_size = 16
    c.data.synthetic_hw = (64, 128)
    c.data.val_size = 1
    return c
