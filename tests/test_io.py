import struct
import warnings
import zlib

import cv2
import numpy as np
import pytest

from stereodiff_jax.data import io


def test_pfm_hand_written_bytes_little_endian():
    # 2 x 2 single channel, little endian (negative scale); rows stored bottom to top:
    # the file's first row [3, 4] is the image's bottom row.
    data = b"Pf\n2 2\n-1.0\n" + struct.pack("<4f", 3.0, 4.0, 1.0, 2.0)
    np.testing.assert_array_equal(io.parse_pfm(data), [[1.0, 2.0], [3.0, 4.0]])


def test_pfm_hand_written_bytes_big_endian_colour():
    data = b"PF\n1 1\n1.0\n" + struct.pack(">3f", 0.5, -2.0, 7.25)
    out = io.parse_pfm(data)
    assert out.shape == (1, 1, 3) and out.dtype == np.float32
    np.testing.assert_array_equal(out[0, 0], [0.5, -2.0, 7.25])


@pytest.mark.parametrize("little", [True, False])
@pytest.mark.parametrize("shape", [(3, 5), (4, 2, 3)])
def test_pfm_round_trip(tmp_path, little, shape):
    a = np.random.default_rng(0).normal(size=shape).astype(np.float32)
    a.flat[0] = np.inf
    p = tmp_path / "x.pfm"
    io.write_pfm(p, a, little_endian=little)
    np.testing.assert_array_equal(io.read_pfm(p), a)


def test_pfm_errors_name_the_file(tmp_path):
    p = tmp_path / "trunc.pfm"
    p.write_bytes(b"Pf\n4 4\n-1.0\n" + b"\0" * 20)
    with pytest.raises(io.StereoIOError, match=r"trunc\.pfm: truncated PFM data"):
        io.read_pfm(p)
    q = tmp_path / "bad.pfm"
    q.write_bytes(b"P6\n4 4\n255\n")
    with pytest.raises(io.StereoIOError, match=r"bad\.pfm: not a PFM"):
        io.read_pfm(q)
    with pytest.raises(FileNotFoundError, match="missing.pfm"):
        io.read_pfm(tmp_path / "missing.pfm")
    r = tmp_path / "hdr.pfm"
    r.write_bytes(b"Pf\n4")
    with pytest.raises(io.StereoIOError, match=r"hdr\.pfm: truncated PFM header"):
        io.read_pfm(r)


def test_kitti_png_with_zeros(tmp_path):
    raw = np.array([[0, 256, 1], [65535, 0, 512 + 128]], dtype=np.uint16)
    p = tmp_path / "000000_10.png"
    cv2.imwrite(str(p), raw)
    disp, valid = io.read_kitti_disparity(p)
    np.testing.assert_array_equal(valid, raw > 0)
    np.testing.assert_allclose(disp, [[0, 1.0, 1 / 256], [65535 / 256, 0, 2.5]])
    assert disp.dtype == np.float32


def test_kitti_write_never_writes_valid_as_zero(tmp_path):
    d = np.array([[0.001, 0.0, -3.0], [np.nan, 12.5, 1000.0]])
    p = tmp_path / "out.png"
    with pytest.warns(UserWarning, match="clipped"):
        io.write_kitti_disparity(p, d)
    raw = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint16
    np.testing.assert_array_equal(raw, [[1, 0, 0], [0, 3200, 65535]])
    disp, valid = io.read_kitti_disparity(p)
    np.testing.assert_array_equal(valid, [[True, False, False], [False, True, True]])


def test_kitti_round_trip(tmp_path):
    d = np.round(np.random.default_rng(1).uniform(0.5, 200, (7, 9)) * 256) / 256
    p = tmp_path / "rt.png"
    io.write_kitti_disparity(p, d)
    back, valid = io.read_kitti_disparity(p)
    assert valid.all()
    np.testing.assert_allclose(back, d, atol=1e-6)


def test_kitti_rejects_wrong_formats(tmp_path):
    p = tmp_path / "rgb8.png"
    cv2.imwrite(str(p), np.zeros((4, 4, 3), np.uint8))
    with pytest.raises(io.StereoIOError, match=r"rgb8\.png: KITTI disparity must be a uint16"):
        io.read_kitti_disparity(p)
    good = tmp_path / "good.png"
    cv2.imwrite(str(good), np.ones((30, 30), np.uint16) * 300)
    data = good.read_bytes()
    t = tmp_path / "truncated.png"
    t.write_bytes(data[: len(data) // 2])
    with pytest.raises(io.StereoIOError, match=r"truncated\.png: truncated PNG"):
        io.read_kitti_disparity(t)
    g = tmp_path / "garbage.png"
    g.write_bytes(b"not an image at all")
    with pytest.raises(io.StereoIOError, match=r"garbage\.png: not a readable image"):
        io.read_kitti_disparity(g)


def test_read_image_conversions(tmp_path):
    rgb = np.zeros((2, 3, 3), np.uint8)
    rgb[..., 0] = 200  # red
    p = tmp_path / "rgb.png"
    io.write_image(p, rgb)
    np.testing.assert_array_equal(io.read_image(p), rgb)  # RGB order preserved
    grey = tmp_path / "grey.png"
    cv2.imwrite(str(grey), np.full((2, 2), 77, np.uint8))
    with pytest.warns(UserWarning, match=r"grey\.png: grayscale image expanded"):
        out = io.read_image(grey)
    assert out.shape == (2, 2, 3) and (out == 77).all()
    deep = tmp_path / "deep.png"
    cv2.imwrite(str(deep), np.full((2, 2, 3), 65535, np.uint16))
    with pytest.warns(UserWarning, match=r"deep\.png: 16-bit image scaled"):
        out = io.read_image(deep)
    assert out.dtype == np.uint8 and (out == 255).all()


def _png_chunk(kind: bytes, payload: bytes) -> bytes:
    return (struct.pack(">I", len(payload)) + kind + payload
            + struct.pack(">I", zlib.crc32(kind + payload) & 0xFFFFFFFF))


def _palette_png(indices: np.ndarray, palette: list, alpha: list = None) -> bytes:
    """A colour-type-3 (palette) PNG written by hand: 8-bit indices into `palette`."""
    h, w = indices.shape
    raw = b"".join(b"\x00" + bytes(row.astype(np.uint8)) for row in indices)
    out = b"\x89PNG\r\n\x1a\n" + _png_chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 3, 0, 0, 0))
    out += _png_chunk(b"PLTE", bytes(np.asarray(palette, np.uint8).reshape(-1)))
    if alpha is not None:
        out += _png_chunk(b"tRNS", bytes(alpha))
    return out + _png_chunk(b"IDAT", zlib.compress(raw)) + _png_chunk(b"IEND", b"")


def test_rgba_palette_and_jpeg_with_trailing_data_read_correctly(tmp_path):
    rgb = np.zeros((4, 5, 3), np.uint8)
    rgb[..., 0], rgb[..., 1], rgb[:, 2:, 2] = 200, 30, 90
    rgba = tmp_path / "rgba.png"
    cv2.imwrite(str(rgba), np.concatenate([rgb[..., ::-1], np.full((4, 5, 1), 128, np.uint8)], 2))
    with pytest.warns(UserWarning, match=r"rgba\.png: alpha channel dropped"):
        np.testing.assert_array_equal(io.read_image(rgba), rgb)
    palette = [(10, 20, 30), (200, 100, 0), (0, 255, 7)]
    idx = np.array([[0, 1, 2, 1], [2, 2, 0, 1]])
    expect = np.asarray(palette, np.uint8)[idx]
    (tmp_path / "pal.png").write_bytes(_palette_png(idx, palette))
    np.testing.assert_array_equal(io.read_image(tmp_path / "pal.png"), expect)
    (tmp_path / "pal_t.png").write_bytes(_palette_png(idx, palette, alpha=[255, 0, 128]))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the transparency may come back as alpha: dropped
        np.testing.assert_array_equal(io.read_image(tmp_path / "pal_t.png"), expect)
    yy, xx = np.mgrid[0:16, 0:24]
    big = np.stack([xx * 10, yy * 15, 120 + 0 * xx], -1).astype(np.uint8)  # smooth: JPEG-friendly
    ok, jpg = cv2.imencode(".jpg", big[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, 100])
    jpg = jpg.tobytes()
    (tmp_path / "plain.jpg").write_bytes(jpg)
    plain = io.read_image(tmp_path / "plain.jpg")
    assert np.abs(plain.astype(int) - big).mean() < 8  # quality 100: close to the original
    for tail in (b"MPF trailer \xff\xd8 written by a phone", b"\x00" * 100):
        (tmp_path / "tail.jpg").write_bytes(jpg + tail)
        np.testing.assert_array_equal(io.read_image(tmp_path / "tail.jpg"), plain)
    (tmp_path / "cut.jpg").write_bytes(jpg[: len(jpg) // 2])
    with pytest.raises(io.StereoIOError, match=r"cut\.jpg: truncated JPEG"):
        io.read_image(tmp_path / "cut.jpg")
    progressive = cv2.imencode(".jpg", big, [cv2.IMWRITE_JPEG_PROGRESSIVE, 1])[1].tobytes()
    (tmp_path / "prog.jpg").write_bytes(progressive + b"junk")
    assert io.read_image(tmp_path / "prog.jpg").shape == (16, 24, 3)


def test_non_image_files_are_named(tmp_path):
    (tmp_path / "notes.png").write_text("this is not an image")
    with pytest.raises(io.StereoIOError, match=r"notes\.png: not a readable image"):
        io.read_image(tmp_path / "notes.png")
    (tmp_path / "empty.jpg").write_bytes(b"")
    with pytest.raises(io.StereoIOError, match=r"empty\.jpg: empty file"):
        io.read_image(tmp_path / "empty.jpg")
    with pytest.raises(FileNotFoundError, match=r"missing\.png"):
        io.read_image(tmp_path / "missing.png")


def test_read_stereo_pair_size_mismatch(tmp_path):
    io.write_image(tmp_path / "l.png", np.zeros((4, 6, 3), np.uint8))
    io.write_image(tmp_path / "r.png", np.zeros((4, 5, 3), np.uint8))
    with pytest.raises(io.StereoIOError, match=r"l\.png is 6x4.*r\.png is 5x4"):
        io.read_stereo_pair(tmp_path / "l.png", tmp_path / "r.png")


def test_calib_parsing(tmp_path):
    text = (
        "cam0=[3997.684 0 1176.728; 0 3997.684 1011.728; 0 0 1]\n"
        "cam1=[3997.684 0 1307.839; 0 3997.684 1011.728; 0 0 1]\n"
        "doffs=131.111\nbaseline=193.001\nwidth=2964\nheight=1988\nndisp=280\nisint=0\n"
        "vmin=31\nvmax=257\ndyavg=0.918\ndymax=1.516\n"
    )
    p = tmp_path / "calib.txt"
    p.write_text(text)
    c = io.read_calib(p)
    assert c["ndisp"] == 280 and isinstance(c["ndisp"], int)
    assert c["cam0"].shape == (3, 3) and c["cam0"][0, 2] == pytest.approx(1176.728)
    assert c["doffs"] == pytest.approx(131.111) and c["baseline"] == pytest.approx(193.001)
    bad = tmp_path / "bad_calib.txt"
    bad.write_text("ndisp=abc\n")
    with pytest.raises(io.StereoIOError, match=r"bad_calib\.txt:1: cannot parse value of 'ndisp'"):
        io.read_calib(bad)
