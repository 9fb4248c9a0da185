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
    # Start the sampler from norm(D_ini) noised to index 800 (what training saw there: 0.305 of
    # the signal) rather than pure noise; measured 1.865 vs 1.988 px after one step.
    c.diffusion.start = "dini"
    # Training noises the initial map, not the target (ours): y^[j] =
    # q_sample(norm(D_ini), j), so the U-Net never learns to read the target out of y, which
    # at inference holds its own estimate. Frozen-stereo probe (held-out EPE, initial 1.436):
    # noised target 1.393 after 1 step / 1.507 after 4; noised target + the sampler's own
    # chain for half the examples 1.353 / 1.340; noised initial map 1.315 / 1.312.
    c.diffusion.train_noised = "initial"
    # The CPU recipe; the paper leaves all of these open. GroupNorm: batch 2 gives
    # BatchNorm 16 values per channel at the hourglass bottleneck and running averages that
    # do not match training's batch statistics.
    m.norm = "group"
    # The condition also carries the left image (full resolution): C' is H/4 upsampled, so
    # without it the U-Net has no cue of where an edge lies within 4 px. Not the paper's.
    m.cond_image = True
    # ... and the initial map's local detail in pixels (D_ini - box(D_ini) at radii 1, 2, 4;
    # ours): in norm(D_ini) a 1 px error is 1/32 unit, which no refiner learned to
    # read (benchmarks/refiner_probe.py, CNN refiner: 1.436 -> 1.436 px without, 1.352 with).
    m.cond_dini_detail = True
    # ... and the initial map through joint bilateral upsampling guided by the left image, as
    # guided - D_ini in px (ours; the initial map itself stays bilinear, the
    # paper's): the refinement's cue of where each depth step lies inside the 4 px ramp
    # bilinear upsampling makes of it. Demo recipe, step 480, held-out edge / non-edge gains
    # of the refined map over the initial one: +1.59 / +0.16, +1.25 / +0.08, +0.46 / +0.05 px
    # (our generator / second generator / Motorcycle; seed 1: +1.74 / +0.17, +1.33 / +0.22,
    # +0.57 / +0.05), against +0.03 / +0.09, +0.03 / +0.04, +0.01 / +0.05 without it.
    m.cond_dini_guided = True
    # Other condition channels, targets and training inputs were measured and not adopted:
    # docs/experiments.md.
    t = c.train
    t.batch_size = 2
    t.crop_size = (128, 256)
    t.lr_boundaries_epochs = ()
    t.num_epochs = 1
    t.steps_per_epoch = 480
    t.num_steps = 480  # the procedural recipe's budget (the demo, small_natural, runs 600)
    t.lr_schedule = "cosine"  # warm-up then cosine decay over the short budget
    t.warmup_steps = 30
    t.lr_final_fraction = 0.05
    t.ema_decay = 0.995  # evaluate with EMA weights (decay warmed up as (1 + t) / (10 + t))
    t.init_loss = "smooth_l1"
    t.refine_loss = "smooth_l1"
    t.checkpoint_every_steps = 60
    t.log_every_steps = 10
    t.eval_every_steps = 0  # the learning-curve script evaluates; the demo evaluates at the end
    da = c.data
    da.train = "synthetic"
    da.val = "synthetic"
    da.val_size = 4
    da.synthetic_hw = (160, 320)
    # Foreground disparities kept inside what the finest scale can regress (its last plane is
    # 60 px at D = 64) and scenes rendered at 0.8-1.25x so crops show several zooms.
    da.synthetic_object_range = (0.4, 0.85)
    da.synthetic_scale_range = (0.8, 1.25)
    return c
