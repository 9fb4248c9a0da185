"""Natural-statistics training data (exact disparity), its augmentations, the real-set loader
and the rescaling protocol. NumPy only: nothing here compiles a network."""

import dataclasses
import json

import cv2
import numpy as np
import pytest

from stereodiff_jax.evaluation import scoring as evaluation
from stereodiff_jax import inference
from stereodiff_jax.data import datasets, io, natural, pipeline


def _texture(seed, H, Wc):
    return np.random.default_rng(seed).uniform(0, 255, (H, Wc, 3)).astype(np.float32)


def test_layered_renderer_is_exact_on_a_hand_built_scene():
    """Background at 3 px, a box at 9 px: every visible left pixel reappears 3 or 9 px to
    the left in the right view, bit for bit; the 6 px the box hides behind its left edge
    in the right view are exactly the occluded background pixels."""
    H, W, Wc = 12, 40, 52
    box = np.zeros((H, Wc), bool)
    box[3:9, 20:30] = True
    layers = [natural.Layer(mask=np.ones((H, Wc), bool), d0=3.0, texture=_texture(0, H, Wc)),
              natural.Layer(mask=box, d0=9.0, texture=_texture(1, H, Wc))]
    out = natural.render_layers(layers, H, W)
    d = out["disp"]
    assert np.all(d[box[:, :W]] == 9.0) and np.all(d[~box[:, :W]] == 3.0)
    ys, xs = np.nonzero(out["noc"])
    xr = xs - d[ys, xs].astype(int)
    np.testing.assert_array_equal(out["right"][ys, xr], out["left"][ys, xs])
    # occluded: the box's right-view footprint is x_r in [11, 21), so background pixels
    # x with x - 3 in [11, 21) and outside the box (x < 20) are hidden in the right view
    occ = ~out["noc"]
    expect = np.zeros((H, W), bool)
    expect[3:9, 14:20] = True  # background visible in the left view, behind the box in the right
    expect[:, :3] = True  # these leave the right view's frame
    np.testing.assert_array_equal(occ, expect)


@pytest.mark.parametrize("family", natural.FAMILIES)
def test_natural_scenes_are_deterministic_and_geometrically_exact(family):
    st = natural.SceneSettings(family=family, noise=0.0, gain_diff=0.0, num_objects=(6, 12))
    a = natural.render_natural(3, 64, 128, 32.0, st)
    b = natural.render_natural(3, 64, 128, 32.0, st)
    for k in ("left", "right", "disp", "noc"):
        np.testing.assert_array_equal(a[k], b[k])
    d = a["disp"]
    assert 0 < d.min() and d.max() <= 0.95 * 32 + 1e-4 and d.std() > 0.5
    assert 0.5 < a["noc"].mean() < 1.0
    # render the right view from the left view and the GT: right(x - d) = left(x) on noc
    l, r = a["left"].astype(np.float32), a["right"].astype(np.float32)
    ys, xs = np.mgrid[0:64, 0:128].astype(np.float32)
    med = []
    for off in (-1.0, 0.0, 1.0):
        w = cv2.remap(r, xs - d - off, ys, cv2.INTER_LINEAR)
        med.append(float(np.median(np.abs(l - w).mean(-1)[a["noc"]])))
    assert med[1] < 1.0 and med[1] < 0.4 * min(med[0], med[2]), med  # grey levels
    # the same layers: in "objects" every layer wears its own photograph, so the left view
    # jumps at layer boundaries; in "single_image" the left view is one photograph, and its
    # boundaries look like its interior
    layers = natural.scene_layers(np.random.default_rng(9), 64, 128, 32.0, st)
    out = natural.render_layers(layers, 64, 128)
    ids, left = out["layer_left"], out["left"]
    grad = np.abs(np.diff(left, axis=1)).mean(-1)
    boundary = ids[:, 1:] != ids[:, :-1]
    ratio = grad[boundary].mean() / grad[~boundary].mean()
    assert (ratio < 1.3) if family == "single_image" else (ratio > 1.5), ratio


def test_outdoor_scenes_ramp_like_a_road_and_expose_like_two_cameras():
    """The road's disparity is exactly linear in the row and spans most of the scene's
    range; things stand on it at the row of their own disparity; the exposure and the two
    cameras' gains change the views' brightness, never the geometry."""
    st = natural.SceneSettings(family="outdoor", noise=0.0, gain_diff=0.0, exposure=(1, 1),
                               num_objects=(6, 10))
    H, W, D = 96, 192, 48.0
    layers = natural.scene_layers(np.random.default_rng(4), H, W, D, st)
    road = layers[1]
    out = natural.render_layers(layers, H, W)
    d, on_road = out["disp"], out["layer_left"] == 1
    ys, xs = np.nonzero(on_road)
    np.testing.assert_allclose(d[ys, xs], road.d0 + road.c * (ys - road.cy), rtol=1e-6)
    assert road.c > 0 and np.ptp(d[on_road]) >= 0.8 * np.ptp(d)
    standing = [lay for lay in layers[2:] if lay.b == 0.0]
    assert standing
    for lay in standing:
        bottom = lay.box[1] - 1  # its lowest mask row: the road's row at its disparity
        assert abs(bottom - (road.cy + (lay.d0 - road.d0) / road.c)) < 1.0
    plain = natural.render_natural(5, H, W, D, st)
    dark = natural.render_natural(5, H, W, D, dataclasses.replace(st, exposure=(0.4, 0.4),
                                                                  gain_diff=0.1))
    np.testing.assert_array_equal(dark["disp"], plain["disp"])
    for k in ("left", "right"):
        ratio = dark[k].astype(np.float64).sum() / plain[k].astype(np.float64).sum()
        assert 0.4 * 0.88 < ratio < 0.4 * 1.12, (k, ratio)
    ds = natural.NaturalStereo(size=6, height=48, width=96, max_disp=32.0, seed=2,
                               settings=natural.SceneSettings(num_objects=(2, 4)), outdoor=0.5)
    families = {ds[i]["id"].split("_")[1] for i in range(6)}
    assert "outdoor" in families and "objects" in families


def test_a_folder_of_photographs_replaces_the_bundled_ones(tmp_path):
    """data.photos=DIR: every image under it, read like the bundled ones (16-bit scaled,
    grey expanded); scenes cut their textures from them; bad folders and files are named."""
    from configs import small
    from stereodiff_jax.train import loop as train_loop

    bundled = natural.photo_bank()
    (tmp_path / "sub").mkdir()
    cv2.imwrite(str(tmp_path / "a.png"), bundled[1][..., ::-1].astype(np.uint8))  # brick
    cv2.imwrite(str(tmp_path / "sub" / "b.png"), (bundled[4][..., ::-1] * 257).astype(np.uint16))
    cv2.imwrite(str(tmp_path / "c.jpg"), bundled[2][..., 0].astype(np.uint8))  # grey camera
    (tmp_path / "notes.txt").write_text("not a photograph")
    bank = natural.photo_bank(str(tmp_path))
    assert len(bank) == 3 and all(b.dtype == np.float32 and b.shape[2] == 3 for b in bank)
    np.testing.assert_array_equal(bank[0], bundled[1])
    np.testing.assert_allclose(bank[2], bundled[4], atol=1.0)  # sub/b.png, 16 bits -> 8
    st = natural.SceneSettings(num_objects=(2, 4), photos=str(tmp_path))
    mine = natural.render_natural(1, 48, 96, 16.0, st)
    theirs = natural.render_natural(1, 48, 96, 16.0, dataclasses.replace(st, photos=""))
    np.testing.assert_array_equal(mine["disp"], theirs["disp"])  # the same geometry
    assert np.abs(mine["left"].astype(int) - theirs["left"]).mean() > 5  # other textures
    cfg = small.get_config()
    cfg.data.train, cfg.data.natural_size, cfg.data.photos = "natural", 2, str(tmp_path)
    assert train_loop.build_source(cfg, "train").settings.photos == str(tmp_path)
    with pytest.raises(ValueError, match="is not a folder"):
        natural.SceneSettings(photos=str(tmp_path / "missing"))
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="holds no image files"):
        natural.SceneSettings(photos=str(tmp_path / "empty"))
    (tmp_path / "empty" / "broken.png").write_bytes(b"\x89PNG\r\n\x1a\n truncated")
    with pytest.raises(ValueError, match="broken.png is not a readable image"):
        natural.photo_bank(str(tmp_path / "empty"))
    cfg.data.photos = str(tmp_path / "empty")  # refused when the run builds its data
    with pytest.raises(ValueError, match="config.data.*broken.png"):
        train_loop.build_source(cfg, "train")


def test_specular_highlights_move_by_their_own_disparity_and_leave_the_geometry():
    """A highlight is centred at x in the left view and at x - d_v in the right, with d_v
    below the surface's d, drawn only on its layer's pixels; switched on, a scene keeps its
    disparity and occlusions and only brightens its views."""
    H, W = 40, 120
    disp = np.full((H, W), 30.0, np.float32)
    ids = np.ones((H, W), np.int32)
    ids[:, :10] = 0  # a strip of far background: never lit
    left, right, spots = natural.specular_highlights(np.random.default_rng(3), disp, ids, ids,
                                                     count=(1, 1))
    (x, y, d, d_v), = spots
    assert d == 30.0 and 0.0 <= d_v < 0.8 * d and ids[y, x] == 1
    assert np.unravel_index(np.argmax(left), left.shape) == (y, x)
    ry, rx = np.unravel_index(np.argmax(right), right.shape)
    assert x - d_v > 10.5  # this seed's right centre lies on the lit layer (x 60, d_v 5.7)
    assert ry == y and abs(rx - (x - d_v)) <= 0.5
    assert not left[:, :10].any() and not right[:, :10].any()
    st = natural.SceneSettings(family="outdoor", num_objects=(6, 10))
    plain = natural.render_natural(5, 64, 160, 48.0, st)
    lit = natural.render_natural(5, 64, 160, 48.0, dataclasses.replace(st, specular=1.0))
    for k in ("disp", "noc"):
        np.testing.assert_array_equal(lit[k], plain[k])
    for k in ("left", "right"):
        gain = lit[k].astype(np.int32) - plain[k].astype(np.int32)
        assert gain.min() >= 0 and gain.max() > 0, k
    with pytest.raises(ValueError, match="specular"):
        natural.SceneSettings(specular=1.5)


def test_natural_dataset_switches_and_errors():
    ds = natural.NaturalStereo(size=4, height=48, width=96, max_disp=32.0, seed=2,
                               settings=natural.SceneSettings(num_objects=(2, 4)), mix=0.5)
    ids = [ds[i]["id"] for i in range(4)]
    assert {i.split("_")[1] for i in ids} <= {"objects", "single"} and len(set(ids)) == 4
    with pytest.raises(IndexError):
        ds[4]
    with pytest.raises(ValueError, match="family"):
        natural.SceneSettings(family="flying")
    with pytest.raises(ValueError, match="max_disp_range"):
        natural.SceneSettings(max_disp_range=(0.5, 1.5))
    # photographs: the bundled ones only, never the evaluation pair scikit-image ships
    assert not any("motorcycle" in name for _, name in natural.PHOTOS)
    assert len(natural.photo_bank()) == len(natural.PHOTOS)
    from configs import small
    from stereodiff_jax.train import loop as train_loop

    cfg = small.get_config()
    cfg.data.train, cfg.data.natural_size, cfg.data.natural_family = "natural", 3, "single_image"
    cfg.data.natural_specular = 0.25
    src = train_loop.build_source(cfg, "train")
    assert len(src) == 3 and src.settings.family == "single_image"
    assert src.settings.specular == 0.25
    cfg.data.natural_family = "cars"
    with pytest.raises(ValueError, match="config.data.natural_"):
        train_loop.build_source(cfg, "train")


def test_spatial_augment_scales_disparity_and_keeps_the_geometry():
    s = natural.render_natural(5, 64, 128, 32.0, natural.SceneSettings(noise=0.0,
                                                                      num_objects=(3, 6)))
    outs = [pipeline.spatial_augment(s, np.random.default_rng(k), scale=(0.3, 0.3),
                                     stretch=0.2) for k in range(4)]
    # the height follows the scale, the width also the stretch
    assert {o["left"].shape[0] for o in outs} == {round(64 * 2 ** 0.3)}
    assert len({o["left"].shape[1] for o in outs}) > 1
    a = outs[0]
    h, w = a["left"].shape[:2]
    # disparity scales with the horizontal factor; the views still agree at the new GT
    assert a["disp"].max() == pytest.approx(s["disp"].max() * w / 128, rel=1e-5)
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    l, r = a["left"].astype(np.float32), a["right"].astype(np.float32)
    err = [float(np.median(np.abs(l - cv2.remap(r, xs - a["disp"] - o, ys,
                                                   cv2.INTER_LINEAR)).mean(-1)[xs > a["disp"] + 2]))
           for o in (-1.0, 0.0, 1.0)]
    assert err[1] < 0.6 * min(err[0], err[2]), err
    assert a["valid"].shape == (h, w) and "noc" not in a


def test_view_augment_changes_the_views_independently_and_not_the_geometry():
    s = natural.render_natural(6, 48, 96, 32.0, natural.SceneSettings(num_objects=(2, 3)))
    kw = dict(color=1.0, noise_blur=1.0, eraser=1.0)
    a = pipeline.view_augment(s, np.random.default_rng(0), **kw)
    b = pipeline.view_augment(s, np.random.default_rng(0), **kw)
    for k in ("left", "right"):
        np.testing.assert_array_equal(a[k], b[k])
        assert a[k].dtype == np.uint8 and not np.array_equal(a[k], s[k])
    np.testing.assert_array_equal(a["disp"], s["disp"])
    # the eraser touches the right view only: constant rectangles appear there
    e = pipeline.view_augment(s, np.random.default_rng(3), eraser=1.0)
    np.testing.assert_array_equal(e["left"], s["left"])
    assert (np.abs(e["right"].astype(int) - s["right"]).sum(-1) > 0).mean() > 0.003
    # asymmetric colour: the views' mean colour ratios differ from the input's
    c = pipeline.view_augment(s, np.random.default_rng(4), color=1.0)
    ratio = lambda x: x["right"].reshape(-1, 3).mean(0) / x["left"].reshape(-1, 3).mean(0)  # noqa: E731
    assert np.abs(ratio(c) / ratio(s) - 1).max() > 0.02
    with pytest.raises(ValueError, match="aug_eraser"):
        pipeline.Augment(eraser=2.0)
    with pytest.raises(ValueError, match="aug_scale"):
        pipeline.Augment(scale=(0.5, 0.1))
    assert not pipeline.Augment().spatial and not pipeline.Augment().views


def _write_pair(folder, disp, *, noc=None, meta=None, seed=0):
    folder.mkdir(parents=True)
    H, W = disp.shape
    rng = np.random.default_rng(seed)
    io.write_image(folder / "im0.png", rng.integers(0, 256, (H, W, 3), dtype=np.uint8))
    io.write_image(folder / "im1.png", rng.integers(0, 256, (H, W, 3), dtype=np.uint8))
    io.write_pfm(folder / "disp0GT.pfm", disp)
    if noc is not None:
        cv2.imwrite(str(folder / "mask0nocc.png"), np.where(noc, 255, 128).astype(np.uint8))
    if meta is not None:
        (folder / "meta.json").write_text(json.dumps(meta))


def test_real_pairs_folder_loader(tmp_path):
    d = np.full((6, 8), 20.0, np.float32)
    d[0, :3] = np.inf  # no ground truth
    noc = np.ones((6, 8), bool)
    noc[1, 1] = False
    _write_pair(tmp_path / "b_pair", d, noc=noc, meta={"dataset": "Middlebury 2001"})
    _write_pair(tmp_path / "a_pair", np.full((6, 8), 50.0, np.float32))
    (tmp_path / "not_a_pair").mkdir()
    ds = datasets.RealPairs(str(tmp_path))
    assert [s.id for s in ds.samples] == ["a_pair", "b_pair"]
    s = ds[1]
    assert s["dataset"] == "Middlebury 2001" and s["gt_max"] == 20.0
    assert s["valid"].sum() == 45 and s["noc"].sum() == 44 and not s["valid"][0, 0]
    assert ds[0]["dataset"] == "unknown" and "noc" not in ds[0]
    with pytest.raises(FileNotFoundError, match="no folder 'c_pair'"):
        datasets.RealPairs(str(tmp_path), scenes=["c_pair"])
    with pytest.raises(FileNotFoundError, match="does not exist"):
        datasets.RealPairs(str(tmp_path / "nowhere"))
    (tmp_path / "a_pair" / "im1.png").unlink()
    with pytest.raises(FileNotFoundError, match="im1.png"):
        datasets.RealPairs(str(tmp_path))


def test_protocol_scale_range_and_rescaled_prediction(monkeypatch):
    assert evaluation.protocol_scale(30.0, 64) == 1.0
    assert evaluation.protocol_scale(100.0, 64) == pytest.approx(0.94 * 64 / 100)
    assert evaluation.protocol_scale(0.0, 64) == 1.0
    assert evaluation.sgbm_range(28.0) == 32 and evaluation.sgbm_range(70.0) == 80
    assert evaluation.sgbm_range(14.5) == 16 and evaluation.sgbm_range(0.0) == 16
    # a model that sees a constant 40 px pair at half size answers 20 px at that size; the
    # protocol returns 40 px at the native size, confidence unscaled
    seen = {}

    def fake_predict(variables, left, right, **kw):
        seen["shape"] = left.shape
        h, w = left.shape[:2]
        half = np.full((h, w), 20.0, np.float32)
        return inference.Prediction(refined=half, initial=half - 1, confidence=half * 0 + 0.5,
                                    samples_std=half * 0 + 0.25)

    monkeypatch.setattr(inference, "predict", fake_predict)
    img = np.zeros((60, 100, 3), np.uint8)
    p = evaluation.predict_rescaled(None, img, img, 0.5)
    assert seen["shape"] == (30, 50, 3)
    assert p.refined.shape == (60, 100)
    np.testing.assert_allclose(p.refined, 40.0)
    np.testing.assert_allclose(p.initial, 38.0)
    np.testing.assert_allclose(p.confidence, 0.5)
    np.testing.assert_allclose(p.samples_std, 0.5)
    assert p.guided is None


def test_real_summary_means_over_pairs_and_sgbm_wins():
    def rec(pid, ds, ours, sg):
        m = lambda e: {"all": {"epe": e, "bad_2px": e / 10, "bad_3px": e / 20,  # noqa: E731
                               "d1": e / 40}}
        return {"id": pid, "dataset": ds, "scale": 1.0, "refined": m(ours), "sgbm": m(sg)}

    report = {"methods": {"refined": {}, "sgbm": {}},
              "per_pair": [rec("a", "MB", 1.0, 2.0), rec("b", "MB", 3.0, 2.0),
                           rec("c", "KITTI", 4.0, 5.0)]}
    s = evaluation.real_summary(report)
    assert s["all"]["num_pairs"] == 3
    assert s["all"]["refined"]["all"]["epe"] == pytest.approx(8 / 3)
    assert s["MB"]["refined"]["all"]["epe"] == pytest.approx(2.0)
    assert s["all"]["beats_sgbm"]["refined"] == 2 and s["MB"]["beats_sgbm"]["refined"] == 1
    assert "noc" not in s["all"]["refined"]
    # D1 per dataset and per pair: KITTI (4.0 / 40 = 10 %) and MB's mean ((1 + 3) / 2 / 40 = 5 %)
    assert s["MB"]["refined"]["all"]["d1"] == pytest.approx(0.05)
    report.update(num_pairs=3, num_steps=4)
    text = evaluation.format_real("real", report)
    assert "| D1 (%) |" in text and "| KITTI | 1 | refined | 4.000 | 40.00 | 20.00 | 10.00 |" in text
    assert "| c | 1.000 | 4.000 | 5.000 | 20.00 | 25.00 | 10.00 | 12.50 |" in text


def test_the_real_set_is_found_beside_the_repository(monkeypatch):
    import os

    from stereodiff_jax.evaluation import heldout

    repo = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    if not os.environ.get("STEREODIFF_REAL_ROOT"):
        assert os.path.normpath(heldout.REAL_ROOT) == os.path.normpath(
            os.path.join(repo, "..", "shared", "data", "real"))
    monkeypatch.setattr(heldout, "REAL_ROOT", os.path.join(repo, "no_such_folder"))
    from configs import smoke

    assert "real" not in heldout.held_out_sources(smoke.get_config(), 2, with_real=True)


def test_the_outdoor_held_out_set_is_outdoor_and_of_an_unseen_seed():
    """heldout's "outdoor" set: only when asked for, driving scenes at the KITTI-like size,
    and pairs no training or validation source of the config can draw."""
    from configs import small_outdoor
    from stereodiff_jax.evaluation import heldout
    from stereodiff_jax.train.loop import build_source

    config = small_outdoor.get_config()
    assert "outdoor" not in heldout.held_out_sources(config, 1)
    both = heldout.held_out_sources(config, 1, with_outdoor=True)
    src = both["outdoor"]
    lit = both["outdoor_specular"]  # the same scenes, every one with highlights
    assert lit.seed == src.seed and lit.settings.specular == 1.0 and src.settings.specular == 0
    np.testing.assert_array_equal(lit[0]["disp"], src[0]["disp"])
    s = src[0]
    assert s["left"].shape[:2] == heldout.OUTDOOR_HW and "outdoor" in s["id"]
    seeds = {build_source(config, w).seed for w in ("train", "val")}
    assert src.seed not in seeds and src.outdoor == 0.0 and src.mix == 0.0


@pytest.mark.parametrize("name", ["small_real", "small_outdoor", "small_outdoor2",
                                  "small_outdoor3"])
def test_the_shipped_real_weights_load_with_their_recipe(name):
    """weights/small_real, small_outdoor, small_outdoor2 and 3: the variables read, every parameter
    finite, and the saved config is the one configs/<name>.py builds (a checkpoint of
    another config is refused)."""
    import os

    import jax

    from stereodiff_jax.train.checkpoint import check_compatible, restore_variables
    from stereodiff_jax.config import load_config

    repo = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    variables, config = restore_variables(os.path.join(repo, "weights", name))
    leaves = jax.tree_util.tree_leaves(variables["params"])
    assert sum(x.size for x in leaves) == 2059234
    assert all(np.isfinite(np.asarray(x)).all() for x in leaves)
    check_compatible(config.to_dict(), load_config(os.path.join(
        repo, "configs", f"{name}.py")).to_dict(), f"weights/{name}")
    assert config.data.train == "natural"
