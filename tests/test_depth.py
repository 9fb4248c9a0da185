"""stereodiff_jax.depth: calibration files, depth in metres, PLY clouds, the rectification check."""

import os

import cv2
import numpy as np
import pytest

from stereodiff_jax import depth
from stereodiff_jax.data import io
from stereodiff_jax.depth import rectification

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
REAL = os.path.join(os.path.dirname(REPO), "shared", "data", "real")

# Middlebury 2014, Motorcycle-perfect/calib.txt as published with the dataset
# (vision.middlebury.edu/stereo/data/scenes2014; the same lines are quoted in several public
# repositories, e.g. in comments next to code that reads this scene). The image is
# 2964 x 2000 (skimage.data.stereo_motorcycle ships it at a quarter: 741 x 500).
MOTORCYCLE_CALIB = """cam0=[3979.911 0 1244.772; 0 3979.911 1019.507; 0 0 1]
cam1=[3979.911 0 1369.115; 0 3979.911 1019.507; 0 0 1]
doffs=124.343
baseline=193.001
width=2964
height=2000
ndisp=270
isint=0
vmin=23
vmax=245
dyavg=0
dymax=0
"""

# KITTI raw, 2011_09_26_calib.zip: calib_cam_to_cam.txt, its camera 2 and 3 lines (the colour
# pair; docs/calib/kitti2015_000000.txt ships the same lines, docs/calib/README.md the source).
KITTI_CAM_TO_CAM = """calib_time: 09-Jan-2012 13:57:47
corner_dist: 9.950000e-02
S_02: 1.392000e+03 5.120000e+02
K_02: 9.597910e+02 0.000000e+00 6.960217e+02 0.000000e+00 9.569251e+02 2.241806e+02 0.000000e+00 0.000000e+00 1.000000e+00
D_02: -3.691481e-01 1.968681e-01 1.353473e-03 5.677587e-04 -6.770705e-02
R_02: 9.999758e-01 -5.267463e-03 -4.552439e-03 5.251945e-03 9.999804e-01 -3.413835e-03 4.570332e-03 3.389843e-03 9.999838e-01
T_02: 5.956621e-02 2.900141e-04 2.577209e-03
S_rect_02: 1.242000e+03 3.750000e+02
R_rect_02: 9.998817e-01 1.511453e-02 -2.841595e-03 -1.511724e-02 9.998853e-01 -9.338510e-04 2.827154e-03 9.766976e-04 9.999955e-01
P_rect_02: 7.215377e+02 0.000000e+00 6.095593e+02 4.485728e+01 0.000000e+00 7.215377e+02 1.728540e+02 2.163791e-01 0.000000e+00 0.000000e+00 1.000000e+00 2.745884e-03
S_03: 1.392000e+03 5.120000e+02
K_03: 9.037596e+02 0.000000e+00 6.957519e+02 0.000000e+00 9.019653e+02 2.242509e+02 0.000000e+00 0.000000e+00 1.000000e+00
D_03: -3.639558e-01 1.788651e-01 6.029694e-04 -3.922424e-04 -5.382460e-02
R_03: 9.995599e-01 1.699522e-02 -2.431313e-02 -1.704422e-02 9.998531e-01 -1.809756e-03 2.427880e-02 2.223358e-03 9.997028e-01
T_03: -4.731050e-01 5.551470e-03 -5.250882e-03
S_rect_03: 1.242000e+03 3.750000e+02
R_rect_03: 9.998321e-01 -7.193136e-03 1.685599e-02 7.232804e-03 9.999712e-01 -2.293585e-03 -1.683901e-02 2.415116e-03 9.998553e-01
P_rect_03: 7.215377e+02 0.000000e+00 6.095593e+02 -3.395242e+02 0.000000e+00 7.215377e+02 1.728540e+02 2.199936e+00 0.000000e+00 0.000000e+00 1.000000e+00 2.729905e-03
"""  # noqa: E501 (verbatim lines)

# The per-frame form (KITTI object benchmark training/calib/*.txt of a 2011_09_26 frame): the
# same P2 / P3 printed with 12 digits, with R0_rect and the velodyne transforms.
KITTI_PER_FRAME = """P0: 7.215377000000e+02 0.000000000000e+00 6.095593000000e+02 0.000000000000e+00 0.000000000000e+00 7.215377000000e+02 1.728540000000e+02 0.000000000000e+00 0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 0.000000000000e+00
P1: 7.215377000000e+02 0.000000000000e+00 6.095593000000e+02 -3.875744000000e+02 0.000000000000e+00 7.215377000000e+02 1.728540000000e+02 0.000000000000e+00 0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 0.000000000000e+00
P2: 7.215377000000e+02 0.000000000000e+00 6.095593000000e+02 4.485728000000e+01 0.000000000000e+00 7.215377000000e+02 1.728540000000e+02 2.163791000000e-01 0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 2.745884000000e-03
P3: 7.215377000000e+02 0.000000000000e+00 6.095593000000e+02 -3.395242000000e+02 0.000000000000e+00 7.215377000000e+02 1.728540000000e+02 2.199936000000e+00 0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 2.729905000000e-03
R0_rect: 9.999239000000e-01 9.837760000000e-03 -7.445048000000e-03 -9.869795000000e-03 9.999421000000e-01 -4.278459000000e-03 7.402527000000e-03 4.351614000000e-03 9.999631000000e-01
Tr_velo_to_cam: 7.533745000000e-03 -9.999714000000e-01 -6.166020000000e-04 -4.069766000000e-03 1.480249000000e-02 7.280733000000e-04 -9.998902000000e-01 -7.631618000000e-02 9.998621000000e-01 7.523790000000e-03 1.480755000000e-02 -2.717806000000e-01
"""  # noqa: E501 (verbatim lines)

# KITTI's colour pair: f = P2[0, 0]; B = (P2[0, 3] - P3[0, 3]) / f = (44.85728 + 339.5242) /
# 721.5377 = 0.53272 m (the rig's nominal 0.54 m).
KITTI_F, KITTI_B = 721.5377, (44.85728 + 339.5242) / 721.5377


# ---------------------------------------------------------------------------- closed forms


def _calib(**kw):
    base = dict(fx=700.0, fy=690.0, cx=63.5, cy=40.25, baseline_m=0.3, doffs=2.5)
    return depth.StereoCalibration(**{**base, **kw})


def test_fronto_parallel_plane_depth_and_points():
    c = _calib()
    z0 = 4.0  # m: disparity f B / Z - doffs = 700 * 0.3 / 4 - 2.5 = 50 px
    disp = np.full((80, 128), 50.0, np.float32)
    z = depth.disparity_to_depth(disp, c)
    assert z.dtype == np.float32
    np.testing.assert_array_equal(z, np.float32(z0))
    points, colors = depth.depth_to_points(z, c)
    assert colors is None and points.shape == (80 * 128, 3)
    np.testing.assert_allclose(points[:, 2], z0)
    # pixel (u, v) = (0, 0) is the first point: X = (0 - cx) Z / fx, Y = (0 - cy) Z / fy
    np.testing.assert_allclose(points[0], [-63.5 * 4 / 700, -40.25 * 4 / 690, 4], rtol=1e-6)
    # row-major order: the point after the first row's last is (u, v) = (0, 1)
    np.testing.assert_allclose(points[128, :2], [-63.5 * 4 / 700, (1 - 40.25) * 4 / 690],
                               rtol=1e-6)


def test_slanted_plane_depth_to_float_precision_and_points_on_the_plane():
    c = _calib()
    n = np.array([0.2, -0.5, 1.0]) / np.linalg.norm([0.2, -0.5, 1.0])
    h = 5.0  # the plane n . X = h (m)
    v, u = np.mgrid[0:80, 0:128].astype(np.float64)
    # On the plane 1 / Z = n . ((u - cx) / fx, (v - cy) / fy, 1) / h, so the disparity
    # f B / Z - doffs is linear in (u, v).
    inv_z = (n[0] * (u - c.cx) / c.fx + n[1] * (v - c.cy) / c.fy + n[2]) / h
    disp = (c.fx * c.baseline_m * inv_z - c.doffs).astype(np.float32)
    assert disp.min() > 0
    z = depth.disparity_to_depth(disp, c)
    exact = c.fx * c.baseline_m / (disp.astype(np.float64) + c.doffs)
    np.testing.assert_allclose(z, exact, rtol=2 ** -24)  # float32 rounding of the float64 value
    points, _ = depth.depth_to_points(z, c)
    np.testing.assert_allclose(points.astype(np.float64) @ n, h, rtol=1e-5)


def test_depth_is_inf_without_a_valid_disparity():
    c = _calib(doffs=2.0)
    disp = np.array([[10.0, np.nan, np.inf], [-2.0, -3.0, 0.0]], np.float32)
    z = depth.disparity_to_depth(disp, c)
    # 10 px -> 700 * 0.3 / 12 = 17.5 m; NaN, inf, d + doffs = 0 and < 0 -> inf; d = 0 -> 105 m
    np.testing.assert_array_equal(z, np.float32([[17.5, np.inf, np.inf], [np.inf, np.inf, 105]]))
    points, _ = depth.depth_to_points(z, c)
    assert points.shape == (2, 3)
    with pytest.raises(ValueError, match=r"disparity must be a \[H, W\] map"):
        depth.disparity_to_depth(np.zeros((2, 3, 1)), c)


def test_point_mask_bounds():
    z = np.array([[1.0, 2.0, 3.0, np.inf]], np.float32)
    conf = np.array([[0.9, 0.2, 0.8, 0.9]], np.float32)
    np.testing.assert_array_equal(depth.point_mask(z), [[1, 1, 1, 0]])
    np.testing.assert_array_equal(depth.point_mask(z, min_depth=1.5, max_depth=3.0), [[0, 1, 1, 0]])
    np.testing.assert_array_equal(depth.point_mask(z, confidence=conf, min_confidence=0.5),
                                  [[1, 0, 1, 0]])
    np.testing.assert_array_equal(depth.point_mask(z, uncertainty=1 - conf, max_uncertainty=0.15),
                                  [[1, 0, 0, 0]])
    with pytest.raises(ValueError, match="must match"):
        depth.point_mask(z, confidence=conf[:, :2], min_confidence=0.5)


# ---------------------------------------------------------------------------- calibration


def test_middlebury_motorcycle_calib(tmp_path):
    (tmp_path / "calib.txt").write_text(MOTORCYCLE_CALIB)
    c = depth.read_calibration(tmp_path / "calib.txt")
    assert (c.fx, c.fy, c.cx, c.cy) == (3979.911, 3979.911, 1244.772, 1019.507)
    assert c.baseline_m == pytest.approx(0.193001)  # 193.001 mm
    assert c.doffs == 124.343  # = 1369.115 - 1244.772, cam1's cx minus cam0's
    assert c.image_size == (2964, 2000) and c.cameras is None
    # 200 px: 3979.911 * 0.193001 / (200 + 124.343) = 768.1268 / 324.343 = 2.36825 m
    z = depth.disparity_to_depth(np.array([[200.0]], np.float32), c)
    assert z[0, 0] == pytest.approx(3979.911 * 0.193001 / 324.343, rel=1e-7)
    assert z[0, 0] == pytest.approx(2.36825, abs=1e-5)


def test_kitti_calib_cam_to_cam_and_per_frame_agree(tmp_path):
    (tmp_path / "calib_cam_to_cam.txt").write_text(KITTI_CAM_TO_CAM)
    (tmp_path / "000000.txt").write_text(KITTI_PER_FRAME)
    c = depth.read_calibration(tmp_path / "calib_cam_to_cam.txt")
    frame = depth.read_calibration(tmp_path / "000000.txt")
    for k in (c, frame):
        assert (k.fx, k.fy, k.cx, k.cy, k.doffs) == (KITTI_F, KITTI_F, 609.5593, 172.854, 0.0)
        assert k.baseline_m == pytest.approx(KITTI_B, rel=1e-12)
        assert k.baseline_m == pytest.approx(0.54, abs=0.01)
    assert c.image_size == (1242, 375) and frame.image_size is None
    # the unrectified cameras for --rectify: camera 3 relative to camera 2 from R_0x / T_0x
    cams = c.cameras
    assert cams.image_size == (1392, 512) and frame.cameras is None
    np.testing.assert_allclose(cams.R @ cams.R.T, np.eye(3), atol=1e-5)
    assert np.linalg.norm(cams.T) == pytest.approx(KITTI_B, abs=1e-3)  # 0.53272 against 0.53272
    assert cams.T[0] < 0  # the right camera sits at +x of the left
    # the grey pair of the per-frame file: P0 / P1, B = 387.5744 / 721.5377 = 0.537 m
    grey = depth.parse_kitti(KITTI_PER_FRAME, "000000.txt", cameras=(0, 1))
    assert grey.baseline_m == pytest.approx(387.5744 / 721.5377)
    # the file shipped for the README's cloud is the same calibration
    shipped = depth.read_calibration(os.path.join(REPO, "docs", "calib", "kitti2015_000000.txt"))
    assert (shipped.fx, shipped.baseline_m, shipped.image_size) == (c.fx, c.baseline_m, (1242, 375))


def test_plain_calibration_and_options(tmp_path):
    p = tmp_path / "phone.txt"
    p.write_text("# fx fy cx cy baseline(m)\n1400.5 1401 960, 540\n0.12\n")
    c = depth.read_calibration(p)
    assert (c.fx, c.fy, c.cx, c.cy, c.baseline_m, c.doffs) == (1400.5, 1401, 960, 540, 0.12, 0)
    assert depth.parse_plain("1 2 3 4 0.5 7.5").doffs == 7.5
    # options alone: fy = fx, principal point at the centre of a 101 x 51 image
    o = depth.calibration_from_options(fx=800, baseline=0.2, image_size=(101, 51))
    assert (o.fx, o.fy, o.cx, o.cy, o.baseline_m, o.doffs) == (800, 800, 50, 25, 0.2, 0)
    assert depth.calibration_from_options(image_size=(10, 10)) is None
    # options override a file's values
    o = depth.calibration_from_options(p, baseline=0.5, doffs=1.0)
    assert (o.fx, o.baseline_m, o.doffs) == (1400.5, 0.5, 1.0) and "--baseline" in o.source


@pytest.mark.parametrize("text, match", [
    (MOTORCYCLE_CALIB.replace("baseline=193.001\n", ""), "needs baseline"),
    (MOTORCYCLE_CALIB.replace("cam0=[3979.911 0", "cam0=[0 0"), "focal length fx must be a positive"),
    (MOTORCYCLE_CALIB.replace("; 0 0 1]\ncam1", "; 0 0]\ncam1"), "cannot parse value of 'cam0'"),
    (MOTORCYCLE_CALIB.replace("; 0 0 1]\ncam1", "]\ncam1"), "cam0 must be a 3 x 3 matrix"),
    (MOTORCYCLE_CALIB.replace("baseline=193.001", "baseline=-193.001"), "baseline must be a positive"),
    (KITTI_CAM_TO_CAM.replace("P_rect_03: 7.215377e+02 ", "P_rect_03: "), "P_rect_03 needs 12 numbers"),
    (KITTI_CAM_TO_CAM.replace("P_rect_03", "P_rect_13"), "no projection matrix of camera 3"),
    (KITTI_PER_FRAME.replace("P3: 7.215377000000e+02 0.000000000000e+00 6.095593000000e+02 -3",
                             "P3: 7.215377000000e+02 0.000000000000e+00 6.095593000000e+02 3"),
     "camera 3 is not to the right of camera 2"),
    ("1400 1400 960 540", "expected 5 or 6 numbers"),
    ("fx=1400\n", "cannot tell the calibration format"),
])
def test_bad_calibration_is_named(tmp_path, text, match):
    p = tmp_path / "bad_calib.txt"
    p.write_text(text)
    with pytest.raises(io.StereoIOError, match=match) as e:
        depth.read_calibration(p)
    assert "bad_calib.txt" in str(e.value)


def test_missing_file_and_options_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.txt: no such calibration file"):
        depth.read_calibration(tmp_path / "nope.txt")
    with pytest.raises(depth.CalibrationError, match="needs --baseline"):
        depth.calibration_from_options(fx=800, image_size=(10, 10))
    with pytest.raises(depth.CalibrationError, match="focal length fy must be a positive"):
        depth.calibration_from_options(fx=800, fy=-1, baseline=0.1, image_size=(10, 10))


def test_image_size_mismatch_scales_or_warns():
    c = depth.parse_middlebury(MOTORCYCLE_CALIB, "calib.txt")
    same, note = depth.match_image_size(c, 2964, 2000)
    assert same is c and note is None
    quarter, note = depth.match_image_size(c, 741, 500)  # skimage's Motorcycle
    assert "2964 x 2000" in note and "scaled by 0.25" in note
    assert (quarter.fx, quarter.cx, quarter.doffs) == pytest.approx((994.97775, 311.193, 31.08575))
    assert quarter.baseline_m == c.baseline_m and quarter.image_size == (741, 500)
    cropped, note = depth.match_image_size(c, 1000, 2000)
    assert cropped is c and "not a uniform scaling" in note


# ------------------------------------------------------------------------------------ PLY


def _read_ply(path):
    """An independent binary-PLY reader: the header by hand, the body with np.frombuffer."""
    data = open(path, "rb").read()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    header = data[:end].decode("ascii").splitlines()
    assert header[0] == "ply" and header[1] == "format binary_little_endian 1.0"
    count, props = None, []
    for line in header[2:-1]:
        words = line.split()
        if words[0] == "element":
            assert words[1] == "vertex" and count is None
            count = int(words[2])
        elif words[0] == "property":
            props.append((words[2], {"float": "<f4", "uchar": "u1"}[words[1]]))
        else:
            assert words[0] == "comment", line
    body = data[end:]
    dtype = np.dtype(props)
    assert len(body) == count * dtype.itemsize, "the body is exactly the vertices"
    return header, np.frombuffer(body, dtype, count)


def test_ply_header_count_and_values_read_back(tmp_path):
    rng = np.random.default_rng(0)
    points = rng.normal(size=(37, 3)).astype(np.float32)
    colors = rng.integers(0, 256, (37, 3), dtype=np.uint8)
    depth.write_ply(tmp_path / "c.ply", points, colors, comment="test cloud")
    header, v = _read_ply(tmp_path / "c.ply")
    assert header[2:] == ["comment test cloud", "element vertex 37", "property float x",
                          "property float y", "property float z", "property uchar red",
                          "property uchar green", "property uchar blue", "end_header"]
    assert v.dtype.itemsize == 15
    np.testing.assert_array_equal(np.stack([v["x"], v["y"], v["z"]], 1), points)
    np.testing.assert_array_equal(np.stack([v["red"], v["green"], v["blue"]], 1), colors)
    depth.write_ply(tmp_path / "empty.ply", np.zeros((0, 3)))
    assert _read_ply(tmp_path / "empty.ply")[1].size == 0
    with pytest.raises(ValueError, match=r"points must be \[N, 3\]"):
        depth.write_ply(tmp_path / "x.ply", np.zeros((4, 2)))


def test_depth_outputs_the_tool_writes(tmp_path):
    """What own-pair mode writes with a calibration: depth.pfm and cloud.ply, thinned by the
    depth range and the confidence."""
    c = _calib()
    rng = np.random.default_rng(1)
    disp = rng.uniform(5, 60, (30, 40)).astype(np.float32)
    disp[0, :5] = -10.0  # d + doffs < 0: no depth
    image = rng.integers(0, 256, (30, 40, 3), dtype=np.uint8)
    conf = rng.uniform(0, 1, (30, 40)).astype(np.float32)
    got = depth.write_depth_outputs(tmp_path, disp, c, image)
    z = io.read_pfm(tmp_path / "depth.pfm")
    np.testing.assert_array_equal(z, depth.disparity_to_depth(disp, c))
    assert np.isinf(z[0, :5]).all() and got["finite_depth"] == 30 * 40 - 5
    _, v = _read_ply(tmp_path / "cloud.ply")
    assert v.size == got["points"] == 30 * 40 - 5  # every finite depth is a point
    # the first point is pixel (5, 0): its colour and depth
    np.testing.assert_array_equal([v["red"][0], v["green"][0], v["blue"][0]], image[0, 5])
    assert v["z"][0] == z[0, 5]
    got = depth.write_depth_outputs(tmp_path, disp, c, image, min_depth=4.0, max_depth=12.0,
                                    confidence=conf, min_confidence=0.5)
    keep = np.isfinite(z) & (z >= 4) & (z <= 12) & (conf >= 0.5)
    assert _read_ply(tmp_path / "cloud.ply")[1].size == got["points"] == keep.sum() > 0
    np.testing.assert_array_equal(io.read_pfm(tmp_path / "depth.pfm"), z)  # depth is not thinned


# ---------------------------------------------------------------------- rectification check


def _shift_rows(img, rows):
    return cv2.warpAffine(img, np.float32([[1, 0, 0], [0, 1, rows]]), img.shape[1::-1],
                          flags=cv2.INTER_NEAREST, borderMode=cv2.BORDER_REPLICATE)


def _real_pair(name):
    d = os.path.join(REAL, name)
    if not os.path.isdir(d):
        pytest.skip(f"{d} is absent (the shared real pairs)")
    return io.read_stereo_pair(os.path.join(d, "im0.png"), os.path.join(d, "im1.png"))


def test_shifted_and_rotated_real_pair_are_flagged():
    left, right = _real_pair("mb2003_teddy")
    base = depth.vertical_offset(left, right)
    assert base.decided and not base.looks_unrectified  # measured +0.07 px, spread 0.15 px
    assert base.message().startswith("rectification check: vertical offset")
    for rows in (2, 3, -2):
        r = depth.vertical_offset(left, _shift_rows(right, rows))
        assert r.looks_unrectified and abs(r.median_dy - rows) < 0.5, (rows, r)
    msg = depth.vertical_offset(left, _shift_rows(right, 2)).message()
    assert msg.startswith("warning: the pair looks unrectified: the right view is offset "
                          "vertically by +2.1 px")
    h, w = right.shape[:2]
    rot = cv2.warpAffine(right, cv2.getRotationMatrix2D(((w - 1) / 2, (h - 1) / 2), 1.5, 1.0),
                         (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    r = depth.vertical_offset(left, rot)
    # a rotation about the centre leaves the median small and spreads dy (~ 0.026 (x - cx))
    assert r.looks_unrectified and r.spread > 2 * depth.RECTIFIED_TOLERANCE_PX, r


def test_no_real_pair_is_flagged():
    if not os.path.isdir(REAL):
        pytest.skip(f"{REAL} is absent (the shared real pairs)")
    names = sorted(n for n in os.listdir(REAL) if os.path.isfile(os.path.join(REAL, n, "im0.png")))
    assert len(names) == 20
    for name in names:
        r = depth.vertical_offset(*_real_pair(name))
        # measured: |median| <= 0.39 px (kitti2012_000000), spread <= 0.33 px (kitti2015)
        assert r.decided and not r.looks_unrectified, (name, r)


def test_texture_poor_pair_is_undecided_not_flagged():
    flat = np.full((60, 80, 3), 128, np.uint8)
    r = depth.vertical_offset(flat, flat)
    assert r.matches == 0 and not r.decided and not r.looks_unrectified
    assert r.message().startswith("note: the rectification check could not decide")
    with pytest.raises(ValueError, match="left view must be uint8"):
        depth.vertical_offset(flat.astype(np.float32), flat)


def _texture(h, w, seed):
    """Smooth random texture at several scales (SIFT finds blobs at each)."""
    rng = np.random.default_rng(seed)
    acc = np.zeros((h, w), np.float64)
    for cell in (4, 9, 21):
        small = rng.uniform(0, 1, (h // cell + 2, w // cell + 2))
        acc += cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)
    acc = (acc - acc.min()) / (acc.max() - acc.min())
    return np.repeat((acc * 255).astype(np.uint8)[..., None], 3, axis=2)


def test_rectify_pair_on_a_synthetic_rig():
    """Two cameras 0.12 m apart with a small rotation between them look at a plane 2 m away;
    the right view is the left warped by the plane's homography. Rectified, the views agree
    row by row and the baseline is |T|."""
    h, w = 240, 320
    K1 = np.array([[300.0, 0, 160], [0, 300, 120], [0, 0, 1]])
    K2 = np.array([[305.0, 0, 158], [0, 305, 123], [0, 0, 1]])
    R = cv2.Rodrigues(np.array([0.02, -0.03, 0.025]))[0]  # ~2.4 degrees
    T = np.array([-0.12, 0.004, 0.002])
    n, dist = np.array([0.0, 0.0, 1.0]), 2.0  # the plane z = 2 m in the left camera's frame
    # X_r = R X_l + T = (R + T n^T / dist) X_l on the plane, so x_r ~ K2 (R + T n^T / d) K1^-1 x_l
    H = K2 @ (R + np.outer(T, n) / dist) @ np.linalg.inv(K1)
    left = _texture(h, w, 0)
    right = cv2.warpPerspective(left, H, (w, h), flags=cv2.INTER_LINEAR,
                                borderMode=cv2.BORDER_REFLECT)
    before = depth.vertical_offset(left, right)
    assert before.looks_unrectified, before
    cams = depth.CameraPair(K_left=K1, D_left=np.zeros(5), K_right=K2, D_right=np.zeros(5),
                            R=R, T=T, image_size=(w, h))
    c = depth.StereoCalibration(fx=300, fy=300, cx=160, cy=120, baseline_m=0.12, cameras=cams)
    lr, rr, rc = depth.rectify_pair(left, right, c)
    assert lr.shape == rr.shape == left.shape and lr.dtype == np.uint8
    after = depth.vertical_offset(lr, rr)
    assert after.decided and not after.looks_unrectified, after
    assert abs(after.median_dy) < 0.3 and after.spread < 0.3, after
    assert rc.baseline_m == pytest.approx(np.linalg.norm(T), rel=1e-9)
    assert rc.doffs == 0.0 and rc.image_size == (w, h) and rc.cameras is None
    # The matches, triangulated with the new calibration, lie on a plane 2 m from the left
    # camera's centre (rectifying rotates the frame about that centre, so the distance stays).
    pl, pr = rectification.matched_points(lr, rr)
    z = rc.fx * rc.baseline_m / (pl[:, 0] - pr[:, 0])
    X = np.stack([(pl[:, 0] - rc.cx) * z / rc.fx, (pl[:, 1] - rc.cy) * z / rc.fy, z], 1)
    a = np.linalg.lstsq(X, np.ones(len(X)), rcond=None)[0]  # the plane a . X = 1
    assert 1 / np.linalg.norm(a) == pytest.approx(dist, rel=0.01)
    with pytest.raises(depth.CalibrationError, match="the cameras were calibrated on 320 x 240"):
        depth.rectify_pair(left[:, :300], right[:, :300], c)
    with pytest.raises(depth.CalibrationError, match="rectifying needs both cameras"):
        depth.rectify_pair(left, right, _calib())


def test_rectify_pair_from_the_kitti_raw_calibration():
    """KITTI's unrectified colour cameras (1392 x 512, strong distortion): rectified by
    OpenCV, the baseline is the distance between the camera centres, 0.5327 m."""
    c = depth.parse_kitti(KITTI_CAM_TO_CAM, "calib_cam_to_cam.txt")
    img = _texture(512, 1392, 3)
    lr, rr, rc = depth.rectify_pair(img, img, c)
    assert lr.shape == img.shape
    assert rc.baseline_m == pytest.approx(np.linalg.norm(c.cameras.T), rel=1e-9)
    assert rc.baseline_m == pytest.approx(KITTI_B, abs=1e-3)
    assert rc.fx > 0 and rc.doffs == 0.0



def test_own_pair_tool_writes_depth_and_cloud(tmp_path, monkeypatch, capsys):
    """evaluate.py's own-pair mode with --calib: the plumbing from the options to depth.pfm,
    cloud.ply and the rectification warning. The network is stood in for by a known disparity
    (the real one takes > 20 s to compile here; test_evaluate runs it)."""
    import ml_collections

    from stereodiff_jax import inference
    from stereodiff_jax.cli import evaluate

    h, w = 120, 160
    v, u = np.mgrid[0:h, 0:w]
    disp = (4.0 + 0.05 * u).astype(np.float32)  # 4 .. 11.95 px
    conf = (v / (h - 1)).astype(np.float32)  # 0 at the top row, 1 at the bottom

    def fake_predict(variables, left, right, **kw):
        assert left.shape == (h, w, 3)
        return inference.Prediction(refined=disp, initial=disp, confidence=conf)

    monkeypatch.setattr(inference, "predict", fake_predict)
    config = ml_collections.ConfigDict({"model": {"max_disp": 64}, "diffusion": {"num_steps": 1}})
    left = _texture(h, w, 5)
    io.write_image(tmp_path / "l.png", left)
    io.write_image(tmp_path / "r.png", _shift_rows(np.roll(left, -3, axis=1), 3))
    (tmp_path / "calib.txt").write_text("120 121 79.5 59.5 0.25\n")
    out = tmp_path / "out"

    def run(*extra):
        args = evaluate._parse(["--left", str(tmp_path / "l.png"), "--right",
                                str(tmp_path / "r.png"), "--out", str(out), *extra])
        return evaluate.own_pair(args, None, config)

    run("--calib", str(tmp_path / "calib.txt"), "--max_depth", "6", "--min_confidence", "0.5")
    captured = capsys.readouterr()
    assert ("warning: the pair looks unrectified: the right view is offset vertically by +3.0 px"
            in captured.err)
    z = io.read_pfm(out / "depth.pfm")
    np.testing.assert_allclose(z, 120 * 0.25 / disp.astype(np.float64), rtol=2 ** -24)
    _, cloud = _read_ply(out / "cloud.ply")
    keep = (z <= 6) & (conf >= 0.5)
    assert cloud.size == keep.sum() > 0 and "cloud.ply (%d points)" % keep.sum() in captured.out
    np.testing.assert_allclose(cloud["z"], z[keep])
    np.testing.assert_allclose(cloud["x"], ((u - 79.5) * z / 120)[keep], rtol=1e-6)
    np.testing.assert_array_equal(cloud["red"], left[..., 0][keep])
    # the same calibration as options
    run("--fx", "120", "--fy", "121", "--cx", "79.5", "--cy", "59.5", "--baseline", "0.25")
    assert _read_ply(out / "cloud.ply")[1].size == h * w
    with pytest.raises(SystemExit, match="--min_depth: needs a calibration"):
        run("--min_depth", "1")
    with pytest.raises(depth.CalibrationError, match="rectifying needs both cameras"):
        run("--calib", str(tmp_path / "calib.txt"), "--rectify")
