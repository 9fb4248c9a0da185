"""The outdoor recipe's fifth piece: the fourth piece (configs/small_outdoor4.py, exported to
runs/w_outdoor4) trained on for 900 more steps with the same highlights.

The fourth piece's 600 steps took a quarter of the highlights' cost away (0.138 -> 0.103 px
on the 24 held-out outdoor scenes) while its learning rate decayed to 5 % of 5e-5; this piece
asks whether a longer run at the same rate takes more of it, and whether KITTI and the whole
real set follow. It did not: the highlights' cost 0.103 -> 0.099 px, KITTI 2012 0.853 ->
0.871, KITTI 2015 1.285 -> 1.266, the whole real set 1.315 -> 1.336 px; not shipped
(docs/kitti.md, "The fifth piece"). It needs the fourth piece's run first:

    python train.py --config configs/small_outdoor4.py --workdir runs/outdoor4
    python -m stereodiff_jax.cli.weights --checkpoint runs/outdoor4 --out runs/w_outdoor4
    python train.py --config configs/small_outdoor5.py --workdir runs/outdoor5
"""

from configs import small_outdoor4


def get_config():
    c = small_outdoor4.get_config()
    c.name = "small_outdoor5"
    t = c.train
    t.init_from = "runs/w_outdoor4"
    t.num_steps = 900
    t.steps_per_epoch = 900
    return c
