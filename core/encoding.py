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

from .grasp import Grasp

GRASP_VECTOR_SIZE = 6


@dataclass(frozen=True)
class GraspEncoding:
    """Grasp <-> vector ``[x, y, w, h, cos 2a, sin 2a]``, each about in [-1, 1].

    - centre: ``2 x / W - 1`` and ``2 y / H - 1`` (the input's edges at -1 and +1);
    - size: ``(w / L - size_mean) / size_std`` with ``L = max(W, H)``, standardised because
      grasps are small against the image (a plain ``2 w / L - 1`` would sit near -1);
    - angle: ``(cos 2a, sin 2a)``, so a rectangle and the same one turned by 180 degrees
      have one vector and there is no jump at +-90 degrees.
    """

    size_mean: float = 0.15
    size_std: float = 0.10
    name: str = "xy-wh-cos2a-sin2a/v1"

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
                (g.width / side - self.size_mean) / self.size_std,
                (g.height / side - self.size_mean) / self.size_std,
                math.cos(a),
                math.sin(a),
            )
        return out

    def decode(self, vectors: np.ndarray, image_size: tuple[int, int]) -> list[Grasp]:
        """Grasps from (N, 6) vectors; sizes are clipped at 0 and the angle vector need not
        be of unit length (the model's output is not)."""
        v = np.asarray(vectors, dtype=np.float64).reshape(-1, GRASP_VECTOR_SIZE)
        w_img, h_img = image_size
        side = max(w_img, h_img)
        x = (v[:, 0] + 1.0) * 0.5 * w_img
        y = (v[:, 1] + 1.0) * 0.5 * h_img
        w = np.maximum(v[:, 2] * self.size_std + self.size_mean, 0.0) * side
        h = np.maximum(v[:, 3] * self.size_std + self.size_mean, 0.0) * side
        angle = np.degrees(np.arctan2(v[:, 5], v[:, 4])) * 0.5
        return [Grasp(*row) for row in zip(x, y, w, h, angle)]


ResizeMode = Literal["letterbox", "resize"]


@dataclass(frozen=True)
class InputTransform:
    """The map from an original image of ``image_size = (W, H)`` to the square model input.

    Coordinates are continuous pixels: pixel ``i`` covers ``[i, i + 1)``. ``letterbox``
    scales uniformly and pads the short side equally on both ends (rectangles stay
    rectangles); ``resize`` stretches each axis on its own (see ``Grasp.transformed`` for
    what that does to a rotated rectangle).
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
    def scale(self) -> tuple[float, float]:
        w, h = self.image_size
        if self.mode == "resize":
            return self.input_size / w, self.input_size / h
        s = min(self.input_size / w, self.input_size / h)
        return s, s

    @property
    def offset(self) -> tuple[float, float]:
        if self.mode == "resize":
            return 0.0, 0.0
        w, h = self.image_size
        sx, sy = self.scale
        return (self.input_size - w * sx) / 2.0, (self.input_size - h * sy) / 2.0

    def to_model(self, grasp: Grasp) -> Grasp:
        """A grasp in original-image pixels -> the same grasp in model-input pixels."""
        sx, sy = self.scale
        return grasp.transformed(np.diag([sx, sy]), self.offset)

    def to_image(self, grasp: Grasp) -> Grasp:
        """A grasp in model-input pixels -> the same grasp in original-image pixels."""
        sx, sy = self.scale
        ox, oy = self.offset
        return grasp.transformed(np.diag([1.0 / sx, 1.0 / sy]), (-ox / sx, -oy / sy))

    def pixel_matrix(self) -> np.ndarray:
        """2x3 matrix for ``cv2.warpAffine`` (which works in pixel-index coordinates, pixel
        centres at integers): index' = s * index + (o + (s - 1) / 2), so the image and the
        rectangles move together to the half pixel."""
        (sx, sy), (ox, oy) = self.scale, self.offset
        return np.array(
            [[sx, 0.0, ox + 0.5 * (sx - 1.0)], [0.0, sy, oy + 0.5 * (sy - 1.0)]], dtype=np.float64
        )
