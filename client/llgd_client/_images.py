"""What ``grasp()`` sends as the image: a file path, encoded bytes, or a numpy array.

Paths and bytes go as they are (the server judges the format by the bytes). A numpy array
is **RGB** (``(H, W, 3)``; ``(H, W)`` gray and ``(H, W, 4)`` RGBA are taken too), uint8 or
uint16, as ``PIL`` and ``matplotlib`` give it; an array from ``cv2.imread`` is BGR: turn it
with ``cv2.cvtColor(img, cv2.COLOR_BGR2RGB)`` first. It is encoded once per call, before
any retry. Lossless by default: 8-bit gray or RGB up to ``BMP_MAX_BYTES`` of pixels as
BMP, anything else as PNG; or JPEG at the client's ``jpeg_quality``.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Union

# A path, the bytes of an image file, or a numpy array (typed loosely: numpy is optional).
ImageInput = Union[str, "os.PathLike[str]", bytes, bytearray, memoryview, Any]

# Lossless encoding of arrays, measured on a 640x480 synthetic scene (noisy, as photos are):
# BMP 0.1 ms to encode and to decode, 0.9 MB; PNG at level 1 25-45 ms and 10 ms, 0.5 MB.
# Raw pixels win while the upload is small (about 7 ms for 0.9 MB on gigabit); past
# BMP_MAX_BYTES the bytes dominate and near the service's 10 MiB default limit, so PNG.
BMP_MAX_BYTES = 4 * 1024 * 1024
PNG_COMPRESSION = 1  # several times faster than OpenCV's default 3, for a slightly larger file
# As docs/client.md installs it: the distribution is not on an index, it is the checkout's client/.
DRAW_EXTRA_HINT = "install the draw extra: pip install './client[draw]' (from the LLGD checkout)"


def encode_image(image: ImageInput, jpeg_quality: int | None = None) -> tuple[str, bytes, str]:
    """-> (file name, bytes, media type) for the multipart ``image`` part."""
    if isinstance(image, (str, os.PathLike)):
        path = Path(image)
        if not path.is_file():
            raise FileNotFoundError(f"no image file at {str(path)!r}")
        return path.name, path.read_bytes(), "application/octet-stream"
    if isinstance(image, (bytes, bytearray, memoryview)):
        data = bytes(image)
        if not data:
            raise ValueError("the image bytes are empty")
        return "image", data, "application/octet-stream"
    if type(image).__module__ == "numpy" and hasattr(image, "shape"):
        return encode_array(image, jpeg_quality)
    raise TypeError(f"image must be a path, bytes or a numpy array, not {type(image).__name__}")


def encode_array(array: Any, jpeg_quality: int | None = None) -> tuple[str, bytes, str]:
    try:
        import cv2
        import numpy as np
    except ImportError:
        raise ImportError(f"sending a numpy array needs numpy and OpenCV: {DRAW_EXTRA_HINT}") from None
    a = np.asarray(array)
    if a.dtype not in (np.uint8, np.uint16):
        raise TypeError(f"the array must be uint8 or uint16, not {a.dtype} (scale floats to 0-255 and cast)")
    if a.ndim == 3 and a.shape[2] == 1:
        a = a[:, :, 0]
    if a.ndim == 2:
        bgr = a
    elif a.ndim == 3 and a.shape[2] == 3:
        bgr = a[:, :, ::-1]  # OpenCV encodes BGR: RGB in, the same colours in the file
    elif a.ndim == 3 and a.shape[2] == 4:
        bgr = a[:, :, [2, 1, 0, 3]]
    else:
        raise ValueError(f"the array must be (H, W), (H, W, 3) RGB or (H, W, 4) RGBA; got shape {a.shape}")
    if jpeg_quality is None:
        if a.dtype == np.uint8 and (a.ndim == 2 or a.shape[2] == 3) and a.nbytes <= BMP_MAX_BYTES:
            ok, buf = cv2.imencode(".bmp", np.ascontiguousarray(bgr))
            name, media = "image.bmp", "image/bmp"
        else:  # 16-bit, alpha, or large: PNG keeps every bit and is smaller
            ok, buf = cv2.imencode(".png", np.ascontiguousarray(bgr), [cv2.IMWRITE_PNG_COMPRESSION, PNG_COMPRESSION])
            name, media = "image.png", "image/png"
    else:
        if a.dtype != np.uint8 or (a.ndim == 3 and a.shape[2] == 4):
            raise ValueError("JPEG takes 8-bit gray or RGB arrays; leave jpeg_quality unset to send it losslessly")
        ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(bgr), [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
        name, media = "image.jpg", "image/jpeg"
    if not ok:
        raise ValueError(f"OpenCV could not encode an array of shape {a.shape}")
    return name, buf.tobytes(), media


def decode_rgb(image: ImageInput) -> Any:
    """A path, bytes or array -> an RGB uint8 array, decoded as the server decodes it
    (``cv2.IMREAD_COLOR``: EXIF orientation applied), so drawn pixels line up."""
    import cv2
    import numpy as np

    if type(image).__module__ == "numpy" and hasattr(image, "shape"):
        a = np.asarray(image)
        if a.dtype == np.uint16:
            a = (a >> 8).astype(np.uint8)
        if a.ndim == 2:
            return np.repeat(a[:, :, None], 3, axis=2)
        if a.ndim == 3 and a.shape[2] in (3, 4):
            return np.ascontiguousarray(a[:, :, :3])
        raise ValueError(f"the array must be (H, W), (H, W, 3) RGB or (H, W, 4) RGBA; got shape {a.shape}")
    _, data, _ = encode_image(image)
    bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if bgr is None:
        raise ValueError("OpenCV could not decode the image")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
