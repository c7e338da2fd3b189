"""How an image argument becomes the uploaded file: paths and bytes as they are, arrays
(RGB) encoded once, losslessly (BMP while small, PNG beyond or for 16-bit and alpha) or as
JPEG at a stated quality."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from llgd_client._images import BMP_MAX_BYTES, decode_rgb, encode_image


def rgb(h: int, w: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)


def decoded(data: bytes, flags: int = cv2.IMREAD_UNCHANGED) -> np.ndarray:
    return cv2.imdecode(np.frombuffer(data, np.uint8), flags)


def test_small_rgb_arrays_go_as_bmp_with_the_same_pixels():
    a = rgb(48, 64)
    name, data, media = encode_image(a)
    assert (name, media, data[:2]) == ("image.bmp", "image/bmp", b"BM")
    np.testing.assert_array_equal(decoded(data)[:, :, ::-1], a)  # the file holds the RGB colours


def test_large_arrays_go_as_png_and_stay_lossless():
    side = int((BMP_MAX_BYTES / 3) ** 0.5) + 8
    a = rgb(side, side)
    assert a.nbytes > BMP_MAX_BYTES
    name, data, media = encode_image(a)
    assert (media, data[:8]) == ("image/png", b"\x89PNG\r\n\x1a\n")
    np.testing.assert_array_equal(decoded(data)[:, :, ::-1], a)


@pytest.mark.parametrize("array", [np.arange(48 * 64, dtype=np.uint16).reshape(48, 64) * 13,
                                   np.dstack([rgb(48, 64), np.full((48, 64), 200, np.uint8)])],
                         ids=["uint16-gray", "rgba"])
def test_16_bit_and_alpha_go_as_png_with_every_bit(array):
    _, data, media = encode_image(array)
    assert media == "image/png"
    back = decoded(data)
    if array.ndim == 3:
        back = back[:, :, [2, 1, 0, 3]]
    np.testing.assert_array_equal(back, array)


def test_jpeg_at_a_stated_quality():
    a = cv2.GaussianBlur(rgb(96, 128), (9, 9), 3)  # smooth, as photos are
    small, best = encode_image(a, jpeg_quality=30)[1], encode_image(a, jpeg_quality=95)[1]
    assert small[:2] == best[:2] == b"\xff\xd8" and len(small) < len(best)
    assert np.abs(decoded(best, cv2.IMREAD_COLOR)[:, :, ::-1].astype(int) - a).mean() < 3  # RGB kept
    with pytest.raises(ValueError):
        encode_image(np.zeros((8, 8, 4), np.uint8), jpeg_quality=90)


def test_paths_and_bytes_are_sent_as_they_are(tmp_path):
    path = tmp_path / "scene.png"
    assert cv2.imwrite(str(path), rgb(8, 8))
    assert encode_image(path)[1] == path.read_bytes() == encode_image(str(path))[1]
    assert encode_image(bytearray(b"abc"))[1] == b"abc"
    with pytest.raises(ValueError):
        encode_image(b"")
    with pytest.raises(TypeError):
        encode_image(12)


def test_decode_rgb_reads_files_as_rgb(tmp_path):
    a = rgb(8, 8)
    path = tmp_path / "a.png"
    assert cv2.imwrite(str(path), a[:, :, ::-1])
    np.testing.assert_array_equal(decode_rgb(path), a)
    np.testing.assert_array_equal(decode_rgb(a), a)
    assert decode_rgb(a[:, :, 0]).shape == (8, 8, 3)
