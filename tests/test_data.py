"""Loaders on tiny trees in the real layouts, the synthetic set, the grain pipeline, tfds."""

import collections
import os
import warnings

import cv2
import grain
import numpy as np
import pytest

from stereodiff_jax.data import datasets, io, pipeline, tfds_pack
from stereodiff_jax.data.synthetic import SyntheticStereo, Variety, render_scene

RNG = np.random.default_rng(0)
IMG_H, IMG_W = 6, 10


def _img(path, grey=False):
    os.makedirs(os.path.dirname(path), exist_ok=True)
    a = RNG.integers(0, 256, (IMG_H, IMG_W) if grey else (IMG_H, IMG_W, 3)).astype(np.uint8)
    cv2.imwrite(str(path), a)


def _kitti_disp(path, value):
    os.makedirs(os.path.dirname(path), exist_ok=True)
    d = np.full((IMG_H, IMG_W), value, np.float32)
    d[0, 0] = 0  # one invalid pixel
    io.write_kitti_disparity(path, d)


def _pfm(path, value):
    os.makedirs(os.path.dirname(path), exist_ok=True)
    d = np.full((IMG_H, IMG_W), value, np.float32)
    d[0, 0] = np.inf
    io.write_pfm(path, d)


@pytest.fixture(scope="module")
def kitti15(tmp_path_factory):
    root = tmp_path_factory.mktemp("kitti2015")
    for i in range(200):
        n = f"{i:06d}_10.png"
        _img(root / "training" / "image_2" / n)
        _img(root / "training" / "image_3" / n)
        _kitti_disp(root / "training" / "disp_occ_0" / n, 10.0 + i / 256)
        _kitti_disp(root / "training" / "disp_noc_0" / n, 10.0 + i / 256)
        obj = np.zeros((IMG_H, IMG_W), np.uint8)
        obj[:, 5:] = 1
        os.makedirs(root / "training" / "obj_map", exist_ok=True)
        cv2.imwrite(str(root / "training" / "obj_map" / n), obj)
    return root


def test_kitti2015_splits_and_sample(kitti15):
    train = datasets.Kitti2015(str(kitti15), "train")
    val = datasets.Kitti2015(str(kitti15), "val")
    assert len(train) == 160 and len(val) == 40
    ids = {s.id for s in train.samples} | {s.id for s in val.samples}
    assert len(ids) == 200  # a partition of the 200 training pairs
    assert val.samples[1].id == "000005"  # every 5th id, as splits/kitti2015_val.txt says
    s = val[1]
    assert s["left"].shape == (IMG_H, IMG_W, 3) and s["left"].dtype == np.uint8
    assert not s["valid"][0, 0] and s["valid"][1, 1]
    assert s["disp"][1, 1] == pytest.approx(10.0 + 5 / 256)
    assert s["obj_map"][:, 5:].all() and not s["obj_map"][:, :5].any()
    assert s["noc"].sum() == s["valid"].sum()
    assert repr(val) == repr(datasets.Kitti2015(str(kitti15), "val"))  # grain compares it


def test_kitti_missing_folders_name_the_path(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"training"):
        datasets.Kitti2015(str(tmp_path), "train")
    (tmp_path / "training" / "image_2").mkdir(parents=True)
    with pytest.raises(FileNotFoundError, match=r"image_3"):
        datasets.Kitti2015(str(tmp_path), "train")
    with pytest.raises(FileNotFoundError, match=r"colored_0"):
        datasets.Kitti2012(str(tmp_path), "val")


def test_kitti2012_val_split_ids():
    ids = datasets.Kitti2012.val_ids()
    assert ids == list(range(160, 194)) and len(ids) == 34


def test_sceneflow_tree_and_list_file(tmp_path):
    r = tmp_path
    ft = ("FlyingThings3D", "frames_finalpass", "TRAIN/A/0000", "0006")
    mk = ("Monkaa", "frames_finalpass", "a_rain_of_stones_x2", "0000")
    dr = ("Driving", "frames_finalpass", "15mm_focallength/scene_forwards/fast", "0001")
    te = ("FlyingThings3D", "frames_finalpass", "TEST/B/0001", "0010")
    for sub, p, mid, frame in (ft, mk, dr, te):
        for view in ("left", "right"):
            _img(r / sub / p / mid / view / f"{frame}.png")
        _pfm(r / sub / "disparity" / mid / "left" / f"{frame}.pfm", 33.0)
    train = datasets.SceneFlow(str(r), "train")
    test = datasets.SceneFlow(str(r), "test")
    assert len(train) == 3 and len(test) == 1
    s = train[0]
    assert s["disp"][1, 1] == 33.0 and not s["valid"][0, 0] and s["disp"][0, 0] == 0
    lst = r / "list.txt"
    lst.write_text("FlyingThings3D/frames_finalpass/TEST/B/0001/left/0010.png "
                   "FlyingThings3D/frames_finalpass/TEST/B/0001/right/0010.png "
                   "FlyingThings3D/disparity/TEST/B/0001/left/0010.pfm\n")
    via_list = datasets.SceneFlow(str(r), "test", list_file=str(lst))
    np.testing.assert_array_equal(via_list[0]["left"], test[0]["left"])
    with pytest.raises(FileNotFoundError, match="Monkaa"):
        os.rename(r / "Monkaa", r / "Monkaa_moved")
        datasets.SceneFlow(str(r), "train")


def test_middlebury_eval3_and_eth3d(tmp_path):
    sc = tmp_path / "MiddEval3" / "trainingH" / "Teddy"
    _img(sc / "im0.png")
    _img(sc / "im1.png")
    _pfm(sc / "disp0GT.pfm", 20.0)
    mask = np.full((IMG_H, IMG_W), 255, np.uint8)
    mask[:, :3] = 128  # occluded
    cv2.imwrite(str(sc / "mask0nocc.png"), mask)
    (sc / "calib.txt").write_text("ndisp=64\nbaseline=100.0\ndoffs=0\n")
    mb = datasets.Middlebury(str(tmp_path / "MiddEval3"), resolution="H")
    s = mb[0]
    assert s["ndisp"] == 64 and s["id"] == "Teddy"
    assert not s["noc"][:, :3].any() and s["noc"][1:, 3:].all()
    e = tmp_path / "eth3d"
    _img(e / "two_view_training" / "delivery_area_1l" / "im0.png", grey=True)
    _img(e / "two_view_training" / "delivery_area_1l" / "im1.png", grey=True)
    _pfm(e / "two_view_training_gt" / "delivery_area_1l" / "disp0GT.pfm", 5.0)
    cv2.imwrite(str(e / "two_view_training_gt" / "delivery_area_1l" / "mask0nocc.png"), mask)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # ETH3D's grey images are expanded silently
        s = datasets.ETH3D(str(e))[0]
    assert s["left"].shape == (IMG_H, IMG_W, 3)
    with pytest.raises(FileNotFoundError, match="two_view_test"):
        datasets.ETH3D(str(e), "test")
    cv2.imwrite(str(sc / "mask0nocc.png"), mask[:, :-1])  # one column short
    with pytest.raises(io.StereoIOError, match=r"Teddy/mask0nocc\.png: mask is 9 x 6, but the "
                                               r"image .*im0\.png is 10 x 6"):
        datasets.Middlebury(str(tmp_path / "MiddEval3"), resolution="H")[0]


def test_bundled_middlebury():
    s = datasets.BundledMiddlebury()[0]
    assert s["left"].shape == (500, 741, 3) and s["disp"].shape == (500, 741)
    assert 0.9 < s["valid"].mean() < 1.0 and np.all(s["disp"][~s["valid"]] == 0)


def _warp_errors(s, offsets=(-1.0, 0.0, 1.0)):
    """Median |left - right(x - d - off)| over pixels the warp keeps inside the frame."""
    l, r, d = s["left"].astype(np.float32), s["right"].astype(np.float32), s["disp"]
    ys, xs = np.mgrid[0:d.shape[0], 0:d.shape[1]].astype(np.float32)
    errs = []
    for off in offsets:
        w = cv2.remap(r, xs - d - off, ys, cv2.INTER_LINEAR)
        m = (xs - d - off) > 1
        errs.append(float(np.median(np.abs(l - w).mean(-1)[m])))
    return errs


def test_synthetic_is_deterministic_and_geometrically_exact():
    ds = SyntheticStereo(size=3, height=64, width=128, max_disp=64.0, seed=5)
    a, b = ds[1], SyntheticStereo(size=3, height=64, width=128, max_disp=64.0, seed=5)[1]
    for k in ("left", "right", "disp"):
        np.testing.assert_array_equal(a[k], b[k])
    assert not np.array_equal(ds[0]["left"], ds[1]["left"])
    s = render_scene(7, 64, 128, 64.0)
    assert 0 < s["disp"].min() and s["disp"].max() < 64 * 0.95
    errs = _warp_errors(s)  # warping the right view by the GT disparity fits best
    assert errs[1] < 0.6 * min(errs[0], errs[2]), errs
    with pytest.raises(IndexError):
        ds[3]


class _PositionSource:
    """Disparity encodes the pixel position, so a crop's location can be read back."""

    def __len__(self):
        return 5

    def __repr__(self):
        return "PositionSource()"

    def __getitem__(self, i):
        H, W = 20, 30
        pos = (np.arange(H)[:, None] * 100 + np.arange(W)[None, :]).astype(np.float32)
        img = np.stack([pos % 256] * 3, -1).astype(np.uint8)
        return {"left": img, "right": img, "disp": pos + 10000 * i, "valid": np.ones((H, W), bool),
                "id": str(i)}


def test_pipeline_crops_consistently_and_resumes():
    loader = pipeline.make_train_loader(_PositionSource(), batch_size=2, crop=(8, 16), seed=3)
    it = iter(loader)
    first = [next(it) for _ in range(3)]
    for b in first:
        assert b["left"].shape == (2, 8, 16, 3) and b["left"].dtype == np.uint8
        assert b["disp"].shape == (2, 8, 16) and b["valid"].dtype == bool
        # the crop is a contiguous window (positions increase by 1 per column, 100 per row)
        d = b["disp"] % 10000
        np.testing.assert_array_equal(np.diff(d, axis=2), 1)
        np.testing.assert_array_equal(np.diff(d, axis=1), 100)
        np.testing.assert_array_equal(b["left"][..., 0], (d % 256).astype(np.uint8))
    state = it.get_state()
    expect = [next(it) for _ in range(2)]
    it2 = iter(pipeline.make_train_loader(_PositionSource(), batch_size=2, crop=(8, 16), seed=3))
    it2.set_state(state)
    for e in expect:
        got = next(it2)
        np.testing.assert_array_equal(got["disp"], e["disp"])
    it3 = iter(pipeline.make_train_loader(_PositionSource(), batch_size=2, crop=(8, 16), seed=3))
    np.testing.assert_array_equal(next(it3)["disp"], first[0]["disp"])  # same seed, same data
    # the reader threads and their buffer (data.read_threads / read_buffer) change no batch
    for threads, buffer in ((0, 1), (3, 2)):
        itr = iter(pipeline.make_train_loader(_PositionSource(), batch_size=2, crop=(8, 16),
                                              seed=3, read_threads=threads, read_buffer=buffer))
        for b in first:
            np.testing.assert_array_equal(next(itr)["disp"], b["disp"])
    with pytest.raises(ValueError, match="read_threads = -1"):
        pipeline.make_train_loader(_PositionSource(), batch_size=2, crop=(8, 16), seed=3,
                                   read_threads=-1)
    # resumed with other data (train.loop: a changed data.* field): grain refuses the saved
    # state as it is; with the new source's name in it, the loader goes on from the same
    # position, the same examples and crops read from the new source
    from stereodiff_jax.train.loop import _with_current_source

    it4 = iter(pipeline.make_train_loader(_ShiftedSource(), batch_size=2, crop=(8, 16), seed=3))
    with pytest.raises(ValueError, match="DataSource in checkpoint does not match"):
        it4.set_state(state)
    it4.set_state(_with_current_source(state, it4))
    for e in expect:
        np.testing.assert_array_equal(next(it4)["disp"], e["disp"] + 0.5)


class _ShiftedSource(_PositionSource):
    def __repr__(self):
        return "ShiftedSource()"

    def __getitem__(self, i):
        out = super().__getitem__(i)
        return dict(out, disp=out["disp"] + 0.5)


class _CountingSource(_PositionSource):
    def __init__(self, n=40):
        self.n, self.reads = n, 0

    def __len__(self):
        return self.n

    def __getitem__(self, i):
        self.reads += 1
        return super().__getitem__(i)


def test_scene_reuse_reads_each_record_r_times_per_block_renders_it_once_and_resumes(monkeypatch):
    """data.scene_reuse = 2: every block of 16 positions reads 8 records twice (an epoch of
    40 records is 80 positions), each position with its own crop; the cache renders each
    record once and changes no batch; a resumed loader continues mid-block."""
    sampler = pipeline.GlobalOrderSampler(40, seed=3, shard_options=grain.sharding.NoSharding(),
                                          reuse=2)
    keys = [sampler[p].record_key for p in range(80)]
    for b in range(5):
        assert sorted(collections.Counter(keys[16 * b:16 * b + 16]).values()) == [2] * 8
    assert sorted(keys) == sorted(list(range(40)) * 2)
    plain = pipeline.GlobalOrderSampler(40, seed=3, shard_options=grain.sharding.NoSharding())
    assert "reuse" not in repr(plain) and "reuse=2" in repr(sampler)  # old checkpoints restore

    def loader(src, **kw):
        return iter(pipeline.make_train_loader(src, batch_size=2, crop=(8, 16), seed=3,
                                               scene_reuse=2, read_threads=0, **kw))

    src = _CountingSource()
    it = loader(src)
    first = [next(it) for _ in range(8)]  # one block
    assert src.reads == 8
    disp = np.concatenate([b["disp"] for b in first])
    assert len({d.tobytes() for d in disp}) == 16  # two uses of a record: two crops
    assert sorted({int(d.min()) // 10000 for d in disp}) == sorted(set(keys[:16]))
    state = it.get_state()
    later = [next(it)["disp"] for _ in range(5)]
    resumed = loader(_CountingSource())
    resumed.set_state(state)
    for d in later:
        np.testing.assert_array_equal(next(resumed)["disp"], d)
    monkeypatch.setattr(pipeline, "CachedScenes", lambda source, capacity: source)
    uncached_src = _CountingSource()
    uncached = loader(uncached_src)
    for b in first:
        np.testing.assert_array_equal(next(uncached)["disp"], b["disp"])
    assert uncached_src.reads == 16
    monkeypatch.undo()
    scene = pipeline.CachedScenes(_CountingSource(), 2)[3]
    with pytest.raises(ValueError, match="read-only"):
        scene["disp"][0, 0] = 1.0
    with pytest.raises(ValueError, match="scene_reuse = 0"):
        pipeline.make_train_loader(_PositionSource(), batch_size=2, crop=(8, 16), seed=3,
                                   scene_reuse=0)


def test_global_batches_do_not_depend_on_the_process_count():
    """Two per-process loaders (batch 1, shards 0 and 1 of 2) together read, step by step,
    the same examples and crops as one loader with batch 2, and with one process the stream
    is grain's own IndexSampler's."""
    src = _PositionSource()
    one = iter(pipeline.make_train_loader(src, batch_size=2, crop=(8, 16), seed=3,
                                          shard=grain.sharding.NoSharding()))
    parts = [iter(pipeline.make_train_loader(
        src, batch_size=1, crop=(8, 16), seed=3,
        shard=grain.sharding.ShardOptions(shard_index=p, shard_count=2, drop_remainder=True)))
        for p in range(2)]
    reference = iter(grain.DataLoader(
        data_source=src, sampler=grain.samplers.IndexSampler(
            num_records=len(src), shuffle=True, seed=3),
        operations=[pipeline.RandomCrop((8, 16)), grain.transforms.Batch(2, drop_remainder=True)]))
    for _ in range(6):  # 12 examples: more than one epoch of the 10-record source
        a = next(one)["disp"]
        b = np.concatenate([next(p)["disp"] for p in parts])
        np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(a, next(reference)["disp"])
    states = [p.get_state() for p in parts]
    assert states[0] != states[1]  # each process has its own position
    fresh = iter(pipeline.make_train_loader(
        src, batch_size=1, crop=(8, 16), seed=3,
        shard=grain.sharding.ShardOptions(shard_index=1, shard_count=2, drop_remainder=True)))
    with pytest.raises(ValueError, match="Sampler"):
        fresh.set_state(states[0])  # process 1 cannot take process 0's state


def test_crop_pads_small_images_as_invalid():
    s = {"left": np.ones((4, 5, 3), np.uint8), "right": np.ones((4, 5, 3), np.uint8),
         "disp": np.ones((4, 5), np.float32), "valid": np.ones((4, 5), bool)}
    c = pipeline.random_crop(s, (6, 8), np.random.default_rng(0))
    assert c["left"].shape == (6, 8, 3) and c["valid"].sum() == 20


def test_tfds_pack_round_trip(tmp_path):
    src = SyntheticStereo(size=3, height=64, width=128, max_disp=64.0, seed=2)
    tfds_pack.pack({"train": src, "validation": SyntheticStereo(2, 64, 128, 64.0, seed=9)},
                   name="synth_test", data_dir=str(tmp_path))
    packed = tfds_pack.PackedSource("synth_test", str(tmp_path), "train")
    assert len(packed) == 3
    for i in range(3):
        a, b = packed[i], src[i]
        assert a["id"] == b["id"]
        for k in ("left", "right", "disp", "valid"):
            np.testing.assert_array_equal(a[k], b[k])
    assert repr(packed) == repr(tfds_pack.PackedSource("synth_test", str(tmp_path), "train"))
    with pytest.raises(FileNotFoundError, match="nothing_here"):
        tfds_pack.PackedSource("nothing_here", str(tmp_path), "train")


def test_pipeline_with_a_worker_process_gives_the_same_batches_shape():
    loader = pipeline.make_train_loader(_PositionSource(), batch_size=2, crop=(8, 16), seed=3,
                                        worker_count=1)
    it = iter(loader)
    b = next(it)
    assert b["left"].shape == (2, 8, 16, 3) and b["disp"].shape == (2, 8, 16)
    np.testing.assert_array_equal(np.diff(b["disp"] % 10000, axis=2), 1)


def test_synthetic_scale_and_object_range():
    ds = SyntheticStereo(size=6, height=64, width=128, max_disp=64.0, seed=2,
                         object_range=(0.5, 0.6), scale_range=(0.75, 1.5))
    sizes = set()
    for i in range(len(ds)):
        s = ds[i]
        h, w = s["disp"].shape
        assert 48 <= h <= 96 and 96 <= w <= 192 and abs(w / h - 2) < 0.1
        sizes.add((h, w))
        assert s["disp"].max() <= 0.6 * 64 + 1e-4
    assert len(sizes) > 1
    np.testing.assert_array_equal(ds[3]["left"], ds[3]["left"])


def test_planes_generator_is_deterministic_and_geometrically_exact():
    from stereodiff_jax.data.synthetic_planes import PlanesStereo

    ds = PlanesStereo(size=3, height=96, width=192, max_disp=64.0, seed=3)
    a, b = ds[2], PlanesStereo(size=3, height=96, width=192, max_disp=64.0, seed=3)[2]
    for k in ("left", "right", "disp"):
        np.testing.assert_array_equal(a[k], b[k])
    ys, xs = np.mgrid[0:96, 0:192].astype(np.float32)
    for i in range(3):
        s = ds[i]
        l, r, d = s["left"].astype(np.float32), s["right"].astype(np.float32), s["disp"]
        assert s["valid"].all() and 0 < d.min() and d.max() < 64
        # the views differ by a gain: compare gain-normalised images on textured pixels
        l, r = l / l.mean(), r / r.mean()
        textured = np.abs(cv2.Sobel(l.mean(-1), cv2.CV_32F, 1, 0)) > 0.2
        errs = []
        for off in (-1.0, 0.0, 1.0):
            w = cv2.remap(r, xs - d - off, ys, cv2.INTER_LINEAR)
            m = ((xs - d - off) > 1) & textured
            errs.append(np.median(np.abs(l - w).mean(-1)[m]))
        assert errs[1] < 0.8 * min(errs[0], errs[2]), (i, errs)
    with pytest.raises(IndexError):
        ds[3]


def test_synthetic_variety_keeps_the_layout_and_the_geometry():
    base = render_scene(11, 96, 192, 64.0, 4, (0.5, 0.85))  # objects above the background
    # all off is the base family, bit for bit
    off = render_scene(11, 96, 192, 64.0, 4, (0.5, 0.85), Variety())
    for k in ("left", "right", "disp"):
        np.testing.assert_array_equal(base[k], off[k])
    # weak textures: same disparity map, smaller image gradients on the weakened layers
    weak = render_scene(11, 96, 192, 64.0, 4, (0.5, 0.85), Variety(low_contrast=1.0))
    np.testing.assert_array_equal(base["disp"], weak["disp"])
    g = lambda im: np.abs(np.diff(im["left"].astype(np.float32), axis=1)).mean()  # noqa: E731
    assert g(weak) < 0.6 * g(base), (g(weak), g(base))
    # slanted objects: the same shapes (the nonzero-slope pixels sit where the base had
    # objects), disparity no longer constant on them, and the views still agree at the GT
    slant = render_scene(11, 96, 192, 64.0, 4, (0.5, 0.85), Variety(object_slant=0.4))
    fg = base["disp"] > 0.45 * 64 + 1e-3
    np.testing.assert_array_equal(slant["disp"][~fg], base["disp"][~fg])
    gy, gx = np.gradient(slant["disp"])
    interior = cv2.erode(fg.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    assert (np.hypot(gx, gy)[interior] > 1e-3).mean() > 0.5
    assert 0.02 * 64 - 1e-4 <= slant["disp"].min() and slant["disp"].max() <= 0.97 * 64 + 1e-4
    for s in (slant, render_scene(3, 96, 192, 64.0, 4, (0.4, 0.85), Variety(0.3, 0.4, 1.0))):
        errs = _warp_errors(s)
        assert errs[1] < 0.6 * min(errs[0], errs[2]), errs
    # a floor: below the wall's row the background disparity grows downwards
    floor = render_scene(11, 96, 192, 64.0, 0, (0.4, 0.85), Variety(ground=1.0))["disp"]
    col = floor[:, 96]
    assert np.all(np.diff(col) >= -1e-4) and col[-1] - col[0] > 0.1 * 64
    assert np.isclose(col[0], 0.05 * 64, atol=1e-4)  # the wall at the far value
    with pytest.raises(ValueError, match="low_contrast"):
        Variety(low_contrast=1.5)
    with pytest.raises(ValueError, match="object_slant"):
        Variety(object_slant=-0.1)
    # the config's fields reach the training source only; bad values name the config
    from configs import small
    from stereodiff_jax.config import parse_run
    from stereodiff_jax.train import loop as train_loop

    cfg = small.get_config()
    cfg.data.synthetic_size = 2
    cfg.data.synthetic_object_slant = 0.3
    cfg.data.synthetic_ground = 0.5
    assert train_loop.build_source(cfg, "train").variety == Variety(0.0, 0.3, 0.5)
    assert train_loop.build_source(cfg, "val").variety.off
    cfg.data.synthetic_ground = 2.0
    with pytest.raises(ValueError, match=r"config.data.synthetic_\*: Variety.ground"):
        train_loop.build_source(cfg, "train")
    cfg.data.synthetic_ground, cfg.data.photometric = 0.5, -1.0  # a loader option: parse_run
    with pytest.raises(ValueError, match="config.data.photometric"):
        parse_run(cfg)


def test_photometric_jitter_changes_colours_only_and_differs_between_views():
    s = render_scene(4, 48, 96, 64.0)
    s["valid"] = np.ones_like(s["disp"], bool)
    a = pipeline.photometric_jitter(s, 1.0, np.random.default_rng(0))
    b = pipeline.photometric_jitter(s, 1.0, np.random.default_rng(0))
    for k in ("left", "right"):
        np.testing.assert_array_equal(a[k], b[k])  # a function of the rng
        assert a[k].dtype == np.uint8 and not np.array_equal(a[k], s[k])
    np.testing.assert_array_equal(a["disp"], s["disp"])
    np.testing.assert_array_equal(a["valid"], s["valid"])
    # the per-view channel gains make the views' colour ratios differ
    ratios = []
    for seed in range(8):
        j = pipeline.photometric_jitter(s, 1.0, np.random.default_rng(seed))
        ratios.append(j["right"].reshape(-1, 3).mean(0) / j["left"].reshape(-1, 3).mean(0))
    base = s["right"].reshape(-1, 3).mean(0) / s["left"].reshape(-1, 3).mean(0)
    assert np.std(np.array(ratios) / base, axis=0).min() > 0.02
    # the loader applies it after the crop; geometry untouched, zero strength refused
    plain = next(iter(pipeline.make_train_loader(_PositionSource(), batch_size=2, crop=(8, 16),
                                                 seed=3)))
    jit = next(iter(pipeline.make_train_loader(_PositionSource(), batch_size=2, crop=(8, 16),
                                               seed=3, photometric=1.0)))
    np.testing.assert_array_equal(plain["disp"], jit["disp"])
    assert not np.array_equal(plain["left"], jit["left"])
    with pytest.raises(ValueError, match="photometric"):
        pipeline.PhotometricJitter(0.0)
