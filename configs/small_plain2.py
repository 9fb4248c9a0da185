"""The second plain-wall piece: plain walls with plain objects in front of them.

The first (configs/small_plain.py, 900 steps of plain walls behind textured objects from
weights/small_outdoor2) taught the generated walls but also that plain means far: the real
walls moved back only part of the way (monopoly's from 33.5 to 25.7 px, truth 4.7) and the
plain white lampshade of lampshade1 was pushed back with them (1.445 -> 1.775 px). Here each
object in front of a plain wall is plain too with probability 1/2
(`data.natural_plain_objects`), so plain surfaces are as often in front as behind and only
the occlusion geometry at their borders tells their depth. The rest is the first piece's,
at 600 steps (42 minutes on 2 cores). The real set got worse again (1.294 -> 1.353 px:
monopoly 8.12 -> 8.14, midd1 4.37 -> 5.00, lampshade1 1.45 -> 1.69), so it was not adopted
(docs/experiments.md, "Plain objects in front of plain walls"):

    python train.py --config configs/small_plain2.py --workdir runs/plain2
"""

from configs import small_plain


def get_config():
    c = small_plain.get_config()
    c.name = "small_plain2"
    t = c.train
    t.num_steps = 600
    t.steps_per_epoch = 600
    c.data.natural_plain_objects = 0.5
    return c
