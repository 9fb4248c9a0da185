"""The grain input pipeline used by training, whatever the source.

Source: any random-access sequence of sample dicts (`datasets.StereoDataset`,
`synthetic.SyntheticStereo`, a packed tfds data source via `tfds_pack.PackedSource`).
Operations: a seeded random crop of the config's size taken at the same place in the left
image, the right image and the disparity (the only augmentation, as in GwcNet), then
fixed-shape batches (drop_remainder). Shuffling is by seed; each JAX process reads its own
shard (`ShardByJaxProcess`); the iterator state (`get_state` / `set_state`) is saved with
every checkpoint, so a resumed run sees exactly the batches an uninterrupted one would.
"""

from __future__ import annotations

from typing import Optional, Sequence

import grain
import numpy as np

TRAIN_KEYS = ("left", "right", "disp", "valid")


def random_crop(sample: dict, crop: Sequence[int], rng: np.random.Generator) -> dict:
    """Crops left/right/disp/valid at one random location; pads (invalid) if too small."""
    ch, cw = int(crop[0]), int(crop[1])
    H, W = sample["left"].shape[:2]
    out = {}
    if H < ch or W < cw:
        ph, pw = max(ch - H, 0), max(cw - W, 0)
        sample = dict(sample)
        for k in TRAIN_KEYS:
            a = sample[k]
            cfg = ((ph, 0), (0, pw)) + ((0, 0),) * (a.ndim - 2)
            sample[k] = np.pad(a, cfg)
        H, W = sample["left"].shape[:2]
    y = int(rng.integers(0, H - ch + 1))
    x = int(rng.integers(0, W - cw + 1))
    for k in TRAIN_KEYS:
        out[k] = np.ascontiguousarray(sample[k][y : y + ch, x : x + cw])
    out["left"] = out["left"].astype(np.uint8)
    out["right"] = out["right"].astype(np.uint8)
    out["disp"] = out["disp"].astype(np.float32)
    out["valid"] = out["valid"].astype(bool)
    return out


class RandomCrop(grain.transforms.RandomMap):
    def __init__(self, crop: Sequence[int]):
        self.crop = tuple(int(c) for c in crop)

    def random_map(self, element: dict, rng: np.random.Generator) -> dict:
        return random_crop(element, self.crop, rng)


def make_train_loader(
    source,
    *,
    batch_size: int,
    crop: Sequence[int],
    seed: int,
    worker_count: int = 0,
    num_epochs: Optional[int] = None,
    shard_by_process: bool = True,
) -> grain.DataLoader:
    """A shuffled, cropped, batched loader over `source` (per-process batch `batch_size`)."""
    if len(source) < 1:
        raise ValueError("the training source is empty")
    shard = (grain.sharding.ShardByJaxProcess(drop_remainder=True) if shard_by_process
             else grain.sharding.NoSharding())
    sampler = grain.samplers.IndexSampler(
        num_records=len(source), shard_options=shard, shuffle=True, num_epochs=num_epochs,
        seed=int(seed))
    return grain.DataLoader(
        data_source=source,
        sampler=sampler,
        operations=[RandomCrop(crop), grain.transforms.Batch(int(batch_size), drop_remainder=True)],
        worker_count=int(worker_count),
    )
