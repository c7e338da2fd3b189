"""Decoding uploads: formats judged by their bytes, sizes read from headers before any
decoding, odd but valid images turned into 8-bit RGB, EXIF orientation applied."""

from __future__ import annotations

import struct
import time
import zlib

import cv2
import numpy as np
import pytest

from service.errors import ApiError
from service.imaging import decode, decode_scaled, header_size, reduction, sniff

MP = 25_000_000


def enc(image: np.ndarray, ext: str, params: list[int] | None = None) -> bytes:
    ok, data = cv2.imencode(ext, image, params or [])
    assert ok
    return data.tobytes()


def bgr(w: int = 40, h: int = 30, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 255, (h, w, 3), dtype=np.uint8)


def code_of(data: bytes, max_pixels: int = MP) -> str:
    with pytest.raises(ApiError) as err:
        decode(data, max_pixels)
    return err.value.code


def png_header_only(width: int, height: int) -> bytes:
    """A PNG signature and a valid IHDR claiming ``width x height``, and no pixel data."""
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    chunk = struct.pack(">I", 13) + b"IHDR" + ihdr + struct.pack(">I", zlib.crc32(b"IHDR" + ihdr))
    return b"\x89PNG\r\n\x1a\n" + chunk


@pytest.mark.parametrize(
    "ext,params,name",
    [
        (".png", [], "PNG"),
        (".jpg", [], "JPEG"),
        (".jpg", [cv2.IMWRITE_JPEG_PROGRESSIVE, 1], "JPEG"),
        (".webp", [cv2.IMWRITE_WEBP_QUALITY, 80], "WebP"),  # lossy: VP8
        (".webp", [cv2.IMWRITE_WEBP_QUALITY, 101], "WebP"),  # lossless: VP8L
        (".bmp", [], "BMP"),
        (".gif", [], "GIF"),
    ],
)
def test_each_accepted_format_is_sniffed_sized_and_decoded(ext, params, name):
    image = bgr(41, 27)
    data = enc(image, ext, params)
    assert sniff(data) == name
    assert header_size(data) == (name, 41, 27)
    rgb = decode(data, MP)
    assert rgb.shape == (27, 41, 3) and rgb.dtype == np.uint8
    if ext in (".png", ".bmp"):  # lossless: exactly the pixels, in RGB order
        np.testing.assert_array_equal(rgb, image[:, :, ::-1])


def test_a_signature_decides_and_a_lie_in_it_is_caught():
    data = enc(bgr(), ".png")
    assert sniff(b"GIF89a" + data) == "GIF"  # judged by the bytes: a GIF header, bogus sizes
    assert code_of(b"GIF89a\x00\x01\x00\x01" + data[10:]) == "invalid_image"


def test_a_huge_header_is_refused_before_decoding():
    data = png_header_only(50_000, 50_000)
    start = time.perf_counter()
    with pytest.raises(ApiError) as err:
        decode(data, MP)
    assert time.perf_counter() - start < 0.05  # nothing was allocated for 2.5 G pixels
    assert err.value.code == "image_too_large" and err.value.status == 413
    assert "50000x50000" in err.value.message and "LLGD_MAX_PIXELS" in err.value.message


@pytest.mark.parametrize("ext", [".png", ".jpg", ".webp", ".bmp", ".gif"])
def test_the_pixel_limit_applies_to_every_format(ext):
    data = enc(bgr(100, 50), ext)
    assert decode(data, 5000).shape == (50, 100, 3)
    assert code_of(data, max_pixels=4999) == "image_too_large"


@pytest.mark.parametrize(
    "data,why",
    [
        (b"", "empty"),
        (bytes(np.random.default_rng(1).integers(0, 256, 5000, dtype=np.uint8)), "not in a format"),
        (b"II*\x00" + b"\x00" * 100, "TIFF"),
        (b"\x00\x00\x00\x18ftypheic" + b"\x00" * 64, "HEIF"),
        (b"P6\n4 4\n255\n" + b"\x00" * 48, "not in a format"),  # PPM: OpenCV reads it, we do not take it
    ],
)
def test_unreadable_or_untaken_bytes_are_invalid_images(data, why):
    with pytest.raises(ApiError) as err:
        decode(data, MP)
    assert err.value.code == "invalid_image" and err.value.status == 400
    assert why in err.value.message and "send a JPEG, PNG, WebP, BMP or GIF" in err.value.message


def test_a_real_tiff_is_refused_though_opencv_could_read_it():
    data = enc(bgr(), ".tiff")
    assert cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR) is not None
    assert code_of(data) == "invalid_image"


@pytest.mark.parametrize("keep", [0.3, 0.7, 0.98])
def test_truncated_files_are_refused(keep):
    for ext in (".jpg", ".png", ".webp"):
        data = enc(bgr(64, 48), ext)
        assert code_of(data[: int(len(data) * keep)]) == "invalid_image", ext


def test_a_jpeg_cut_just_before_its_end_marker_is_refused():
    data = enc(bgr(64, 48), ".jpg")
    assert data.endswith(b"\xff\xd9")
    assert code_of(data[:-2]) == "invalid_image"
    assert decode(data + b"trailing bytes some cameras add", MP).shape == (48, 64, 3)


def test_gray_alpha_and_16_bit_become_8_bit_rgb():
    gray = np.random.default_rng(2).integers(0, 255, (20, 30), dtype=np.uint8)
    out = decode(enc(gray, ".png"), MP)
    assert out.shape == (20, 30, 3) and out.dtype == np.uint8
    np.testing.assert_array_equal(out[:, :, 0], gray)

    rgba = np.dstack([bgr(30, 20), np.full((20, 30), 7, np.uint8)])
    out = decode(enc(rgba, ".png"), MP)
    assert out.shape == (20, 30, 3)
    np.testing.assert_array_equal(out, rgba[:, :, 2::-1])

    deep = (bgr(30, 20).astype(np.uint16) * 257)  # 16-bit, same picture
    out = decode(enc(deep, ".png"), MP)
    assert out.dtype == np.uint8 and out.shape == (20, 30, 3)
    np.testing.assert_array_equal(out, bgr(30, 20)[:, :, ::-1])


def test_tiny_and_extreme_aspect_images_decode():
    assert decode(enc(bgr(1, 1), ".png"), MP).shape == (1, 1, 3)
    assert decode(enc(bgr(20_000, 10), ".png"), MP).shape == (10, 20_000, 3)


def with_exif_orientation(jpeg: bytes, orientation: int) -> bytes:
    """The JPEG with an APP1 Exif segment holding only the Orientation tag (0x0112)."""
    tiff = b"MM\x00\x2a" + struct.pack(">I", 8)  # big-endian TIFF header, IFD at offset 8
    ifd = struct.pack(">H", 1) + struct.pack(">HHIHH", 0x0112, 3, 1, orientation, 0) + struct.pack(">I", 0)
    payload = b"Exif\x00\x00" + tiff + ifd
    app1 = b"\xff\xe1" + struct.pack(">H", len(payload) + 2) + payload
    return jpeg[:2] + app1 + jpeg[2:]


def test_exif_orientation_is_applied_and_sets_the_frame():
    image = np.zeros((30, 60, 3), np.uint8)
    image[:, :30] = (0, 0, 255)  # left half red (BGR), right half black
    plain = enc(image, ".jpg", [cv2.IMWRITE_JPEG_QUALITY, 95])
    assert header_size(plain)[1:] == (60, 30)
    rotated = decode(with_exif_orientation(plain, 6), MP)  # 6: rotate 90 degrees clockwise to view
    assert rotated.shape == (60, 30, 3)  # the answer's frame is the upright one
    top, bottom = rotated[:20].mean(axis=(0, 1)), rotated[-20:].mean(axis=(0, 1))
    assert top[0] > 200 and bottom[0] < 50  # the red (RGB channel 0) half is now on top


def test_corrupt_headers_are_invalid_not_crashes():
    jpeg = enc(bgr(), ".jpg")
    cases = [
        b"\xff\xd8\xff",  # a JPEG signature and nothing else
        b"\xff\xd8\xff\xe0\x00\x01" + b"\x00" * 20,  # a segment length below 2
        b"\xff\xd8\xff\xda\x00\x08" + b"\x00" * 20,  # scan before a frame header
        jpeg[:2] + b"\xff\xc0\x00\x11\x08\x00\x00\x00\x10" + jpeg[2:],  # SOF with height 0
        b"\x89PNG\r\n\x1a\n\x00\x00\x00\x0dIDAT",  # no IHDR
        png_header_only(0, 10),
        b"RIFF\x00\x00\x00\x00WEBPVP8X",  # too short
        b"BM" + b"\x00" * 10,
        b"BM" + b"\x00" * 12 + struct.pack("<Iii", 40, -5, 10) + b"\x00" * 30,  # negative width
        b"GIF89a\x00\x00",
    ]
    for data in cases:
        assert code_of(data) == "invalid_image", data[:16]


def test_cmyk_jpeg_animated_gif_and_extended_webp():
    """Files OpenCV cannot write, made with Pillow (installed with the train extra)."""
    import io

    Image = pytest.importorskip("PIL.Image")

    def saved(image, fmt: str, **options) -> bytes:
        out = io.BytesIO()
        image.save(out, fmt, **options)
        return out.getvalue()

    rgb = bgr(40, 30)[:, :, ::-1]
    cmyk = saved(Image.fromarray(rgb).convert("CMYK"), "JPEG", quality=95)
    out = decode(cmyk, MP)
    assert out.shape == (30, 40, 3) and np.abs(out.astype(int) - rgb).mean() < 25  # the colours survive

    frames = [Image.fromarray(np.full((20, 30, 3), 40 * i, np.uint8)) for i in range(3)]
    assert decode(saved(frames[0], "GIF", save_all=True, append_images=frames[1:]), MP).shape == (20, 30, 3)
    animated = saved(frames[0], "WEBP", save_all=True, append_images=frames[1:])
    alpha = saved(Image.fromarray(np.dstack([rgb, np.full((30, 40), 9, np.uint8)]), "RGBA"), "WEBP")
    for data, size in ((animated, (30, 20)), (alpha, (40, 30))):
        assert data[12:16] == b"VP8X" and header_size(data) == ("WebP", *size)
        assert decode(data, MP).shape == (size[1], size[0], 3)


# --- JPEGs decoded at the scale the model needs -------------------------------------------

def letterbox_128(w: int, h: int) -> tuple[int, int]:
    s = min(128 / w, 128 / h)
    return round(w * s), round(h * s)


@pytest.mark.parametrize("size, factor", [
    ((640, 480), 4),  # 160x120 still covers the 128x96 the model resizes it to
    ((1920, 1080), 8),  # 240x135 >= 128x72
    ((1280, 720), 8),
    ((256, 192), 2),
    ((200, 150), 1),  # half would be 100 wide, less than the 128 it is resized to
    ((644, 484), 4),
    ((642, 480), 2),  # 642 is not a multiple of 4: the frame would not divide exactly
    ((641, 480), 1),
])
def test_a_large_jpeg_decodes_at_the_largest_exact_scale_that_still_covers_the_model_input(size, factor):
    w, h = size
    rgb, got = decode_scaled(enc(bgr(w, h), ".jpg"), MP, letterbox_128)
    assert got == factor and rgb.shape == (h // factor, w // factor, 3)


def test_only_jpegs_are_scaled_and_only_when_asked():
    assert decode_scaled(enc(bgr(640, 480), ".png"), MP, letterbox_128)[1] == 1
    assert decode_scaled(enc(bgr(640, 480), ".jpg"), MP, None)[1] == 1
    assert reduction("JPEG", 640, 480, lambda w, h: (640, 480)) == (1, cv2.IMREAD_COLOR)


def test_a_scaled_decode_is_the_image_averaged_down():
    """libjpeg's 1/4 DCT scaling against the full decode averaged over 4x4 blocks: the same
    picture to within JPEG rounding, so the model sees what it would have seen."""
    yy, xx = np.mgrid[0:480, 0:640]
    smooth = np.stack([xx * 255 // 640, yy * 255 // 480, (xx + yy) * 255 // 1120], -1).astype(np.uint8)
    cv2.circle(smooth, (320, 240), 90, (30, 200, 60), -1)
    data = enc(smooth, ".jpg", [cv2.IMWRITE_JPEG_QUALITY, 90])
    full = decode(data, MP)
    small, factor = decode_scaled(data, MP, letterbox_128)
    assert factor == 4
    averaged = cv2.resize(full, (160, 120), interpolation=cv2.INTER_AREA)
    diff = np.abs(small.astype(int) - averaged.astype(int))
    assert diff.mean() < 2.0 and np.percentile(diff, 99) < 16


def test_a_scaled_decode_keeps_the_exif_orientation():
    plain = enc(bgr(640, 480), ".jpg")
    small, factor = decode_scaled(with_exif_orientation(plain, 6), MP, letterbox_128)
    assert factor == 4 and small.shape == (160, 120, 3)  # turned: 480 wide, 640 high, at 1/4
