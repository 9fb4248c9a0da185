"""The fine stage (`model.fine_stage`, models/fine_stage.py) trained with the refinement:
weights/small_outdoor3 given a half-resolution step on its finest initial map, started as the
identity, and trained on with the fourth piece's recipe (600 steps, highlights in half of the
outdoor scenes, a cosine from 5e-5), so the fourth piece (configs/small_outdoor4.py) is its
control. The stage itself learns at 20 x the rate (train.fresh_lr_scale), the from-scratch peak
of 1e-3: it starts from zero beside weights being fine-tuned (at 10 x its residual head
had moved by at most 0.006 after 100 steps, and the training losses matched the fourth
piece's to 3 digits). It costs 1.08 x the step (benchmarks/results/step_profile_fine.md).

    python train.py --config configs/small_outdoor_fine.py --workdir runs/outdoor_fine
"""

from configs import small_outdoor4


def get_config():
    c = small_outdoor4.get_config()
    c.name = "small_outdoor_fine"
    c.model.fine_stage = True
    t = c.train
    t.init_fresh = ("fine",)
    t.fresh_lr_scale = 20.0  # the stage at 1e-3, the from-scratch peak (configs/default.py)
    return c
