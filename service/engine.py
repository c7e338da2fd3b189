"""One grasp request, computed: bytes and fields in, merged grasps and stage timings out.

Synchronous and CPU-bound: the app runs it on its worker threads, never on the event
loop. The stages (each timed in the answer's ``timing_ms``, docs/service.md):

    decode      bytes -> RGB image (size limits, see imaging); a JPEG larger than the
                model needs is decoded at 1/2, 1/4 or 1/8 scale, and the rectangles are
                scaled back to the original frame
    preprocess  letterbox/resize + normalise as the manifest says; tokenize the prompt
    encode      text.onnx -> token features, or the text cache's copy for a prompt seen
                before (the text encoder is frozen); then encoder.onnx once -> presence and
                the condition as the sampler's network reads it (one row)
    denoise     K = LLGD_HYPOTHESES noise draws in ONE batch sharing the one condition
                row, Algorithm 1 (or the teacher ODE) -> (K, 6) vectors -> rectangles in
                the original image -> merged and ranked (see merge), all as arrays

Below ``min_presence`` nothing is denoised: the answer is "not found", with no grasps.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import cv2
import numpy as np

from core.merge import Ranked, merge_rects

from . import imaging
from .runtime import Bundle, Condition
from .text_cache import TextCache


@dataclass
class Answer:
    presence: float
    found: bool
    grasps: list[Ranked]
    image_size: tuple[int, int]  # (W, H) of the decoded image: the grasps' frame
    truncated: bool
    timings_ms: dict[str, float] = field(default_factory=dict)
    text_cached: bool = False  # the prompt's text features came from the cache


def inside(rects: np.ndarray, width: int, height: int) -> np.ndarray:
    """(K, 5) rectangle rows with each centre moved into the image (a letterboxed model can
    place one in the padding); sizes and angles are kept, a rectangle may reach past the
    border as ground-truth labels do."""
    out = rects.copy()
    np.clip(out[:, 0], 0.0, float(width), out=out[:, 0])
    np.clip(out[:, 1], 0.0, float(height), out=out[:, 1])
    return out


class Engine:
    def __init__(self, bundle: Bundle, hypotheses: int, min_presence: float, max_pixels: int, text_cache_size: int = 1024) -> None:
        self.bundle = bundle
        self.hypotheses = hypotheses
        self.min_presence = min_presence
        self.max_pixels = max_pixels
        self.texts = TextCache(bundle.text_features, text_cache_size)  # the frozen text encoder's outputs

    def condition(self, images: np.ndarray, ids: np.ndarray, mask: np.ndarray) -> tuple[Condition, bool]:
        """(encoder.onnx's outputs for one pair, whether the text features were cached)."""
        features, cached = self.texts.features(ids, mask)
        return self.bundle.run_condition(images, features, mask), cached

    def run(self, data: bytes, prompt: str, steps: int, num_grasps: int, seed: int, sampler: str) -> Answer:
        b, clock = self.bundle, time.perf_counter
        ms: dict[str, float] = {}
        t = clock()
        # (h, w, 3) uint8, the original at 1 / factor: no larger than the model input needs
        rgb, factor = imaging.decode_scaled(data, self.max_pixels, lambda w, h: b.transform((w, h)).resized_size)
        h, w = rgb.shape[:2]
        ms["decode"] = (clock() - t) * 1e3

        t = clock()
        images = b.model_images([rgb])  # (1, 3, S, S) float32
        ids, mask, truncated = b.tokens([prompt])  # (1, L) int64 each
        ms["preprocess"] = (clock() - t) * 1e3

        t = clock()
        condition, cached = self.condition(images, ids, mask)  # one row each
        if not (np.isfinite(condition.presence).all() and np.isfinite(condition.for_sampler(sampler)).all()):
            raise RuntimeError("the encoder returned non-finite values")  # a model fault: a 500, logged
        p = float(np.clip(condition.presence.reshape(-1)[0], 0.0, 1.0))
        ms["encode"] = (clock() - t) * 1e3

        t = clock()
        ranked: list[Ranked] = []
        found = p >= self.min_presence
        if found:
            ranked = merge_rects(self.hypotheses_in_image(condition, sampler, steps, seed, (w, h), factor), num_grasps)
        ms["denoise"] = (clock() - t) * 1e3
        return Answer(p, found, ranked, (w * factor, h * factor), truncated[0], ms, cached)

    def hypotheses_in_image(self, condition: Condition, sampler: str, steps: int, seed: int,
                            image_size: tuple[int, int], factor: int = 1) -> np.ndarray:
        """(K, 5) sampled rectangles in the original image, in sampling order (the seed fixes
        it); ``image_size`` is the decoded image's, 1 / ``factor`` of the original's."""
        # K noise draws of the one condition row: the graphs broadcast it (format 3)
        features = condition.for_sampler(sampler)
        vectors = self.bundle.sample(features, sampler, steps, np.random.default_rng(seed), self.hypotheses)  # (K, 6)
        vectors = vectors[np.isfinite(vectors).all(axis=1)]  # a diverged draw is dropped, not a 500
        rects = self.bundle.rects_in_image(vectors, image_size)
        if factor != 1:  # pixel i of the decoded image is pixels [factor i, factor (i + 1)) of the original
            rects[:, :4] *= factor
        w, h = image_size
        return inside(rects, w * factor, h * factor)

    def warm_up(self, steps: int) -> None:
        """One real request through every network (encoder, consistency, score), so the first
        client does not pay ONNX Runtime's first-run allocations."""
        w, h = (640, 480) if self.max_pixels >= 640 * 480 else (int(self.max_pixels**0.5),) * 2
        image = np.full((h, w, 3), 127, np.uint8)
        cv2.circle(image, (w // 2, h // 2), max(1, h // 6), (40, 40, 200), -1)
        _, jpeg = cv2.imencode(".jpg", image)
        self.run(jpeg.tobytes(), "grasp the red mug by its handle", steps, 1, 0, "consistency")
        condition = self.bundle.encode([image], ["warm up"])
        self.hypotheses_in_image(condition, "consistency", steps, 0, (w, h))  # even below min_presence
        self.hypotheses_in_image(condition, "ode", 1, 0, (w, h))
