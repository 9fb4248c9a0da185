"""File lists and sample loading for Scene Flow, KITTI 2012/2015, Middlebury, ETH3D and a
folder of real pairs.

Every dataset is a sequence of `Sample` records (paths and metadata) with a `load(i)` that
reads one pair into a dict of NumPy arrays:

    left, right  uint8 [H, W, 3]           disp   float32 [H, W] (0 where invalid)
    valid        bool [H, W] (all GT)      noc    bool [H, W] (non-occluded GT), optional
    obj_map      uint8 [H, W] (KITTI 2015: 0 background, > 0 foreground cars), optional
    id           str                       ndisp  int (Middlebury / ETH3D calib), optional

Layouts (shared/reference/ecosystem.md section 1):

  Scene Flow  <root>/{FlyingThings3D,Monkaa,Driving}/<pass>/... per-subset trees, or a
              GwcNet-style 3-column list file `left right disparity` relative to <root>.
              Train = FT3D TRAIN + Monkaa + Driving (35,454 pairs), test = FT3D TEST (4,370).
  KITTI 2015  <root>/training/{image_2,image_3,disp_occ_0,disp_noc_0,obj_map}/NNNNNN_10.png
  KITTI 2012  <root>/training/{colored_0,colored_1,disp_occ,disp_noc}/NNNNNN_10.png
  Middlebury  MiddEval3 <root>/training<F|H|Q>/<Scene>/{im0,im1}.png, disp0GT.pfm,
              mask0nocc.png, calib.txt; 2014 full scenes <root>/<Scene>-perfect/disp0.pfm
  ETH3D       <root>/two_view_training/<scene>/{im0,im1}.png + <root>/two_view_training_gt/
              <scene>/{disp0GT.pfm, mask0nocc.png}
  real pairs  <root>/<pair>/{im0.png, im1.png, disp0GT.pfm, [mask0nocc.png], [meta.json]}

A missing folder or file raises FileNotFoundError naming the path that was expected.
"""

from __future__ import annotations

import dataclasses
import glob
import os
from importlib import resources
from typing import Optional, Sequence

import cv2
import numpy as np

from stereodiff_jax.data import io


@dataclasses.dataclass(frozen=True)
class Sample:
    id: str
    left: str
    right: str
    disp: Optional[str] = None
    noc: Optional[str] = None
    obj_map: Optional[str] = None
    calib: Optional[str] = None
    disp_format: str = "pfm"  # "pfm" | "kitti"
    noc_format: str = "kitti"  # "kitti" (a disparity PNG) | "mask" (255 = non-occluded)


def _need_dir(path: str, what: str) -> str:
    if not os.path.isdir(path):
        raise FileNotFoundError(f"{what}: expected the folder {path}, which does not exist")
    return path


def _need_file(path: str, what: str) -> str:
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{what}: expected the file {path}, which does not exist")
    return path


def _check_size(mask: np.ndarray, image: np.ndarray, mask_path: str, image_path: str,
                what: str) -> None:
    if mask.shape[:2] != image.shape[:2]:
        raise io.StereoIOError(f"{mask_path}: {what} is {mask.shape[1]} x {mask.shape[0]}, but "
                               f"the image {image_path} is {image.shape[1]} x {image.shape[0]} "
                               f"(width x height)")


class StereoDataset:
    """A list of samples with a loader; indexable, so it can feed a grain MapDataset."""

    name = "stereo"

    def __init__(self, samples: Sequence[Sample]):
        self.samples = list(samples)
        if not self.samples:
            raise FileNotFoundError(f"{self.name}: no samples found")

    def __len__(self) -> int:
        return len(self.samples)

    def __getitem__(self, i: int) -> dict:
        return self.load(i)

    def __repr__(self) -> str:
        # Stable across processes: grain stores it with the iterator state and compares it
        # on restore (an address-based repr would refuse every resume).
        first = self.samples[0].left if self.samples else ""
        return f"{type(self).__name__}(n={len(self.samples)}, first={first!r})"

    def load(self, i: int) -> dict:
        s = self.samples[i]
        left, right = io.read_stereo_pair(s.left, s.right)
        out = {"left": left, "right": right, "id": s.id}
        if s.disp is not None:
            if s.disp_format == "kitti":
                disp, valid = io.read_kitti_disparity(s.disp)
            else:
                disp = io.read_pfm(s.disp)
                if disp.ndim == 3:
                    disp = disp[..., 0]
                valid = np.isfinite(disp) & (disp > 0)
                disp = np.where(valid, disp, 0.0).astype(np.float32)
            if disp.shape != left.shape[:2]:
                raise io.StereoIOError(f"{s.disp}: disparity is {disp.shape}, image "
                                       f"{s.left} is {left.shape[:2]}")
            out["disp"], out["valid"] = disp, valid
        if s.noc is not None:
            if s.noc_format == "kitti":
                _, noc = io.read_kitti_disparity(s.noc)
            else:
                m = cv2.imdecode(np.fromfile(s.noc, np.uint8), cv2.IMREAD_UNCHANGED)
                if m is None:
                    raise io.StereoIOError(f"{s.noc}: not a readable mask image")
                noc = (m if m.ndim == 2 else m[..., 0]) == 255
            _check_size(noc, left, s.noc, s.left, "mask")
            out["noc"] = noc & out.get("valid", True)
        if s.obj_map is not None:
            m = cv2.imdecode(np.fromfile(s.obj_map, np.uint8), cv2.IMREAD_UNCHANGED)
            if m is None:
                raise io.StereoIOError(f"{s.obj_map}: not a readable object map")
            out["obj_map"] = m if m.ndim == 2 else m[..., 0]
            _check_size(out["obj_map"], left, s.obj_map, s.left, "object map")
        if s.calib is not None:
            cal = io.read_calib(s.calib)
            if "ndisp" in cal:
                out["ndisp"] = int(cal["ndisp"])
        return out


# ----------------------------------------------------------------------------- Scene Flow


class SceneFlow(StereoDataset):
    """FlyingThings3D / Monkaa / Driving from the per-subset trees, or from a list file.

    Args:
      root: the folder holding FlyingThings3D/, Monkaa/, Driving/ (tree mode) or the list
        file's root.
      split: "train" (FT3D TRAIN + Monkaa + Driving) or "test" (FT3D TEST).
      passes: image passes, e.g. ("frames_finalpass",) or both passes.
      list_file: a GwcNet-style `left right disparity` file (paths relative to root).
      disparity_folder: name of the disparity tree (peers differ: "disparity" or
        "frames_disparity").
    """

    name = "sceneflow"

    def __init__(self, root: str, split: str = "train", passes=("frames_finalpass",),
                 list_file: Optional[str] = None, disparity_folder: str = "disparity"):
        if split not in ("train", "test"):
            raise ValueError(f"Scene Flow split must be 'train' or 'test', got {split!r}")
        if list_file is not None:
            samples = _read_list_file(root, list_file, "pfm")
        else:
            samples = []
            _need_dir(root, "Scene Flow root")
            subsets = [("FlyingThings3D", "TRAIN" if split == "train" else "TEST")]
            if split == "train":
                subsets += [("Monkaa", None), ("Driving", None)]
            for subset, ft_split in subsets:
                for p in passes:
                    base = _need_dir(os.path.join(root, subset, p), f"Scene Flow {subset} {p}")
                    if subset == "FlyingThings3D":
                        pattern = os.path.join(_need_dir(os.path.join(base, ft_split),
                                                         f"FlyingThings3D {ft_split}"),
                                               "*", "*", "left", "*.png")
                    elif subset == "Monkaa":
                        pattern = os.path.join(base, "*", "left", "*.png")
                    else:
                        pattern = os.path.join(base, "*", "*", "*", "left", "*.png")
                    for left in sorted(glob.glob(pattern)):
                        rel = os.path.relpath(left, os.path.join(root, subset, p))
                        right = _swap_view(left)
                        disp = os.path.join(root, subset, disparity_folder,
                                            os.path.splitext(rel)[0] + ".pfm")
                        samples.append(Sample(id=f"{subset}/{p}/{rel}", left=left, right=right,
                                              disp=disp))
        super().__init__(samples)


def _swap_view(left_path: str) -> str:
    parts = left_path.split(os.sep)
    idx = len(parts) - 1 - parts[::-1].index("left")
    parts[idx] = "right"
    return os.sep.join(parts)


def _read_list_file(root: str, list_file: str, disp_format: str) -> list[Sample]:
    _need_file(list_file, "stereo list file")
    samples = []
    with open(list_file) as f:
        for lineno, line in enumerate(f, 1):
            cols = line.split()
            if not cols:
                continue
            if len(cols) not in (2, 3):
                raise ValueError(f"{list_file}:{lineno}: expected 2 or 3 columns "
                                 f"(left right [disparity]), got {len(cols)}")
            paths = [os.path.join(root, c) for c in cols]
            samples.append(Sample(id=cols[0], left=paths[0], right=paths[1],
                                  disp=paths[2] if len(cols) == 3 else None,
                                  disp_format=disp_format))
    return samples


# ---------------------------------------------------------------------------------- KITTI


def _strip_comments(text: str) -> str:
    return "\n".join(line.split("#", 1)[0] for line in text.splitlines())


class _Kitti(StereoDataset):
    folders: dict = {}
    val_split_file = ""
    num_train = 0

    def __init__(self, root: str, split: str = "train", ids: Optional[Sequence[int]] = None):
        if split not in ("train", "val", "all", "test"):
            raise ValueError(f"{self.name} split must be train, val, all or test, got {split!r}")
        sub = "testing" if split == "test" else "training"
        base = _need_dir(os.path.join(root, sub), f"{self.name} {sub}")
        f = self.folders
        for key in ("left", "right") + (() if split == "test" else ("occ", "noc")):
            _need_dir(os.path.join(base, f[key]), f"{self.name} {key}")
        if ids is None:
            if split == "test":
                ids = sorted(int(os.path.basename(p)[:6]) for p in
                             glob.glob(os.path.join(base, f["left"], "*_10.png")))
            else:
                val = set(self.val_ids())
                every = range(self.num_train)
                ids = [i for i in every if (i in val) == (split == "val") or split == "all"]
        samples = []
        for i in ids:
            name = f"{i:06d}_10.png"
            s = dict(id=f"{i:06d}", left=_need_file(os.path.join(base, f["left"], name), self.name),
                     right=_need_file(os.path.join(base, f["right"], name), self.name))
            if split != "test":
                s["disp"] = _need_file(os.path.join(base, f["occ"], name), self.name)
                s["noc"] = _need_file(os.path.join(base, f["noc"], name), self.name)
                if "obj" in f:
                    s["obj_map"] = _need_file(os.path.join(base, f["obj"], name), self.name)
            samples.append(Sample(disp_format="kitti", noc_format="kitti", **s))
        super().__init__(samples)

    @classmethod
    def val_ids(cls) -> list[int]:
        text = resources.files("stereodiff_jax.data").joinpath("splits", cls.val_split_file).read_text()
        return [int(t) for t in _strip_comments(text).split()]


class Kitti2015(_Kitti):
    """KITTI 2015 stereo (200 training pairs); val = the 40 ids in splits/kitti2015_val.txt."""

    name = "kitti2015"
    folders = {"left": "image_2", "right": "image_3", "occ": "disp_occ_0", "noc": "disp_noc_0",
               "obj": "obj_map"}
    val_split_file = "kitti2015_val.txt"
    num_train = 200


class Kitti2012(_Kitti):
    """KITTI 2012 stereo (194 training pairs); val = the 34 ids in splits/kitti2012_val.txt."""

    name = "kitti2012"
    folders = {"left": "colored_0", "right": "colored_1", "occ": "disp_occ", "noc": "disp_noc"}
    val_split_file = "kitti2012_val.txt"
    num_train = 194


# ------------------------------------------------------------------ Middlebury and ETH3D


class Middlebury(StereoDataset):
    """MiddEval3 (`layout="eval3"`, resolution F/H/Q) or 2014 full scenes (`layout="2014"`)."""

    name = "middlebury"

    def __init__(self, root: str, layout: str = "eval3", resolution: str = "H",
                 split: str = "training", scenes: Optional[Sequence[str]] = None):
        if layout == "eval3":
            if resolution not in ("F", "H", "Q"):
                raise ValueError(f"Middlebury resolution must be F, H or Q, got {resolution!r}")
            base = _need_dir(os.path.join(root, f"{split}{resolution}"), "MiddEval3")
            names = scenes or sorted(os.listdir(base))
            gt = "disp0GT.pfm"
        elif layout == "2014":
            base = _need_dir(root, "Middlebury 2014")
            names = scenes or sorted(d for d in os.listdir(base) if d.endswith("-perfect"))
            gt = "disp0.pfm"
        else:
            raise ValueError(f"Middlebury layout must be 'eval3' or '2014', got {layout!r}")
        samples = []
        for sc in names:
            d = _need_dir(os.path.join(base, sc), "Middlebury scene")
            disp = os.path.join(d, gt)
            noc = os.path.join(d, "mask0nocc.png")
            samples.append(Sample(
                id=sc, left=_need_file(os.path.join(d, "im0.png"), "Middlebury"),
                right=_need_file(os.path.join(d, "im1.png"), "Middlebury"),
                disp=disp if (split == "training" or os.path.isfile(disp)) else None,
                noc=noc if os.path.isfile(noc) else None, noc_format="mask",
                calib=_need_file(os.path.join(d, "calib.txt"), "Middlebury")))
            if samples[-1].disp is not None:
                _need_file(samples[-1].disp, "Middlebury ground truth")
        super().__init__(samples)


class ETH3D(StereoDataset):
    """ETH3D two-view (grey images, expanded to RGB). Accepts two_view_test or _testing."""

    name = "eth3d"

    def __init__(self, root: str, split: str = "training"):
        if split == "training":
            img_root = _need_dir(os.path.join(root, "two_view_training"), "ETH3D")
            gt_root = _need_dir(os.path.join(root, "two_view_training_gt"), "ETH3D ground truth")
        else:
            cands = [os.path.join(root, n) for n in ("two_view_test", "two_view_testing")]
            img_root = next((c for c in cands if os.path.isdir(c)), None)
            if img_root is None:
                raise FileNotFoundError(f"ETH3D: expected the folder {cands[0]} (or {cands[1]})")
            gt_root = None
        samples = []
        for sc in sorted(os.listdir(img_root)):
            d = os.path.join(img_root, sc)
            kw = {}
            if gt_root is not None:
                g = _need_dir(os.path.join(gt_root, sc), "ETH3D ground truth scene")
                kw = dict(disp=_need_file(os.path.join(g, "disp0GT.pfm"), "ETH3D"),
                          noc=_need_file(os.path.join(g, "mask0nocc.png"), "ETH3D"),
                          noc_format="mask")
            samples.append(Sample(id=sc, left=_need_file(os.path.join(d, "im0.png"), "ETH3D"),
                                  right=_need_file(os.path.join(d, "im1.png"), "ETH3D"),
                                  calib=os.path.join(d, "calib.txt")
                                  if os.path.isfile(os.path.join(d, "calib.txt")) else None, **kw))
        super().__init__(samples)

    def load(self, i: int) -> dict:
        import warnings

        with warnings.catch_warnings():  # ETH3D is grey by design; expanding it is expected
            warnings.filterwarnings("ignore", message=".*grayscale image expanded.*")
            return super().load(i)


# ------------------------------------------------------------------ a folder of pairs


class RealPairs(StereoDataset):
    """A folder of pair folders, each `im0.png`, `im1.png`, `disp0GT.pfm` (inf or 0 = no
    ground truth), optionally `mask0nocc.png` (255 = non-occluded) and `meta.json` (its
    "dataset" names the benchmark the pair comes from). The project's real evaluation set,
    `../shared/data/real/`, has this layout; so does any pair exported from MiddEval3.

    Each loaded sample also carries "dataset" (meta.json's, else "unknown") and "gt_max"
    (the largest valid ground-truth disparity), which the rescaling protocol of
    `evaluation.evaluate_source(rescale=True)` needs.
    """

    name = "real"

    def __init__(self, root: str, scenes: Optional[Sequence[str]] = None):
        _need_dir(root, "real pairs")
        names = sorted(n for n in os.listdir(root) if os.path.isdir(os.path.join(root, n)))
        if scenes is not None:
            missing = sorted(set(scenes) - set(names))
            if missing:
                raise FileNotFoundError(f"real pairs: no folder {missing[0]!r} in {root}")
            names = [n for n in names if n in set(scenes)]
        samples, self.datasets = [], {}
        for n in names:
            d = os.path.join(root, n)
            if not os.path.isfile(os.path.join(d, "im0.png")):
                continue  # not a pair folder (a README's assets, say)
            noc = os.path.join(d, "mask0nocc.png")
            samples.append(Sample(
                id=n, left=os.path.join(d, "im0.png"),
                right=_need_file(os.path.join(d, "im1.png"), f"real pair {n}"),
                disp=_need_file(os.path.join(d, "disp0GT.pfm"), f"real pair {n}"),
                noc=noc if os.path.isfile(noc) else None, noc_format="mask"))
            self.datasets[n] = _meta_dataset(os.path.join(d, "meta.json"))
        if not samples:
            raise FileNotFoundError(f"real pairs: no folder in {root} holds an im0.png")
        super().__init__(samples)

    def load(self, i: int) -> dict:
        out = super().load(i)
        out["dataset"] = self.datasets[out["id"]]
        out["gt_max"] = float(out["disp"][out["valid"]].max()) if out["valid"].any() else 0.0
        return out


def _meta_dataset(path: str) -> str:
    if not os.path.isfile(path):
        return "unknown"
    import json

    try:
        with open(path) as f:
            return str(json.load(f).get("dataset", "unknown"))
    except (OSError, ValueError) as e:
        raise io.StereoIOError(f"{path}: not a readable JSON file ({e})") from None


# --------------------------------------------------------------------- the bundled pair


class BundledMiddlebury(StereoDataset):
    """skimage's Middlebury 2014 Motorcycle pair (741 x 500, inf = no ground truth)."""

    name = "middlebury_motorcycle"

    def __init__(self):
        self.samples = [Sample(id="motorcycle", left="", right="")]

    def load(self, i: int) -> dict:
        if i != 0:
            raise IndexError(i)
        import skimage.data

        left, right, disp = skimage.data.stereo_motorcycle()
        valid = np.isfinite(disp) & (disp > 0)
        return {"left": left, "right": right, "id": "motorcycle",
                "disp": np.where(valid, disp, 0).astype(np.float32), "valid": valid}
