"""evaluate.py: own-pair outputs, dataset reports, KITTI submission export."""

import json
import os
import sys

import cv2
import numpy as np
import pytest

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, REPO)

import evaluate  # noqa: E402
from stereodiff_jax import metrics  # noqa: E402
from stereodiff_jax.data import io  # noqa: E402

SMOKE = os.path.join(REPO, "configs", "smoke.py")


def test_own_pair_mode_writes_every_output(tmp_path):
    rng = np.random.default_rng(0)
    left = rng.integers(0, 256, (70, 90, 3), dtype=np.uint8)
    io.write_image(tmp_path / "l.png", left)
    io.write_image(tmp_path / "r.png", np.roll(left, -3, axis=1))
    out = tmp_path / "out"
    evaluate.main(["--config", SMOKE, "--left", str(tmp_path / "l.png"), "--right",
                   str(tmp_path / "r.png"), "--out", str(out), "--steps", "2"])
    refined = io.read_pfm(out / "disparity.pfm")
    initial = io.read_pfm(out / "initial.pfm")
    assert refined.shape == initial.shape == (70, 90)
    kitti, valid = io.read_kitti_disparity(out / "disparity.png")
    assert valid.all() and kitti.shape == (70, 90)
    np.testing.assert_allclose(kitti, np.maximum(refined, 1 / 256), atol=1 / 256)
    assert io.read_image(out / "disparity_color.png").shape == (70, 90, 3)


def test_own_pair_size_mismatch_is_reported(tmp_path):
    io.write_image(tmp_path / "l.png", np.zeros((10, 12, 3), np.uint8))
    io.write_image(tmp_path / "r.png", np.zeros((10, 11, 3), np.uint8))
    with pytest.raises(io.StereoIOError, match="sizes differ"):
        evaluate.main(["--config", SMOKE, "--left", str(tmp_path / "l.png"), "--right",
                       str(tmp_path / "r.png"), "--out", str(tmp_path / "o")])


def test_dataset_report_structure(tmp_path):
    full = evaluate.main(["--config", SMOKE, "--dataset", "synthetic", "--max_pairs", "1",
                          "--out", str(tmp_path), "--steps", "1", "--num_figures", "1"])
    with open(tmp_path / "report.json") as f:
        saved = json.load(f)
    rep = saved["synthetic"]
    for method in ("initial", "refined", "sgbm"):
        assert set(metrics.METRIC_NAMES) <= set(rep[method])
        assert 0 <= rep[method]["bad_3px"] <= 1
    regions = rep["details"]["methods"]["refined"]["pooled"]
    assert {"all", "edge", "non_edge"} <= set(regions)
    assert os.path.exists(tmp_path / "synthetic_000.png")
    assert full["synthetic"]["initial"]["epe"] == pytest.approx(rep["initial"]["epe"])


def test_kitti_submission_export(tmp_path):
    root = tmp_path / "kitti"
    sizes = {0: (40, 70), 1: (37, 81)}
    for i, (h, w) in sizes.items():
        for sub in ("image_2", "image_3"):
            os.makedirs(root / "testing" / sub, exist_ok=True)
            cv2.imwrite(str(root / "testing" / sub / f"{i:06d}_10.png"),
                        np.random.default_rng(i).integers(0, 256, (h, w, 3), dtype=np.uint8))
    sub_dir = tmp_path / "submission"
    evaluate.main(["--config", SMOKE, "--dataset", "kitti2015", "--root", str(root), "--split",
                   "test", "--kitti_submission", str(sub_dir), "--steps", "1"])
    for i, (h, w) in sizes.items():
        raw = cv2.imread(str(sub_dir / "disp_0" / f"{i:06d}_10.png"), cv2.IMREAD_UNCHANGED)
        assert raw.dtype == np.uint16 and raw.shape == (h, w) and (raw > 0).all()
