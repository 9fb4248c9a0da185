"""The full StereoDiffuer configuration of the paper (architecture.md sections 1-2).

Scene Flow pre-training recipe (paper, Implementation Details): batch 6, 256 x 512 random
crops, D = 192, Adam(0.9, 0.999), lr 1e-3 halved at epochs 14, 16 and 18 of 20. Four
reverse steps at indices (800, 355, 88, 0).

    python train.py --config configs/default.py --workdir runs/sceneflow

Parameters: 21.62 M (backbone 3.32 M, regularisation 3.89 M, SAP + attention 0.24 M,
U-Net 14.17 M), checked by tests/test_model.py against architecture.md section 3.
"""

import ml_collections


def get_config() -> ml_collections.ConfigDict:
    c = ml_collections.ConfigDict()
    c.name = "default"
    c.seed = 0

    m = c.model = ml_collections.ConfigDict()
    m.max_disp = 192  # D; a multiple of 64 (the H/16 volume has D/16 planes, halved twice)
    m.volume_max_disp = 0  # ours: the cost volumes' range when wider than D (0: D); test-time probe
    m.stem_channels = 32  # stem convs of the feature extractor
    m.channels = (32, 64, 128, 128)  # layer1..layer4 widths (GwcNet-gc)
    m.blocks = (3, 16, 3, 3)  # BasicBlocks per layer
    m.concat_hidden = 128  # the 3x3 ConvBN of the concat-feature branch
    m.concat_channels = 12  # concat feature width (volume gets 2 x 12)
    m.num_groups = 40  # group-wise correlation groups (320 / 40 = 8 channels each)
    m.gamma_channels = 32  # hourglass width c (c / 2c / 4c)
    m.sap_input = "l4"  # SAP reads layer4 of the left image ("gwc": the 320-ch feature)
    # Spec 1.7 multiplied SSB's o_s by N (resolution invariance); measured harmful: C' grew to
    # hundreds-thousands and the U-Net ignored y. Off: the paper's equation as written.
    m.sap_scale_by_n = False
    m.use_ssb = True  # spatial saliency block (Table 2 ablation)
    m.use_csb = True  # channel saliency block (Table 2 ablation)
    m.attention = "sap"  # S from layer4: "sap" | "none" | "se" | "cbam" | "gc" | "nonlocal" (ablation)
    m.scales = 3  # cost-volume pyramid: 3 (H/16, H/8, H/4), 2 (H/8, H/4), 1 (H/4 only) (ablation)
    m.key_dim = 32  # cross-attention query/key width
    m.num_heads = 4  # cross-attention heads
    m.cond_channels = 32  # channels of C' in the condition (plus 1 for norm(D_ini))
    m.attention_residual = True  # inferred: C' = S + proj(attention) before the last 1x1
    m.cond_norm = "layer"  # ours: per-pixel LayerNorm on C' so the condition stays O(1) ("none")
    m.cond_image = False  # ours: add the left image to the condition (paper: Cat(C', D_ini) only)
    m.cond_dini_detail = False  # ours: add D_ini - box(D_ini) in px at m.detail_radii
    m.detail_radii = (1, 2, 4)
    # ours: add guided - D_ini in px, the initial map through joint bilateral upsampling
    # guided by the left image (regression.guided_upsample; sigma_r in [-1, 1] image units)
    m.cond_dini_guided = False
    m.guided_sigma_r = 0.15
    m.guided_radius = 2
    m.condition = "dini_and_cprime"  # or "dini_only": no SAP / C' ("diffusion without SAP")
    m.refinement = "diffusion"  # or "none" / "cnn" / "convgru" (Table "refinement strategies")
    m.norm = "batch"  # stereo-part normalisation: "batch" (GwcNet, paper) or "group" (tiny batches)
    m.unet_base = 32  # U-Net inner width
    m.unet_mults = (1, 2, 4, 8)  # width multipliers per level (H, H/2, H/4, H/8)
    m.unet_res_blocks = 2  # ResBlocks per encoder level (decoder: + 1)
    m.unet_groups = 16  # GroupNorm groups
    m.time_dim = 32  # sinusoidal embedding width of the schedule index j
    m.time_hidden = 128  # time MLP width
    m.residual_y0 = True  # inferred: y0_hat = norm(D_ini) + U-Net (zero-init last conv)
    m.refine_stride = 1  # the U-Net runs at H / refine_stride (1 = full resolution)
    m.conv3d_impl = "auto"  # "fast" (CPU-friendly equivalent forms), "lax" (XLA's own), "auto" (fast on CPU)
    # "onednn" (3-D) and conv2d_impl = "onednn" (2-D): float32 convolutions on oneDNN, the
    # library PyTorch's CPU convolutions use (pip install -e '.[onednn]'; CPU only); "auto"
    # picks them on a single CPU device where the extension builds (stereodiff_jax/runtime/onednn.py).
    m.conv2d_impl = "auto"  # "auto" | "xla" (XLA's own 2-D convs) | "onednn"
    m.remat = False  # rematerialise hourglasses, U-Net blocks and normalisations (memory)
    m.remat_policy = "nothing"  # what remat keeps: "nothing" | "dots" | "dots_no_batch"
    m.compute_dtype = "float32"  # "bfloat16": convs / matmuls in bf16, float32 islands

    d = c.diffusion = ml_collections.ConfigDict()
    d.num_timesteps = 1000  # T
    d.cosine_s = 0.008  # cosine schedule offset
    d.num_steps = 4  # reverse steps at inference -> indices (0, 88, 355, 800)
    d.single_step = "start"  # n = 1: "start" = (800,) (spec), "formula" = (0,) (literal)
    d.start = "noise"  # sampler start: "noise" (paper) or "dini" (SDEdit-style from D_ini)
    d.clip_y0 = True  # clip y0_hat to [-1, 1] at inference, noise recomputed from it
    d.train_refine_scales = (0, 1, 2)  # scales whose D_ini is refined in training (0=coarsest)
    d.train_noised = "target"  # paper: y^[j] noises y0; "initial" (ours), see train/step.py
    # (h, w) px: the U-Net trains on a random window of each crop, the stereo part on the
    # whole crop (ours; () = the whole crop, the paper's)
    d.train_refine_window = ()
    d.eval_seed = 0  # fixed PRNG seed of the start noise at evaluation

    t = c.train = ml_collections.ConfigDict()
    t.batch_size = 6  # global batch
    t.crop_size = (256, 512)  # random training crop (H, W)
    t.learning_rate = 1e-3
    t.lr_boundaries_epochs = (14, 16, 18)  # epochs at which the lr is multiplied by lr_decay
    t.lr_decay = 0.5
    t.num_epochs = 20
    t.steps_per_epoch = 5909  # 35,454 Scene Flow pairs / batch 6
    t.num_steps = 20 * 5909  # total optimiser steps
    t.lr_schedule = "piecewise"  # "piecewise" (paper: the boundaries above) or "cosine"
    t.warmup_steps = 0  # "cosine" only: linear warm-up steps
    t.lr_final_fraction = 0.0  # "cosine" only: final lr as a fraction of learning_rate
    t.ema_decay = 0.0  # > 0: keep an EMA of the weights and evaluate with it (not in the paper)
    t.loss_weights = (0.5, 0.7, 1.0)  # eta_k, coarsest to finest
    t.init_loss = "mse"  # penalty of the initial terms: "mse" (paper) or "smooth_l1"
    t.refine_loss = "mse"  # penalty of the refined terms: "mse" (paper) or "smooth_l1"
    t.adam_b1 = 0.9
    t.adam_b2 = 0.999
    t.checkpoint_every_steps = 2000
    t.keep_checkpoints = 3
    t.log_every_steps = 50
    t.eval_every_steps = 5000
    t.init_from = ""  # checkpoint folder of the previous stage (params + batch_stats only)
    # Top-level modules that keep their fresh initialisation under init_from, e.g. ("unet",):
    # a new refinement trained on a trained stereo part. The model fields that shape only the
    # refinement and its extra condition channels (checkpoint.REFINEMENT_FIELDS) may then
    # differ from the checkpoint's.
    t.init_fresh = ()
    t.trainable = "all"  # "refinement": update SAP, attention and U-Net only (stereo part held)
    # Those modules' learning rate as a fraction of learning_rate (ours; 1 = one rate, the
    # paper's): Adam's update is linear in the rate, so their updates are scaled.
    t.refine_lr_scale = 1.0

    da = c.data = ml_collections.ConfigDict()
    # Training source: synthetic | sceneflow | kitti2015 | kitti2012 | kitti_mix | tfds
    da.train = "sceneflow"
    da.val = "sceneflow"  # validation source (a split held out from training)
    da.val_size = 16  # pairs used by periodic validation (0 disables it)
    da.sceneflow_root = ""  # folder with FlyingThings3D/, Monkaa/, Driving/
    da.sceneflow_list = ""  # optional GwcNet-style list file (overrides the tree search)
    da.sceneflow_passes = ("frames_finalpass",)
    da.kitti2015_root = ""  # folder with training/ and testing/
    da.kitti2012_root = ""
    da.tfds_name = ""  # a packed dataset (stereodiff_jax.data.tfds_pack)
    da.tfds_dir = ""
    da.synthetic_size = 20000  # procedural pairs in the synthetic training set
    da.synthetic_hw = (320, 640)  # rendered size; random crops of train.crop_size are taken
    da.synthetic_seed = 0  # training scenes; validation uses synthetic_seed + 1
    da.synthetic_object_range = (0.45, 0.95)  # foreground disparities as fractions of D
    da.synthetic_scale_range = (1.0, 1.0)  # training renders at synthetic_hw x s, s in range
    # Ours (the paper trains on Scene Flow / KITTI with crops only): training scenes beyond
    # the base family (synthetic.Variety; 0 = off): the probability of a weak (low-contrast)
    # texture, the objects' slant (fraction of D across a shape) and the probability of a
    # floor-and-wall background. Held-out and validation scenes never use them.
    da.synthetic_low_contrast = 0.0
    da.synthetic_object_slant = 0.0
    da.synthetic_ground = 0.0
    # Ours: strength of a photometric jitter of the training views after the crop (gamma,
    # contrast, brightness shared; per-view colour gains; pipeline.photometric_jitter); 0 =
    # none, the paper's crops-only augmentation.
    da.photometric = 0.0
    # Ours: scenes with natural image statistics (data.train = "natural";
    # stereodiff_jax.data.natural): "objects" (tens of photo-textured surfaces) or
    # "single_image" (one photograph warped through layered disparity), natural_mix the
    # fraction drawn from the other family; rendered at synthetic_hw, natural_size pairs.
    da.natural_family = "objects"
    da.natural_mix = 0.0
    # fraction of pairs from the "outdoor" family (a road ramping over the scene's range to
    # a horizon, things standing on it, façades, a driving camera's exposure), drawn first
    da.natural_outdoor = 0.0
    # probability that an outdoor scene holds specular highlights (wet road, car bodies) that
    # move between the views by their own disparity, not the surface's (natural.SceneSettings)
    da.natural_specular = 0.0
    # a folder of your own photographs to texture the natural scenes with, instead of the
    # bundled ones (every image file under it; "" = the bundled ones)
    da.photos = ""
    da.natural_size = 40000
    da.natural_max_disp_range = (0.3, 0.95)  # each scene's largest disparity, fractions of D
    # Ours: RAFT-Stereo / IGEV augmentations (pipeline.Augment; all 0 = crops only): log2
    # scale range and stretch before the crop; per-view colour strength, blur / noise
    # probability and the probability of occluding patches in the right view after it.
    da.aug_scale = (0.0, 0.0)
    da.aug_stretch = 0.0
    da.aug_color = 0.0
    da.aug_noise_blur = 0.0
    da.aug_eraser = 0.0
    da.worker_count = 0  # grain worker processes (0 = in the training process)
    # Threads that read (render) records ahead of the step inside the training process, and
    # how many records they may hold ready. grain's own defaults (16 threads, 500 records)
    # rendered on 16 threads beside XLA's on a 2-core machine (docs/performance.md).
    da.read_threads = 1
    da.read_buffer = 8
    # Ours: stream positions that read each scene, at shuffled places within 8 x R positions,
    # each with its own crop and augmentations; a generated scene is rendered once for all R
    # (data.pipeline.GlobalOrderSampler). 1: each scene once.
    da.scene_reuse = 1
    return c
