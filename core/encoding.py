"""The grasp as the model's vector, and the map between the original image and the model input.

The model never sees pixels of the original image: it sees a square input of
``input_size`` pixels (resized or letterboxed) and predicts a 6-vector there. Both
conversions are written once, here, for the trainer, the exporter and the service.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal, Sequence

import numpy as np

from .grasp import Grasp, as_array, grasps_of, normalize_angles, transform_rects

GRASP_VECTOR_SIZE = 6


@dataclass(frozen=True)
class GraspEncoding:
    """Grasp <-> vector ``[x, y, w, h, cos 2a, sin 2a]``, each about in [-2, 2].

    - centre: ``2 x / W - 1`` and ``2 y / H - 1`` (the input's edges at -1 and +1);
    - size: ``(ln(w / L) - log_size_mean) / log_size_std`` with ``L = max(W, H)``: in logs,
      because IoU judges sizes relative to themselves (a 50% error costs the same for a
      thin handle's grasp as for a box's), and a decoded size is always positive;
    - angle: ``(cos 2a, sin 2a)``, so a rectangle and the same one turned by 180 degrees
      have one vector and there is no jump at +-90 degrees.
    """

    log_size_mean: float = -2.5  # ln(0.082): grasps are 3-20% of the image side
    log_size_std: float = 0.5
    min_size: float = 1e-3  # pixels; a zero size is encoded as this (the log needs > 0)
    name: str = "xy-logwh-cos2a-sin2a/v1"

    def encode(self, grasps: Sequence[Grasp], image_size: tuple[int, int]) -> np.ndarray:
        """(N, 6) float32 vectors of ``grasps`` in an image of ``image_size = (W, H)``."""
        w_img, h_img = image_size
        side = max(w_img, h_img)
        out = np.empty((len(grasps), GRASP_VECTOR_SIZE), dtype=np.float32)
        for i, g in enumerate(grasps):
            a = math.radians(2.0 * g.angle)
            out[i] = (
                2.0 * g.x / w_img - 1.0,
                2.0 * g.y / h_img - 1.0,
                (math.log(max(g.width, self.min_size) / side) - self.log_size_mean) / self.log_size_std,
                (math.log(max(g.height, self.min_size) / side) - self.log_size_mean) / self.log_size_std,
                math.cos(a),
                math.sin(a),
            )
        return out

    def decode(self, vectors: np.ndarray, image_size: tuple[int, int]) -> list[Grasp]:
        """Grasps from (N, 6) vectors (``decode_rects``)."""
        return grasps_of(self.decode_rects(vectors, image_size))

    def decode_rects(self, vectors: np.ndarray, image_size: tuple[int, int]) -> np.ndarray:
        """(N, 5) rectangles ``x, y, width, height, angle`` from (N, 6) vectors; the angle
        vector need not be of unit length (the model's output is not). Sizes are kept in
        [min_size, 4 image sides]: the cap tames exp of a wild output, the floor keeps a
        very negative one from underflowing to 0."""
        v = np.asarray(vectors, dtype=np.float64).reshape(-1, GRASP_VECTOR_SIZE)
        w_img, h_img = image_size
        side = max(w_img, h_img)
        x = (v[:, 0] + 1.0) * 0.5 * w_img
        y = (v[:, 1] + 1.0) * 0.5 * h_img
        log_lo, log_hi = math.log(self.min_size / side), math.log(4.0)
        w = np.exp(np.clip(v[:, 2] * self.log_size_std + self.log_size_mean, log_lo, log_hi)) * side
        h = np.exp(np.clip(v[:, 3] * self.log_size_std + self.log_size_mean, log_lo, log_hi)) * side
        angle = normalize_angles(np.degrees(np.arctan2(v[:, 5], v[:, 4])) * 0.5)
        return np.column_stack([x, y, w, h, angle])


ResizeMode = Literal["letterbox", "resize"]


@dataclass(frozen=True)
class InputTransform:
    """The map from an original image of ``image_size = (W, H)`` to the square model input.

    The image operation is a resize to ``resized_size`` then a paste at the integer
    ``offset`` into a square of ``input_size`` (``apply``); the rectangles follow it exactly
    through ``to_model`` / ``to_image``. Coordinates are continuous pixels: pixel ``i``
    covers ``[i, i + 1)``, so the resize maps ``x -> x * resized / original`` (OpenCV's
    half-pixel convention).

    - ``letterbox``: the long side fills the input, the aspect ratio is kept up to rounding
      the resized size to whole pixels, the short side is padded equally on both ends;
    - ``resize``: each axis is stretched on its own (see ``Grasp.transformed`` for what that
      does to a rotated rectangle).
    """

    image_size: tuple[int, int]
    input_size: int
    mode: ResizeMode = "letterbox"

    def __post_init__(self) -> None:
        w, h = self.image_size
        if w <= 0 or h <= 0 or self.input_size <= 0:
            raise ValueError(f"sizes must be positive, got image {self.image_size}, input {self.input_size}")
        if self.mode not in ("letterbox", "resize"):
            raise ValueError(f"mode must be 'letterbox' or 'resize', got {self.mode!r}")

    @property
    def resized_size(self) -> tuple[int, int]:
        """(width, height) of the image once resized, before padding."""
        w, h = self.image_size
        if self.mode == "resize":
            return self.input_size, self.input_size
        s = min(self.input_size / w, self.input_size / h)
        return max(1, min(self.input_size, round(w * s))), max(1, min(self.input_size, round(h * s)))

    @property
    def scale(self) -> tuple[float, float]:
        (w, h), (rw, rh) = self.image_size, self.resized_size
        return rw / w, rh / h

    @property
    def offset(self) -> tuple[float, float]:
        rw, rh = self.resized_size
        return float((self.input_size - rw) // 2), float((self.input_size - rh) // 2)

    def to_model(self, grasp: Grasp) -> Grasp:
        """A grasp in original-image pixels -> the same grasp in model-input pixels."""
        sx, sy = self.scale
        return grasp.transformed(np.diag([sx, sy]), self.offset)

    def to_image(self, grasp: Grasp) -> Grasp:
        """A grasp in model-input pixels -> the same grasp in original-image pixels."""
        return grasps_of(self.to_image_rects(as_array([grasp])))[0]

    def to_image_rects(self, rects: np.ndarray) -> np.ndarray:
        """``to_image`` of (N, 5) rectangles."""
        sx, sy = self.scale
        ox, oy = self.offset
        return transform_rects(rects, ((1.0 / sx, 0.0), (0.0, 1.0 / sy)), (-ox / sx, -oy / sy))

    def pixel_matrix(self) -> np.ndarray:
        """2x3 matrix for ``cv2.warpAffine`` (which works in pixel-index coordinates, pixel
        centres at integers): index' = s * index + (o + (s - 1) / 2), so the image and the
        rectangles move together to the half pixel."""
        (sx, sy), (ox, oy) = self.scale, self.offset
        return np.array(
            [[sx, 0.0, ox + 0.5 * (sx - 1.0)], [0.0, sy, oy + 0.5 * (sy - 1.0)]], dtype=np.float64
        )

    def apply(self, image: np.ndarray, fill: int = 128) -> np.ndarray:
        """The model-input image (S, S, C) uint8 from an (H, W, C) uint8 image: resize (area
        averaging when shrinking) and paste at ``offset`` on a ``fill`` background.

        Needs OpenCV, which both the service and the trainer install (core itself needs
        numpy only)."""
        import cv2

        h, w = image.shape[:2]
        if (w, h) != tuple(self.image_size):
            raise ValueError(f"image is {w}x{h}, this transform is for {self.image_size[0]}x{self.image_size[1]}")
        rw, rh = self.resized_size
        # INTER_AREA only when no axis grows: with one axis shrinking and the other growing,
        # OpenCV's INTER_AREA shifts the shrinking axis by up to half an output pixel
        shrink = rw <= w and rh <= h
        resized = cv2.resize(image, (rw, rh), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
        if (rw, rh) == (self.input_size, self.input_size):
            return resized.reshape((rh, rw) + image.shape[2:])  # cv2 drops a 1-channel axis
        out = np.full((self.input_size, self.input_size) + image.shape[2:], fill, dtype=image.dtype)
        ox, oy = (int(v) for v in self.offset)
        out[oy : oy + rh, ox : ox + rw] = resized.reshape(rh, rw, *image.shape[2:])
        return out


def normalise_images(images: np.ndarray, mean: Sequence[float], std: Sequence[float]) -> np.ndarray:
    """(B, S, S, 3) uint8 RGB -> (B, 3, S, S) float32, ``(pixel / 255 - mean) / std``,
    computed as ``pixel * (1 / (255 std)) - mean / std`` in one pass into the transposed
    output (8x faster than a pass per operation; equal to within float32 rounding)."""
    std32 = np.asarray(std, np.float32)
    scale = (np.float32(1.0 / 255.0) / std32)[None, :, None, None]
    offset = (-np.asarray(mean, np.float32) / std32)[None, :, None, None]
    b, h, w, c = images.shape
    out = np.empty((b, c, h, w), np.float32)
    np.multiply(images.transpose(0, 3, 1, 2), scale, out=out)
    out += offset
    return out
