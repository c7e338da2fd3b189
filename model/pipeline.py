"""The model's input pipeline, shared by training, evaluation and export: a ``Sample`` in
its own pixels -> the model's input image, and grasps between the two frames.

Normalisation: ``(pixel / 255 - MEAN) / STD`` per channel, RGB; the padding of a letterbox
is grey (``PAD_VALUE``), which normalises to about 0. The bundle's manifest records these values.
"""

from __future__ import annotations

import numpy as np

from core.encoding import GraspEncoding, InputTransform, normalise_images
from core.grasp import Grasp

MEAN = (0.5, 0.5, 0.5)
STD = (0.25, 0.25, 0.25)
RESIZE_MODE = "letterbox"
PAD_VALUE = 128
ENCODING = GraspEncoding()


def transform_for(image: np.ndarray, input_size: int) -> InputTransform:
    h, w = image.shape[:2]
    return InputTransform((w, h), input_size, RESIZE_MODE)


def normalise(images: np.ndarray) -> np.ndarray:
    """(B, S, S, 3) uint8 RGB -> (B, 3, S, S) float32 normalised."""
    return normalise_images(images, MEAN, STD)


def grasps_to_model(grasps: list[Grasp], transform: InputTransform) -> np.ndarray:
    """(K, 6) model vectors of grasps given in the original image's pixels."""
    size = (transform.input_size, transform.input_size)
    return ENCODING.encode([transform.to_model(g) for g in grasps], size)


def vectors_to_image(vectors: np.ndarray, transform: InputTransform) -> list[Grasp]:
    """Grasps in the original image's pixels from (K, 6) model vectors."""
    size = (transform.input_size, transform.input_size)
    return [transform.to_image(g) for g in ENCODING.decode(vectors, size)]


def anchor_of(vectors: np.ndarray) -> np.ndarray:
    """The grounding target: the mean of the target's grasp centres, in [-1, 1] (x, y)."""
    return vectors[:, :2].mean(0) if len(vectors) else np.zeros(2, np.float32)


def model_image(image: np.ndarray, input_size: int) -> np.ndarray:
    """The (S, S, 3) uint8 model-input image of an RGB image, letterboxed on grey."""
    return transform_for(image, input_size).apply(image, PAD_VALUE)


def at_input_size(sample, input_size: int):
    """The same ``Sample`` letterboxed to the model's input, its grasps carried along: what
    the model sees of it, in an eighth of the memory. Success is unchanged by it (IoU and
    angle do not change under a uniform scale and a shift), so validation and the export's
    checks keep samples this way."""
    from dataclasses import replace

    tf = transform_for(sample.image, input_size)
    return replace(sample, image=tf.apply(sample.image, PAD_VALUE), grasps=[tf.to_model(g) for g in sample.grasps], mask=None)
