"""The grain input pipeline used by training, whatever the source.

Source: any random-access sequence of sample dicts (`datasets.StereoDataset`,
`synthetic.SyntheticStereo`, a packed tfds data source via `tfds_pack.PackedSource`).
Operations: a seeded random crop of the config's size taken at the same place in the left
image, the right image and the disparity (by default the only augmentation, as in GwcNet),
optionally a photometric jitter of the two views (`photometric_jitter`; ours, off in both
configs), then fixed-shape batches (drop_remainder). Shuffling is by seed over ONE global
stream of examples (`GlobalOrderSampler`): with P processes and a per-process batch b,
global batch t is stream positions [t b P, (t + 1) b P) whatever P is, and each position's
crop is seeded by the position, so 1 process and P processes train on the same global
batches. The iterator state (`get_state` / `set_state`, one per process) is saved with every
checkpoint, so a resumed run sees exactly the batches an uninterrupted one would.
"""

from __future__ import annotations

import sys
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


def photometric_jitter(sample: dict, strength: float, rng: np.random.Generator) -> dict:
    """Colour changes of both views, partly shared and partly asymmetric (strength s > 0).

    Shared by the views: a gamma exp(U(-0.2 s, 0.2 s)), a contrast U(1 - 0.3 s, 1 + 0.3 s)
    about mid-grey and a brightness offset U(-20 s, 20 s) grey levels. Per view and colour
    channel: a gain U(1 - 0.1 s, 1 + 0.1 s), so the views differ as cameras with their own
    exposure and white balance do. Geometry (disparity, validity) is untouched.
    """
    s = float(strength)
    gamma = float(np.exp(rng.uniform(-0.2 * s, 0.2 * s)))
    contrast = float(rng.uniform(1 - 0.3 * s, 1 + 0.3 * s))
    offset = float(rng.uniform(-20 * s, 20 * s))
    gains = rng.uniform(1 - 0.1 * s, 1 + 0.1 * s, (2, 3)).astype(np.float32)
    out = dict(sample)
    for v, key in enumerate(("left", "right")):
        x = sample[key].astype(np.float32) / 255.0
        x = 255.0 * np.power(x, gamma)
        x = (x - 127.5) * contrast + 127.5 + offset
        out[key] = np.clip(np.round(x * gains[v]), 0, 255).astype(np.uint8)
    return out


class PhotometricJitter(grain.transforms.RandomMap):
    def __init__(self, strength: float):
        if not float(strength) > 0:
            raise ValueError(f"photometric strength must be > 0, got {strength}")
        self.strength = float(strength)

    def random_map(self, element: dict, rng: np.random.Generator) -> dict:
        return photometric_jitter(element, self.strength, rng)


class GlobalOrderSampler:
    """A shuffled, repeating stream of record keys that does not depend on the process count.

    grain's `IndexSampler` shards the records first and shuffles each shard, so the data a
    run sees changes with the number of processes. Here the permutation (one per epoch, by
    `seed`) is over all records, and the data loader asks process p of P for the stream
    positions p, p + P, p + 2P, ... (its `shard_options`), so P processes with per-process
    batch b read exactly the positions one process with batch b P reads. The crop of a
    position is seeded by `seed + position`, as `IndexSampler` does; with one process the
    stream equals `IndexSampler(shuffle=True, seed=seed)`'s.
    """

    def __init__(self, num_records: int, *, seed: int,
                 shard_options: grain.sharding.ShardOptions, num_epochs: Optional[int] = None):
        if num_records < 1:
            raise ValueError(f"GlobalOrderSampler needs at least one record, got {num_records}")
        self._num_records = int(num_records)
        self._seed = int(seed)
        self._shard_options = shard_options  # read by grain.DataLoader
        self._num_epochs = num_epochs
        self._max_index = None if num_epochs is None else int(num_epochs) * self._num_records
        self._keys = grain.MapDataset.range(self._num_records).shuffle(seed=self._seed)

    def __len__(self) -> int:
        return sys.maxsize if self._max_index is None else self._max_index

    def __repr__(self) -> str:
        # Stored with the iterator state and compared on restore: it names the shard, so a
        # process cannot restore another process's position.
        return (f"GlobalOrderSampler(num_records={self._num_records}, seed={self._seed}, "
                f"shard_options={self._shard_options!r}, num_epochs={self._num_epochs})")

    def __getitem__(self, index: int) -> grain.RecordMetadata:
        if index < 0 or (self._max_index is not None and index >= self._max_index):
            raise IndexError(f"stream position {index} outside [0, {self._max_index})")
        rng = np.random.Generator(np.random.Philox(key=self._seed + int(index)))
        return grain.RecordMetadata(index=int(index), record_key=int(self._keys[int(index)]),
                                    rng=rng)


def make_train_loader(
    source,
    *,
    batch_size: int,
    crop: Sequence[int],
    seed: int,
    worker_count: int = 0,
    num_epochs: Optional[int] = None,
    shard_by_process: bool = True,
    shard: Optional[grain.sharding.ShardOptions] = None,
    photometric: float = 0.0,
) -> grain.DataLoader:
    """A shuffled, cropped, batched loader over `source` (per-process batch `batch_size`).

    photometric: strength of `photometric_jitter` after the crop (0: none).

    shard: this loader's part of the global stream; by default this JAX process's
    (`ShardByJaxProcess`), or none with `shard_by_process=False`.
    """
    if len(source) < 1:
        raise ValueError("the training source is empty")
    if shard is None:
        shard = (grain.sharding.ShardByJaxProcess(drop_remainder=True) if shard_by_process
                 else grain.sharding.NoSharding())
    sampler = GlobalOrderSampler(len(source), seed=int(seed), shard_options=shard,
                                 num_epochs=num_epochs)
    return grain.DataLoader(
        data_source=source,
        sampler=sampler,
        operations=[RandomCrop(crop)]
        + ([PhotometricJitter(photometric)] if float(photometric) > 0 else [])
        + [grain.transforms.Batch(int(batch_size), drop_remainder=True)],
        worker_count=int(worker_count),
    )
