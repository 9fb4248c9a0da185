"""The grain input pipeline used by training, whatever the source.

Source: any random-access sequence of sample dicts (`datasets.StereoDataset`,
`synthetic.SyntheticStereo`, a packed tfds data source via `tfds_pack.PackedSource`).
Operations: a seeded random crop of the config's size taken at the same place in the left
image, the right image and the disparity (by default the only augmentation, as in GwcNet),
optionally a photometric jitter of the two views (`photometric_jitter`; ours, off in both
configs) and the RAFT-Stereo / IGEV augmentations (`Augment`: scale and stretch before the
crop, per-view colour, blur, noise and occluding patches after it), then fixed-shape batches (drop_remainder). Shuffling is by seed over ONE global
stream of examples (`GlobalOrderSampler`): with P processes and a per-process batch b,
global batch t is stream positions [t b P, (t + 1) b P) whatever P is, and each position's
crop is seeded by the position, so 1 process and P processes train on the same global
batches. The iterator state (`get_state` / `set_state`, one per process) is saved with every
checkpoint, so a resumed run sees exactly the batches an uninterrupted one would.

Scene reuse (`scene_reuse` R > 1, data.scene_reuse): the stream reads each record R times,
at R positions within one block of `REUSE_BLOCK` x R positions, each position with its own
crop and augmentations; a small cache in front of the source (`CachedScenes`) renders a
generated scene once for its R uses. For generated sources rendering is most of the data's
cost (docs/performance.md), so this divides it by about R.
"""

from __future__ import annotations

import collections
import dataclasses
import sys
import threading
from typing import Optional, Sequence

import cv2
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


def spatial_augment(sample: dict, rng: np.random.Generator, *, scale: tuple = (0.0, 0.0),
                    stretch: float = 0.0) -> dict:
    """Resizes the pair by sx = 2^(u + v), sy = 2^u with u ~ U(scale), v ~ U(-stretch,
    stretch) (RAFT-Stereo's scale and stretch), the disparity multiplied by sx.

    Images are resized bilinearly, disparity and validity with nearest sampling (no mixed
    values across depth edges); a `noc` mask is dropped (the crop does not keep it)."""
    u = float(rng.uniform(*scale)) if scale[1] > scale[0] else float(scale[0])
    v = float(rng.uniform(-stretch, stretch)) if stretch > 0 else 0.0
    sx, sy = 2.0 ** (u + v), 2.0 ** u
    H, W = sample["left"].shape[:2]
    w, h = max(8, int(round(W * sx))), max(8, int(round(H * sy)))
    if (w, h) == (W, H):
        return sample
    out = dict(sample)
    out.pop("noc", None)
    for k in ("left", "right"):
        out[k] = cv2.resize(sample[k], (w, h), interpolation=cv2.INTER_LINEAR)
    d = cv2.resize(sample["disp"].astype(np.float32), (w, h), interpolation=cv2.INTER_NEAREST)
    out["disp"] = d * np.float32(w / W)
    out["valid"] = cv2.resize(sample["valid"].astype(np.uint8), (w, h),
                              interpolation=cv2.INTER_NEAREST) > 0
    return out


def view_augment(sample: dict, rng: np.random.Generator, *, color: float = 0.0,
                 noise_blur: float = 0.0, eraser: float = 0.0) -> dict:
    """What differs between two real cameras, applied per view (RAFT-Stereo / IGEV style).

    color s > 0: per view, brightness x U(1 - 0.4 s, 1 + 0.4 s), contrast about the view's
      mean x U(1 - 0.4 s, 1 + 0.4 s), saturation x U(1 - s, 1 + 0.4 s), a hue rotation of
      U(-0.16 s, 0.16 s) turns, gamma 2^U(-0.3 s, 0.3 s); the two views draw their own values
      (asymmetric), as RAFT-Stereo does with probability 0.2, here always.
    noise_blur p: per view with probability p a Gaussian blur (sigma U(0.3, 1.5) px), and
      with probability p Gaussian noise (sigma U(1, 8) grey levels).
    eraser p: with probability p, 1-2 rectangles (1/16 to 1/4 of the crop's sides) of the
      right view replaced by its mean colour (RAFT-Stereo's occluding patches).
    Geometry (disparity, validity) is untouched.
    """
    out = dict(sample)
    for key in ("left", "right"):
        x = sample[key].astype(np.float32)
        if color > 0:
            c = float(color)
            x = x * np.float32(rng.uniform(1 - 0.4 * c, 1 + 0.4 * c))
            m = x.mean()
            x = (x - m) * np.float32(rng.uniform(1 - 0.4 * c, 1 + 0.4 * c)) + m
            g = x.mean(-1, keepdims=True)
            x = g + (x - g) * np.float32(rng.uniform(max(1 - c, 0.0), 1 + 0.4 * c))
            x = _rotate_hue(x, float(rng.uniform(-0.16 * c, 0.16 * c)) * 2 * np.pi)
            x = 255.0 * np.power(np.clip(x, 0, 255) / 255.0,
                                 np.float32(2.0 ** rng.uniform(-0.3 * c, 0.3 * c)))
        if noise_blur > 0:
            if rng.uniform() < noise_blur:
                x = cv2.GaussianBlur(x, (0, 0), float(rng.uniform(0.3, 1.5)))
            if rng.uniform() < noise_blur:
                x = x + rng.normal(0, rng.uniform(1, 8), x.shape).astype(np.float32)
        if key == "right" and eraser > 0 and rng.uniform() < eraser:
            H, W = x.shape[:2]
            mean = x.reshape(-1, 3).mean(0)
            for _ in range(int(rng.integers(1, 3))):
                h = int(rng.uniform(H / 16, H / 4))
                w = int(rng.uniform(W / 16, W / 4))
                y0, x0 = int(rng.integers(0, H - h + 1)), int(rng.integers(0, W - w + 1))
                x[y0:y0 + h, x0:x0 + w] = mean
        out[key] = np.clip(np.round(x), 0, 255).astype(np.uint8)
    return out


def _rotate_hue(x: np.ndarray, angle: float) -> np.ndarray:
    """Rotates the colours of x [..., 3] about the grey axis by `angle` radians."""
    if angle == 0.0:
        return x
    k = np.ones(3) / np.sqrt(3.0)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    R = np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * (K @ K)  # Rodrigues
    return (x @ R.T.astype(np.float32)).astype(np.float32)


@dataclasses.dataclass(frozen=True)
class Augment:
    """The training augmentation switches (config.data.aug_*; all zero: crops only)."""

    scale: tuple = (0.0, 0.0)
    stretch: float = 0.0
    color: float = 0.0
    noise_blur: float = 0.0
    eraser: float = 0.0

    def __post_init__(self):
        lo, hi = (float(v) for v in self.scale)
        if not (-2.0 <= lo <= hi <= 2.0):
            raise ValueError(f"aug_scale {self.scale} must be a log2 range lo <= hi in [-2, 2]")
        if not 0.0 <= float(self.stretch) <= 1.0:
            raise ValueError(f"aug_stretch {self.stretch} must be in [0, 1] (log2 units)")
        if float(self.color) < 0:
            raise ValueError(f"aug_color {self.color} must be >= 0")
        for name in ("noise_blur", "eraser"):
            if not 0.0 <= float(getattr(self, name)) <= 1.0:
                raise ValueError(f"aug_{name} = {getattr(self, name)} is a probability in [0, 1]")

    @property
    def spatial(self) -> bool:
        return tuple(self.scale) != (0.0, 0.0) or self.stretch > 0

    @property
    def views(self) -> bool:
        return self.color > 0 or self.noise_blur > 0 or self.eraser > 0


class SpatialAugment(grain.transforms.RandomMap):
    def __init__(self, aug: Augment):
        self.aug = aug

    def random_map(self, element: dict, rng: np.random.Generator) -> dict:
        return spatial_augment(element, rng, scale=tuple(self.aug.scale),
                               stretch=float(self.aug.stretch))


class ViewAugment(grain.transforms.RandomMap):
    def __init__(self, aug: Augment):
        self.aug = aug

    def random_map(self, element: dict, rng: np.random.Generator) -> dict:
        return view_augment(element, rng, color=float(self.aug.color),
                            noise_blur=float(self.aug.noise_blur), eraser=float(self.aug.eraser))


REUSE_BLOCK = 8  # distinct records per block of the stream when each is read several times


class CachedScenes:
    """`source` with its last `capacity` records kept, so a record read again soon (scene
    reuse) is not rendered again. Transparent: the same records, the same repr; the arrays
    it hands out are read-only (an operation that wrote into one would change the next use).
    Each process, and each grain worker process, keeps its own cache, so a record whose uses
    fall to two of them is rendered by both."""

    def __init__(self, source, capacity: int):
        if int(capacity) < 1:
            raise ValueError(f"CachedScenes needs capacity >= 1, got {capacity}")
        self._source = source
        self._capacity = int(capacity)
        self._lock = threading.Lock()
        self._scenes: collections.OrderedDict = collections.OrderedDict()

    def __len__(self) -> int:
        return len(self._source)

    def __repr__(self) -> str:
        return repr(self._source)

    def __getstate__(self):  # to a worker process: no lock, an empty cache
        return {"source": self._source, "capacity": self._capacity}

    def __setstate__(self, state):
        self.__init__(state["source"], state["capacity"])

    def __getitem__(self, key):
        key = int(key)
        with self._lock:
            scene = self._scenes.get(key)
            if scene is not None:
                self._scenes.move_to_end(key)
        if scene is None:
            scene = dict(self._source[key])
            for v in scene.values():
                if isinstance(v, np.ndarray):
                    v.setflags(write=False)
            with self._lock:
                self._scenes[key] = scene
                while len(self._scenes) > self._capacity:
                    self._scenes.popitem(last=False)
        return dict(scene)


class GlobalOrderSampler:
    """A shuffled, repeating stream of record keys that does not depend on the process count.

    grain's `IndexSampler` shards the records first and shuffles each shard, so the data a
    run sees changes with the number of processes. Here the permutation (one per epoch, by
    `seed`) is over all records, and the data loader asks process p of P for the stream
    positions p, p + P, p + 2P, ... (its `shard_options`), so P processes with per-process
    batch b read exactly the positions one process with batch b P reads. The crop of a
    position is seeded by `seed + position`, as `IndexSampler` does; with one process the
    stream equals `IndexSampler(shuffle=True, seed=seed)`'s.

    reuse R > 1: position p reads the record of ordinal b B + pi_b(p mod B R) mod B in that
    order, b = p // (B R), B = REUSE_BLOCK, pi_b a permutation of the block's B R slots seeded
    by (seed, b): each record R times within one block, in shuffled slots, an epoch R times
    as long. The crop and augmentations stay seeded by the position.
    """

    def __init__(self, num_records: int, *, seed: int,
                 shard_options: grain.sharding.ShardOptions, num_epochs: Optional[int] = None,
                 reuse: int = 1):
        if num_records < 1:
            raise ValueError(f"GlobalOrderSampler needs at least one record, got {num_records}")
        if int(reuse) < 1:
            raise ValueError(f"data.scene_reuse = {reuse} must be >= 1 (1: each record once)")
        self._num_records = int(num_records)
        self._seed = int(seed)
        self._shard_options = shard_options  # read by grain.DataLoader
        self._num_epochs = num_epochs
        self._reuse = int(reuse)
        self._max_index = (None if num_epochs is None
                           else int(num_epochs) * self._num_records * self._reuse)
        self._keys = grain.MapDataset.range(self._num_records).shuffle(seed=self._seed)

    def __len__(self) -> int:
        return sys.maxsize if self._max_index is None else self._max_index

    def __repr__(self) -> str:
        # Stored with the iterator state and compared on restore: it names the shard, so a
        # process cannot restore another process's position.
        reuse = f", reuse={self._reuse}" if self._reuse != 1 else ""
        return (f"GlobalOrderSampler(num_records={self._num_records}, seed={self._seed}, "
                f"shard_options={self._shard_options!r}, num_epochs={self._num_epochs}{reuse})")

    def ordinal(self, index: int) -> int:
        """The place in the shuffled record order that stream position `index` reads."""
        if self._reuse == 1:
            return int(index)
        block, slot = divmod(int(index), REUSE_BLOCK * self._reuse)
        slots = np.random.default_rng([self._seed, block]).permutation(REUSE_BLOCK * self._reuse)
        return block * REUSE_BLOCK + int(slots[slot]) % REUSE_BLOCK

    def __getitem__(self, index: int) -> grain.RecordMetadata:
        if index < 0 or (self._max_index is not None and index >= self._max_index):
            raise IndexError(f"stream position {index} outside [0, {self._max_index})")
        rng = np.random.Generator(np.random.Philox(key=self._seed + int(index)))
        return grain.RecordMetadata(index=int(index),
                                    record_key=int(self._keys[self.ordinal(index)]), rng=rng)


def make_train_loader(
    source,
    *,
    batch_size: int,
    crop: Sequence[int],
    seed: int,
    worker_count: int = 0,
    read_threads: int = 1,
    read_buffer: int = 8,
    num_epochs: Optional[int] = None,
    shard_by_process: bool = True,
    shard: Optional[grain.sharding.ShardOptions] = None,
    photometric: float = 0.0,
    augment: Optional["Augment"] = None,
    scene_reuse: int = 1,
) -> grain.DataLoader:
    """A shuffled, cropped, batched loader over `source` (per-process batch `batch_size`).

    photometric: strength of `photometric_jitter` after the crop (0: none).
    augment: `Augment` switches: the spatial part before the crop, the per-view part after.

    read_threads, read_buffer: threads that read records (for generated sources: render
    scenes) ahead of the consumer, and the records they may hold ready (grain's
    `ReadOptions`; 0 threads: read when asked). The batches do not depend on them.
    scene_reuse: how many stream positions read each record (`GlobalOrderSampler`'s reuse),
    the source behind a `CachedScenes` that holds two blocks' records.
    shard: this loader's part of the global stream; by default this JAX process's
    (`ShardByJaxProcess`), or none with `shard_by_process=False`.
    """
    if len(source) < 1:
        raise ValueError("the training source is empty")
    if int(read_threads) < 0 or int(read_buffer) < 1:
        raise ValueError(f"data.read_threads = {read_threads} must be >= 0 and "
                         f"data.read_buffer = {read_buffer} >= 1")
    if shard is None:
        shard = (grain.sharding.ShardByJaxProcess(drop_remainder=True) if shard_by_process
                 else grain.sharding.NoSharding())
    sampler = GlobalOrderSampler(len(source), seed=int(seed), shard_options=shard,
                                 num_epochs=num_epochs, reuse=int(scene_reuse))
    if int(scene_reuse) > 1:
        source = CachedScenes(source, 2 * REUSE_BLOCK)
    return grain.DataLoader(
        data_source=source,
        sampler=sampler,
        operations=([SpatialAugment(augment)] if augment is not None and augment.spatial else [])
        + [RandomCrop(crop)]
        + ([PhotometricJitter(photometric)] if float(photometric) > 0 else [])
        + ([ViewAugment(augment)] if augment is not None and augment.views else [])
        + [grain.transforms.Batch(int(batch_size), drop_remainder=True)],
        worker_count=int(worker_count),
        read_options=grain.ReadOptions(num_threads=int(read_threads),
                                       prefetch_buffer_size=int(read_buffer)),
    )
