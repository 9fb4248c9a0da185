"""evaluate.py: own-pair outputs, dataset reports, KITTI submission export."""

import json
import os

import cv2
import numpy as np
import pytest

from stereodiff_jax.evaluation import metrics
from stereodiff_jax.cli import evaluate
from stereodiff_jax.data import io

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

NET_CONFIG = os.path.join(REPO, "tests", "evaluate_config.py")  # smoke + conftest.MACHINERY


# The tests below share four compiled predict programs (one per padded size, step count,
# sample count and guided output), so every pair pads to 64 x 128 and runs one step.


def test_own_pair_mode_writes_every_output(tmp_path):
    rng = np.random.default_rng(0)
    left = rng.integers(0, 256, (50, 100, 3), dtype=np.uint8)  # pads to 64 x 128
    io.write_image(tmp_path / "l.png", left)
    io.write_image(tmp_path / "r.png", np.roll(left, -3, axis=1))
    out = tmp_path / "out"
    evaluate.main(["--config", NET_CONFIG, "--left", str(tmp_path / "l.png"), "--right",
                   str(tmp_path / "r.png"), "--out", str(out), "--steps", "1"])
    refined = io.read_pfm(out / "disparity.pfm")
    initial = io.read_pfm(out / "initial.pfm")
    assert refined.shape == initial.shape == (50, 100)
    kitti, valid = io.read_kitti_disparity(out / "disparity.png")
    assert valid.all() and kitti.shape == (50, 100)
    np.testing.assert_allclose(kitti, np.maximum(refined, 1 / 256), atol=1 / 256)
    assert io.read_image(out / "disparity_color.png").shape == (50, 100, 3)


def test_own_pair_size_mismatch_is_reported(tmp_path):
    io.write_image(tmp_path / "l.png", np.zeros((10, 12, 3), np.uint8))
    io.write_image(tmp_path / "r.png", np.zeros((10, 11, 3), np.uint8))
    with pytest.raises(io.StereoIOError, match="sizes differ"):
        evaluate.main(["--config", NET_CONFIG, "--left", str(tmp_path / "l.png"), "--right",
                       str(tmp_path / "r.png"), "--out", str(tmp_path / "o")])


def test_dataset_report_structure(tmp_path):
    full = evaluate.main(["--config", NET_CONFIG, "--dataset", "synthetic", "--max_pairs", "1",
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
    evaluate.main(["--config", NET_CONFIG, "--dataset", "kitti2015", "--root", str(root), "--split",
                   "test", "--kitti_submission", str(sub_dir), "--steps", "1"])
    for i, (h, w) in sizes.items():
        raw = cv2.imread(str(sub_dir / "disp_0" / f"{i:06d}_10.png"), cv2.IMREAD_UNCHANGED)
        assert raw.dtype == np.uint16 and raw.shape == (h, w) and (raw > 0).all()


def test_ground_truth_beyond_max_disp_and_ndisp_are_reported():
    from stereodiff_jax.evaluation.scoring import _RangeCheck

    gt = np.array([[10.0, 70.0], [0.0, 64.0]], np.float32)  # 2 of 3 valid pixels >= 64
    check = _RangeCheck("middlebury", 64.0, bounded=False)
    check.update({"disp": gt, "valid": gt > 0, "ndisp": 128, "id": "Piano"})
    check.update({"disp": gt, "valid": gt > 0, "ndisp": 60, "id": "Teddy"})
    with pytest.warns(UserWarning) as record:
        out = check.finish()
    text = " ".join(str(w.message) for w in record)
    assert "66.667% of the valid ground-truth pixels (4) have disparity >= " in text
    assert "1 pair(s) have a calib ndisp above the model's max_disp 64: Piano (ndisp 128)" in text
    assert out["gt_beyond_max_disp_fraction"] == pytest.approx(4 / 6)
    assert out["ndisp_above_max_disp"] == [["Piano", 128]]


@pytest.mark.parametrize("flag, value", [("--steps", "0"), ("--steps", "-2"),
                                         ("--max_pairs", "0"), ("--steps", "four")])
def test_non_positive_counts_are_refused(flag, value, capsys):
    with pytest.raises(SystemExit):
        evaluate.main(["--config", NET_CONFIG, "--dataset", "synthetic", flag, value])
    assert flag in capsys.readouterr().err


def test_packaged_configs_are_found_by_name_from_any_folder(tmp_path, monkeypatch):
    from stereodiff_jax.config import load_config, resolve_config_path

    monkeypatch.chdir(tmp_path)
    for name in ("smoke", "smoke.py", "configs/smoke.py"):
        assert resolve_config_path(name) == os.path.join(REPO, "configs", "smoke.py")
    assert load_config("smoke").name == "smoke"
    with pytest.raises(FileNotFoundError, match=r"nothing\.py does not exist; packaged configs: "
                                                r"default, .*smoke"):
        resolve_config_path("nothing.py")
    mine = tmp_path / "mine.py"  # a user's own file wins over a packaged name
    mine.write_text("from configs import smoke\n\ndef get_config():\n    c = smoke.get_config()"
                    "\n    c.name = 'mine'\n    return c\n")
    assert load_config(str(mine)).name == "mine"


def test_uncertainty_outputs_in_dataset_and_own_pair_modes(tmp_path):
    full = evaluate.main(["--config", NET_CONFIG, "--dataset", "synthetic", "--max_pairs", "1",
                          "--steps", "1", "--num_figures", "0", "--no_sgbm", "--uncertainty", "2",
                          "--out", str(tmp_path / "ds")])
    u = full["synthetic"]["uncertainty"]
    assert set(u["maps"]) == {"seed spread", "1 - confidence", "abs(refined - initial)"}
    for r in u["maps"].values():
        assert r["ause_epe"] >= -1e-9 and len(r["curve_epe"]) == 100
    assert "### Uncertainty: synthetic (1 pairs, 2 samples)" in (tmp_path / "ds" / "report.md").read_text()
    assert (tmp_path / "ds" / "uncertainty_synthetic.png").stat().st_size > 1000
    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, (64, 128, 3), np.uint8)  # the synthetic pairs' size: same program
    io.write_image(tmp_path / "l.png", img)
    io.write_image(tmp_path / "r.png", np.roll(img, -3, axis=1))
    evaluate.main(["--config", NET_CONFIG, "--left", str(tmp_path / "l.png"), "--right",
                   str(tmp_path / "r.png"), "--steps", "1", "--uncertainty", "2",
                   "--out", str(tmp_path / "own")])
    u = io.read_pfm(tmp_path / "own" / "uncertainty.pfm")  # the default: 1 - confidence
    assert u.shape == (64, 128) and np.isfinite(u).all() and (u >= 0).all() and (u <= 1).all()
    assert io.read_image(tmp_path / "own" / "uncertainty_color.png").shape == (64, 128, 3)
    # the other maps: abs(refined - initial) is what the two disparity files differ by
    own = ["--config", NET_CONFIG, "--left", str(tmp_path / "l.png"), "--right",
           str(tmp_path / "r.png"), "--steps", "1", "--out", str(tmp_path / "own2")]
    evaluate.main(own + ["--uncertainty", "2", "--uncertainty_map", "refinement"])
    diff = np.abs(io.read_pfm(tmp_path / "own2" / "disparity.pfm")
                  - io.read_pfm(tmp_path / "own2" / "initial.pfm"))
    np.testing.assert_allclose(io.read_pfm(tmp_path / "own2" / "uncertainty.pfm"), diff,
                               atol=1e-5)
    evaluate.main(own + ["--uncertainty", "2", "--uncertainty_map", "spread"])
    sd = io.read_pfm(tmp_path / "own2" / "uncertainty.pfm")
    assert sd.shape == (64, 128) and np.isfinite(sd).all() and (sd >= 0).all()
    with pytest.raises(SystemExit, match="K >= 2"):
        evaluate.main(own + ["--uncertainty", "1", "--uncertainty_map", "spread"])


def test_real_set_mode_rescales_and_reports_means_over_pairs(tmp_path):
    """--dataset real: a pair inside the model's range is predicted as it is, one beyond it
    (GT up to 120 px, D = 64) at half size; both pad to the dataset test's 64 x 128."""
    rng = np.random.default_rng(1)
    for name, (H, W), top, ds in (("near", (50, 100), 30.0, "A"), ("far", (100, 200), 120.0, "B")):
        d = np.linspace(top / 4, top, W, dtype=np.float32)[None].repeat(H, 0)
        d[:5] = np.inf  # no ground truth there
        f = tmp_path / "real" / name
        f.mkdir(parents=True)
        io.write_image(f / "im0.png", rng.integers(0, 256, (H, W, 3), dtype=np.uint8))
        io.write_image(f / "im1.png", rng.integers(0, 256, (H, W, 3), dtype=np.uint8))
        io.write_pfm(f / "disp0GT.pfm", d)
        (f / "meta.json").write_text(json.dumps({"dataset": ds}))
    out = tmp_path / "out"
    full = evaluate.main(["--config", NET_CONFIG, "--dataset", "real", "--root", str(tmp_path / "real"),
                          "--out", str(out), "--steps", "1", "--num_figures", "0"])
    rep = full["real"]
    pairs = {r["id"]: r for r in rep["details"]["per_pair"]}
    assert pairs["near"]["scale"] == 1.0
    assert pairs["far"]["scale"] == pytest.approx(0.94 * 64 / 120)
    means = rep["means_over_pairs"]
    assert means["all"]["num_pairs"] == 2 and means["A"]["num_pairs"] == 1
    for m in ("initial", "refined", "sgbm"):
        assert means["all"][m]["all"]["epe"] == pytest.approx(
            np.mean([pairs[p][m]["all"]["epe"] for p in pairs]))
    assert set(means["all"]["beats_sgbm"]) >= {"initial", "refined"}
    text = (out / "report.md").read_text()
    assert "| all | 2 | refined |" in text and "| far | 0.501 |" in text
    # shape buckets: both pairs already pad to 64 x 128, so one program and the same maps
    bucketed = evaluate.main(["--config", NET_CONFIG, "--dataset", "real", "--root",
                              str(tmp_path / "real"), "--out", str(tmp_path / "out_b"),
                              "--steps", "1", "--num_figures", "0", "--no_sgbm",
                              "--shape_buckets"])["real"]["details"]
    assert bucketed["padded_sizes"] == ["64x128"] and rep["details"]["padded_sizes"] is None
    for r in bucketed["per_pair"]:
        assert r["refined"] == pairs[r["id"]]["refined"]
    with pytest.raises(SystemExit, match="needs --root"):
        evaluate.main(["--config", NET_CONFIG, "--dataset", "real"])
