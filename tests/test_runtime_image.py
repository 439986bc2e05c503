"""Image input: paths, bytes, arrays; EXIF; contract conversion rules; huge-image downscale; bad input."""
import io

import cv2
import numpy as np
import pytest
from PIL import Image

from cranio.errors import ImageError
from cranio.image import downscale, downscale_factor, load_image, prepare


def _rgb(h=30, w=40, seed=0):
    return np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)


def _png(a) -> bytes:
    ok, buf = cv2.imencode(".png", a)
    assert ok
    return buf.tobytes()


def test_path_bytes_array_agree(tmp_path):
    a = _rgb()
    data = _png(a[:, :, ::-1])  # cv2 writes BGR
    (tmp_path / "a.png").write_bytes(data)
    for src in (tmp_path / "a.png", str(tmp_path / "a.png"), data, bytearray(data), memoryview(data), a):
        out = load_image(src)
        assert out.dtype == np.uint8 and out.flags.c_contiguous
        assert np.array_equal(out, a)


@pytest.mark.parametrize("orientation,expect", [(1, "same"), (3, "rot180"), (6, "rot90cw"), (8, "rot90ccw")])
def test_exif_orientation_honoured_for_path_and_bytes(tmp_path, orientation, expect):
    a = np.zeros((40, 60, 3), np.uint8)
    a[:10, :20] = (255, 0, 0)  # red block top-left
    im = Image.fromarray(a)
    exif = im.getexif()
    exif[0x0112] = orientation
    buf = io.BytesIO()
    im.save(buf, "JPEG", exif=exif.tobytes(), quality=98)
    data = buf.getvalue()
    (tmp_path / "o.jpg").write_bytes(data)
    for src in (tmp_path / "o.jpg", data):
        out = load_image(src)
        if expect == "same":
            assert out.shape == (40, 60, 3) and out[2, 2, 0] > 200
        elif expect == "rot180":
            assert out.shape == (40, 60, 3) and out[-3, -3, 0] > 200
        elif expect == "rot90cw":  # displayed image = stored rotated 90 deg clockwise
            assert out.shape == (60, 40, 3) and out[2, -3, 0] > 200
        else:
            assert out.shape == (60, 40, 3) and out[-3, 2, 0] > 200


def test_gray_replicated():
    g = np.random.default_rng(1).integers(0, 256, (20, 30), dtype=np.uint8)
    for src in (g, g[:, :, None], _png(g)):
        out = load_image(src)
        assert out.shape == (20, 30, 3) and all(np.array_equal(out[:, :, c], g) for c in range(3))


def test_rgba_alpha_dropped_without_blending():
    rgba = np.random.default_rng(2).integers(0, 256, (20, 30, 4), dtype=np.uint8)
    rgba[..., 3] = 0  # fully transparent: blending would change the colours, dropping must not
    assert np.array_equal(load_image(rgba), rgba[:, :, :3])
    bgra = rgba[:, :, [2, 1, 0, 3]]
    assert np.array_equal(load_image(_png(bgra)), rgba[:, :, :3])


def test_16bit_shift():
    a16 = np.random.default_rng(3).integers(0, 65536, (20, 30, 3), dtype=np.uint16)
    assert np.array_equal(load_image(a16), (a16 >> 8).astype(np.uint8))
    out = load_image(_png(a16[:, :, ::-1]))
    assert np.array_equal(out, (a16 >> 8).astype(np.uint8))
    g16 = a16[:, :, 0]
    out = load_image(_png(g16))
    assert np.array_equal(out[:, :, 1], (g16 >> 8).astype(np.uint8))


def test_downscale_matches_contract_rule():
    rng = np.random.default_rng(4)
    for h, w in ((2049, 100), (4100, 300), (700, 6145), (10241, 50)):
        k = downscale_factor(h, w)
        assert k == int(np.ceil(max(h, w) / 2048))
        a = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
        out = downscale(a, k)
        hh, ww = h // k, w // k
        blocks = a[:hh * k, :ww * k].reshape(hh, k, ww, k, 3).astype(np.int64).sum(axis=(1, 3))
        ref = (blocks + (k * k) // 2) // (k * k)
        assert out.shape == (hh, ww, 3) and np.array_equal(out, ref.astype(np.uint8))
    assert downscale_factor(2048, 2048) == 1
    small = _rgb()
    img, k = prepare(small)
    assert k == 1 and img is small


def test_downscale_every_factor_bit_exact():
    """downscale() takes OpenCV's area resize for k = 2 and odd k and numpy for even k >= 4: every k gives
    the contract's round-half-up block mean, on noise and on images made of exact ties (block sums of
    kk/2 mod kk, where round-half-to-even would differ), odd sizes with remainders included."""
    rng = np.random.default_rng(7)
    for k in range(2, 10):
        for h, w in ((k * 37 + k - 1, k * 23 + 1), (k, k * 3), (k * 5, k)):
            noise = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
            ties = np.zeros((h, w, 3), np.uint8)  # one pixel per block kk/2 + m*kk (mod 256): means at .5
            ties[::k, ::k] = ((k * k) // 2 + (k * k) * rng.integers(0, 3, ties[::k, ::k].shape)) % 256
            for a in (noise, ties):
                hh, ww = h // k, w // k
                blocks = a[:hh * k, :ww * k].reshape(hh, k, ww, k, 3).astype(np.int64).sum(axis=(1, 3))
                ref = ((blocks + (k * k) // 2) // (k * k)).astype(np.uint8)
                assert np.array_equal(downscale(a, k), ref), (k, h, w)

def test_missing_empty_directory(tmp_path):
    with pytest.raises(ImageError, match="file not found"):
        load_image(tmp_path / "missing.jpg")
    (tmp_path / "empty.jpg").write_bytes(b"")
    with pytest.raises(ImageError, match="empty"):
        load_image(tmp_path / "empty.jpg")
    with pytest.raises(ImageError, match="directory"):
        load_image(tmp_path)
    with pytest.raises(ImageError, match="empty"):
        load_image(b"")


def test_truncated_jpeg_and_png(tmp_path):
    a = _rgb(200, 200)
    ok, jpg = cv2.imencode(".jpg", a)
    with pytest.raises(ImageError, match="truncated"):
        load_image(jpg.tobytes()[: len(jpg) // 2])
    png = _png(a)
    (tmp_path / "t.png").write_bytes(png[: len(png) // 2])
    with pytest.raises(ImageError, match=r"t\.png.*(truncated|corrupt)"):
        load_image(tmp_path / "t.png")


def test_jpeg_with_exif_thumbnail_is_not_mistaken_for_truncated():
    im = Image.fromarray(_rgb(64, 64))
    thumb = io.BytesIO()
    Image.fromarray(_rgb(8, 8, 1)).save(thumb, "JPEG")
    # an APP1 payload carrying a complete small JPEG (its own SOS and EOI) before the main image
    buf = io.BytesIO()
    im.save(buf, "JPEG", exif=b"Exif\x00\x00" + thumb.getvalue())
    out = load_image(buf.getvalue())
    assert out.shape == (64, 64, 3)


def test_non_image(tmp_path):
    (tmp_path / "notes.jpg").write_text("this is not an image\n" * 10)
    with pytest.raises(ImageError, match="not an image"):
        load_image(tmp_path / "notes.jpg")


def test_array_dtype_shape_nan():
    with pytest.raises(ImageError, match="float arrays are not accepted"):
        load_image(np.zeros((10, 10, 3), np.float32))
    bad = np.full((10, 10, 3), 0.5)
    bad[0, 0, 0] = np.nan
    with pytest.raises(ImageError, match="NaN"):
        load_image(bad)
    with pytest.raises(ImageError, match="dtype int32"):
        load_image(np.zeros((10, 10, 3), np.int32))
    with pytest.raises(ImageError, match="channels-first"):
        load_image(np.zeros((3, 64, 64), np.uint8))
    with pytest.raises(ImageError, match="shape"):
        load_image(np.zeros((10, 10, 5), np.uint8))
    with pytest.raises(ImageError, match="shape"):
        load_image(np.zeros((10,), np.uint8))
    with pytest.raises(ImageError, match="no pixels"):
        load_image(np.zeros((0, 10, 3), np.uint8))
    with pytest.raises(ImageError, match="unsupported image input"):
        load_image(12345)


def test_non_contiguous_array_accepted():
    a = _rgb(40, 60)
    view = a[::2, ::2]
    out = load_image(view)
    assert out.flags.c_contiguous and np.array_equal(out, view)
