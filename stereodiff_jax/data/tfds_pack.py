"""Pack a stereo dataset into a tensorflow-datasets ArrayRecord build (no TensorFlow).

Useful for KITTI-sized sets or remote storage: one file per split, random access through
`tfds.data_source`, decoded back to NumPy. Rules that hold without TensorFlow
(shared/reference/ecosystem.md 3.2): images are stored as PNG bytes (numpy arrays would
need tf.image to encode), multi-dimensional tensors use zlib encoding, the tfds CLI is not
usable, so building goes through this module's Python API.

    from stereodiff_jax.data import datasets, tfds_pack
    tfds_pack.pack({"train": datasets.Kitti2015(root, "train"),
                    "validation": datasets.Kitti2015(root, "val")},
                   name="kitti2015_packed", data_dir="/data/tfds")
    src = tfds_pack.PackedSource("kitti2015_packed", "/data/tfds", "train")
"""

from __future__ import annotations

import os
from typing import Mapping

import cv2
import numpy as np

_FEATURE_KEYS = ("left", "right", "disp", "valid")


def _png(rgb: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(rgb[..., ::-1]))
    if not ok:
        raise ValueError("PNG encoding failed")
    return buf.tobytes()


def _builder_class(name: str, sources: Mapping):
    import tensorflow_datasets as tfds

    class _Packed(tfds.core.GeneratorBasedBuilder):
        VERSION = tfds.core.Version("1.0.0")

        def _info(self):
            return tfds.core.DatasetInfo(
                builder=self,
                description="stereo pairs packed by stereodiff_jax.data.tfds_pack",
                features=tfds.features.FeaturesDict({
                    "left": tfds.features.Image(shape=(None, None, 3)),
                    "right": tfds.features.Image(shape=(None, None, 3)),
                    "disp": tfds.features.Tensor(shape=(None, None), dtype=np.float32,
                                                 encoding="zlib"),
                    "valid": tfds.features.Tensor(shape=(None, None), dtype=np.bool_,
                                                  encoding="zlib"),
                    "id": tfds.features.Text(),
                }),
                disable_shuffling=True,
            )

        def _split_generators(self, dl_manager):
            return {split: self._generate_examples(src) for split, src in sources.items()}

        def _generate_examples(self, src):
            for i in range(len(src)):
                s = src[i]
                key = str(s.get("id", i))
                yield key, {"left": _png(s["left"]), "right": _png(s["right"]),
                            "disp": s["disp"].astype(np.float32), "valid": s["valid"].astype(bool),
                            "id": key}

    _Packed.__name__ = name
    _Packed.name = name
    return _Packed


def pack(sources: Mapping, *, name: str, data_dir: str) -> str:
    """Builds `name` under `data_dir` from {split: source}; returns the build folder."""
    import tensorflow_datasets as tfds

    if not name.isidentifier() or name.lower() != name:
        raise ValueError(f"tfds dataset name must be a lower-case identifier, got {name!r}")
    builder = _builder_class(name, sources)(data_dir=data_dir, file_format="array_record")
    builder.download_and_prepare(download_config=tfds.download.DownloadConfig())
    return os.path.join(data_dir, name, "1.0.0")


class PackedSource:
    """A packed split as a random-access source yielding the training dict convention."""

    def __init__(self, name: str, data_dir: str, split: str):
        import tensorflow_datasets as tfds

        path = os.path.join(data_dir, name)
        if not os.path.isdir(path):
            raise FileNotFoundError(f"packed dataset: expected the folder {path}, which does "
                                    f"not exist (build it with tfds_pack.pack)")
        self._src = tfds.data_source(name, data_dir=data_dir, split=split)
        self._repr = f"PackedSource({name!r}, {os.path.abspath(data_dir)!r}, {split!r})"

    def __repr__(self) -> str:
        return self._repr

    def __len__(self) -> int:
        return len(self._src)

    def __getitem__(self, i: int) -> dict:
        r = self._src[int(i)]
        out = {k: np.asarray(r[k]) for k in _FEATURE_KEYS}
        out["id"] = r["id"].decode() if isinstance(r["id"], bytes) else str(r["id"])
        return out
