"""Uploaded bytes -> an RGB uint8 image, refusing what should not be decoded.

The format is judged by the file's magic bytes, never by a declared type or file name.
Taken: JPEG, PNG, WebP, BMP and GIF (its first frame). Refused with ``invalid_image``:
TIFF (a container of many codecs and pages, with a long history of decoder bugs, for an
input no camera streams), and every other format OpenCV could open (PPM, JPEG 2000, EXR,
HDR, ...), so that only the decoders we name face the network.

The pixel count is read from the header BEFORE anything is decoded, so a small file that
claims 50,000 x 50,000 pixels costs microseconds, not gigabytes (``image_too_large``).
Decoding is ``cv2.imdecode(IMREAD_COLOR)``: it applies the EXIF orientation and turns
grayscale, alpha, palette, CMYK and 16-bit images into 8-bit BGR; we then convert to RGB.
The answer's pixel frame is that of the decoded (EXIF-rotated) image.

A JPEG much larger than the model input is decoded at 1/2, 1/4 or 1/8 of its size
(``decode_scaled``): libjpeg scales in the DCT, so the decoder never makes the pixels the
model input would average away. A 640x480 photo for a 128-pixel model decodes at 160x120.
"""

from __future__ import annotations

from typing import Callable

import cv2
import numpy as np

from .errors import ApiError

ACCEPTED = ("JPEG", "PNG", "WebP", "BMP", "GIF")
_TAKE = "send a JPEG, PNG, WebP, BMP or GIF image"

# SOF0..SOF15 carry the frame size; C4 (DHT), C8 (JPG extension) and CC (DAC) share the range.
_JPEG_SOF = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}


def _invalid(why: str) -> ApiError:
    return ApiError("invalid_image", f"the image {why}; {_TAKE}")


def sniff(data: bytes) -> str:
    """The format's name from the magic bytes ('JPEG', 'PNG', ...), or 'unknown'."""
    if data[:3] == b"\xff\xd8\xff":
        return "JPEG"
    if data[:8] == b"\x89PNG\r\n\x1a\n":
        return "PNG"
    if data[:4] == b"RIFF" and data[8:12] == b"WEBP":
        return "WebP"
    if data[:2] == b"BM":
        return "BMP"
    if data[:6] in (b"GIF87a", b"GIF89a"):
        return "GIF"
    if data[:4] in (b"II*\x00", b"MM\x00*", b"II+\x00", b"MM\x00+"):
        return "TIFF"
    if data[4:8] == b"ftyp":
        return "HEIF/AVIF/MP4"
    if data[:12] == b"\x00\x00\x00\x0cjP  \r\n\x87\n" or data[:4] == b"\xff\x4f\xff\x51":
        return "JPEG 2000"
    return "unknown"


def _u16be(b: bytes, i: int) -> int:
    return int.from_bytes(b[i : i + 2], "big")


def _le(b: bytes, i: int, n: int, signed: bool = False) -> int:
    return int.from_bytes(b[i : i + n], "little", signed=signed)


def _jpeg_size(data: bytes) -> tuple[int, int]:
    """Walk the marker segments to the first SOF; also refuse a file cut before its end
    (libjpeg would otherwise decode the part it has and pad the rest with gray)."""
    i, n = 2, len(data)
    while i < n:
        if data[i] != 0xFF:
            raise _invalid("is a corrupt JPEG (a marker was expected)")
        while i < n and data[i] == 0xFF:  # fill bytes before a marker
            i += 1
        if i >= n:
            break
        marker = data[i]
        i += 1
        if marker == 0x01 or 0xD0 <= marker <= 0xD8:  # markers without a length
            continue
        if marker in (0xD9, 0xDA):  # end of image or start of scan before any frame header
            raise _invalid("is a corrupt JPEG (no frame header before the image data)")
        if i + 2 > n:
            break
        length = _u16be(data, i)
        if length < 2:
            raise _invalid("is a corrupt JPEG (a segment length below 2)")
        if marker in _JPEG_SOF:
            if i + 7 > n:
                break
            height, width = _u16be(data, i + 3), _u16be(data, i + 5)
            if width == 0 or height == 0:
                raise _invalid("is a JPEG whose frame header gives no size")
            # In entropy-coded data a 0xFF byte is always followed by 0x00 (byte stuffing),
            # so FF D9 after the frame header is the end-of-image marker.
            if data.find(b"\xff\xd9", i) < 0:
                raise _invalid("is a truncated JPEG (its end-of-image marker is missing)")
            return width, height
        i += length
    raise _invalid("is a truncated JPEG (the file ends inside its header)")


def _png_size(data: bytes) -> tuple[int, int]:
    if len(data) < 24 or data[12:16] != b"IHDR":
        raise _invalid("is a corrupt PNG (no IHDR header)")
    return int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")


def _webp_size(data: bytes) -> tuple[int, int]:
    chunk = data[12:16]
    if chunk == b"VP8 " and len(data) >= 30 and data[23:26] == b"\x9d\x01\x2a":
        return _le(data, 26, 2) & 0x3FFF, _le(data, 28, 2) & 0x3FFF
    if chunk == b"VP8L" and len(data) >= 25 and data[20] == 0x2F:
        bits = _le(data, 21, 4)
        return (bits & 0x3FFF) + 1, ((bits >> 14) & 0x3FFF) + 1
    if chunk == b"VP8X" and len(data) >= 30:
        return _le(data, 24, 3) + 1, _le(data, 27, 3) + 1
    raise _invalid("is a corrupt WebP (no VP8, VP8L or VP8X header)")


def _bmp_size(data: bytes) -> tuple[int, int]:
    if len(data) < 26:
        raise _invalid("is a truncated BMP")
    header = _le(data, 14, 4)
    if header == 12:  # OS/2 BITMAPCOREHEADER: 16-bit sizes
        return _le(data, 18, 2), _le(data, 20, 2)
    # BITMAPINFOHEADER and later: signed 32-bit; a negative height means top-down rows
    return _le(data, 18, 4, signed=True), abs(_le(data, 22, 4, signed=True))


def _gif_size(data: bytes) -> tuple[int, int]:
    if len(data) < 10:
        raise _invalid("is a truncated GIF")
    return _le(data, 6, 2), _le(data, 8, 2)


_SIZE = {"JPEG": _jpeg_size, "PNG": _png_size, "WebP": _webp_size, "BMP": _bmp_size, "GIF": _gif_size}


def header_size(data: bytes) -> tuple[str, int, int]:
    """(format, width, height) from the header alone, or ``invalid_image``."""
    if not data:
        raise _invalid("is empty (0 bytes)")
    fmt = sniff(data)
    if fmt not in _SIZE:
        what = "is not in a format this service reads" if fmt == "unknown" else f"is {fmt}, which this service does not take"
        raise _invalid(what)
    width, height = _SIZE[fmt](data)
    if width <= 0 or height <= 0:
        raise _invalid(f"is a {fmt} whose header gives the size {width}x{height}")
    return fmt, width, height


def check_pixels(width: int, height: int, max_pixels: int) -> None:
    if width * height > max_pixels:
        raise ApiError(
            "image_too_large",
            f"the image is {width}x{height} = {width * height:,} pixels, more than the {max_pixels:,} "
            "this service decodes (LLGD_MAX_PIXELS); send a smaller image",
        )


# libjpeg's DCT scalings that OpenCV exposes, largest first
_REDUCED = ((8, cv2.IMREAD_REDUCED_COLOR_8), (4, cv2.IMREAD_REDUCED_COLOR_4), (2, cv2.IMREAD_REDUCED_COLOR_2))

Needs = Callable[[int, int], tuple[int, int]]  # (W, H) of the image -> the (w, h) its consumer resizes it to


def reduction(fmt: str, width: int, height: int, needs: Needs | None) -> tuple[int, int]:
    """(factor, OpenCV flag) to decode at: the largest JPEG scaling that divides both sides
    (so the scaled frame is the original one divided exactly, and a rectangle maps back by
    one factor) and keeps each side at least what ``needs`` resizes it to (so the consumer
    still only shrinks). (1, IMREAD_COLOR) otherwise. Both tests read the same whatever the
    EXIF orientation, which may swap the sides after this header was read."""
    if fmt == "JPEG" and needs is not None:
        need_w, need_h = needs(width, height)
        for factor, flag in _REDUCED:
            if width % factor == 0 and height % factor == 0 and width // factor >= need_w and height // factor >= need_h:
                return factor, flag
    return 1, cv2.IMREAD_COLOR


def decode(data: bytes, max_pixels: int) -> np.ndarray:
    """(H, W, 3) uint8 RGB from encoded bytes, or ``ApiError`` (invalid_image / image_too_large)."""
    return decode_scaled(data, max_pixels, None)[0]


def decode_scaled(data: bytes, max_pixels: int, needs: Needs | None) -> tuple[np.ndarray, int]:
    """(RGB image, factor): the image decoded at 1 / ``factor`` of its size in each axis
    (``reduction``), so pixel (i, j) of it covers pixels [factor i, factor (i + 1)) of the
    original; or ``ApiError`` (invalid_image / image_too_large)."""
    fmt, width, height = header_size(data)
    check_pixels(width, height, max_pixels)
    factor, flag = reduction(fmt, width, height, needs)
    try:
        bgr = cv2.imdecode(np.frombuffer(data, np.uint8), flag)
    except cv2.error as exc:  # a decoder that raises instead of returning None
        raise _invalid(f"could not be decoded as {fmt} ({str(exc).strip().splitlines()[-1][:200]})") from None
    if bgr is None or bgr.ndim != 3 or bgr.shape[2] != 3 or bgr.size == 0:
        raise _invalid(f"could not be decoded as {fmt} (corrupt or truncated data)")
    check_pixels(bgr.shape[1], bgr.shape[0], max_pixels)  # a GIF frame may exceed its screen size
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), factor  # 25x faster than a reversed-axis copy
