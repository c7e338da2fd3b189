"""The bundle at run time: ONNX Runtime sessions, the tokenizer and the manifest's facts.
Imports ``core`` only (never torch, ``model`` or ``export``)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from core.encoding import InputTransform, normalise_images
from core.grasp import Grasp, grasps_of
from core.manifest import Manifest, load_manifest
from core.sampler import consistency_sample, ode_sample, time_points_for


def _runner(session) -> Callable[[dict[str, np.ndarray]], list[np.ndarray]]:
    """``feed -> outputs`` for a session. ONNX Runtime's Python ``run`` checks the feed's
    names in Python on every call before its C++ session checks them again (about 15 µs,
    a seventh of a consistency step at one hypothesis); the feeds here are built with the
    graph's own names, so the C++ session is called directly where the binding has it."""
    names = [o.name for o in session.get_outputs()]
    inner = getattr(session, "_sess", None)
    if inner is None or not hasattr(inner, "run"):  # another binding: the public call
        return lambda feed: session.run(names, feed)
    return lambda feed: inner.run(names, feed, None)


SAMPLERS = ("consistency", "ode")


@dataclass
class Condition:
    """encoder.onnx's outputs for B (image, prompt) pairs."""

    condition: np.ndarray  # (B, D): y, the fusion's condition
    presence: np.ndarray  # (B,) probability that the prompt's target is in the image
    consistency: np.ndarray  # (B, Hc): what consistency.onnx reads of y
    score: np.ndarray  # (B, Hs): what score.onnx reads of y

    def for_sampler(self, sampler: str) -> np.ndarray:
        """The condition features ``Bundle.sample`` takes for ``sampler``."""
        if sampler not in SAMPLERS:
            raise ValueError(f"unknown sampler {sampler!r}; choose 'consistency' or 'ode'")
        return self.consistency if sampler == "consistency" else self.score


@dataclass
class Encoded(Condition):
    truncated: list[bool]  # whether each prompt was cut at the manifest's max_tokens


class Bundle:
    """A verified model bundle, ready to run. ``threads`` sets ONNX Runtime's intra-op
    threads for each session (0: ONNX Runtime's default); ``spinning`` lets its threads
    busy-wait for work between runs (off by default: it burns the cores that concurrent
    requests need, for microseconds saved per run).

    The text encoder is a graph of its own (``text_features``), so the service can cache
    its output per prompt; ``run_condition`` takes those features, ``run_encoder`` both."""

    def __init__(self, folder: str | Path, threads: int = 0, spinning: bool = False) -> None:
        import onnxruntime as ort
        from tokenizers import Tokenizer

        self.folder = Path(folder)
        self.manifest: Manifest = load_manifest(self.folder)  # refuses altered files, newer formats
        m = self.manifest
        self.schedule = m.schedule.build()
        self.encoding = m.encoding.build()
        options = ort.SessionOptions()
        options.intra_op_num_threads = threads
        options.inter_op_num_threads = 1
        options.add_session_config_entry("session.intra_op.allow_spinning", "1" if spinning else "0")

        def session(name: str):
            return ort.InferenceSession(str(self.folder / m.graphs[name].file), options, providers=["CPUExecutionProvider"])

        self.text = session("text")
        self.encoder, self.consistency, self.score = session("encoder"), session("consistency"), session("score")
        self._run_text, self._run_encoder = _runner(self.text), _runner(self.encoder)
        self._run_consistency, self._run_score = _runner(self.consistency), _runner(self.score)
        self.tokenizer = Tokenizer.from_file(str(self.folder / m.text.tokenizer))
        self.tokenizer.enable_truncation(m.text.max_tokens)
        self.tokenizer.no_padding()

    # --- inputs -------------------------------------------------------------------------

    def transform(self, image_size: tuple[int, int]) -> InputTransform:
        p = self.manifest.preprocess
        return InputTransform(image_size, p.input_size, p.resize)  # type: ignore[arg-type]

    def model_images(self, images: Sequence[np.ndarray]) -> np.ndarray:
        """(B, 3, S, S) float32 from RGB uint8 images of any sizes, as the manifest says."""
        p = self.manifest.preprocess
        squares = [self.transform((im.shape[1], im.shape[0])).apply(im, p.pad_value) for im in images]
        return normalise_images(np.stack(squares), p.mean, p.std)

    def tokens(self, prompts: Sequence[str]) -> tuple[np.ndarray, np.ndarray, list[bool]]:
        encs = self.tokenizer.encode_batch(list(prompts))
        length = max(len(e.ids) for e in encs)
        ids = np.zeros((len(encs), length), np.int64)
        mask = np.zeros((len(encs), length), np.int64)
        for i, e in enumerate(encs):
            ids[i, : len(e.ids)] = e.ids
            mask[i, : len(e.ids)] = 1
        return ids, mask, [len(e.overflowing) > 0 for e in encs]

    # --- the networks ---------------------------------------------------------------------

    def encode(self, images: Sequence[np.ndarray], prompts: Sequence[str]) -> Encoded:
        ids, mask, truncated = self.tokens(prompts)
        c = self.run_encoder(self.model_images(images), ids, mask)
        return Encoded(c.condition, c.presence, c.consistency, c.score, truncated)

    def text_features(self, ids: np.ndarray, mask: np.ndarray) -> np.ndarray:
        """(B, L, 384) token features of the frozen text encoder."""
        return self._run_text({"input_ids": ids, "attention_mask": mask})[0]

    def run_condition(self, images: np.ndarray, features: np.ndarray, mask: np.ndarray) -> Condition:
        """encoder.onnx on images and text features."""
        return Condition(*self._run_encoder({"image": images, "text_features": features, "attention_mask": mask}))

    def run_encoder(self, images: np.ndarray, ids: np.ndarray, mask: np.ndarray) -> Condition:
        """text.onnx then encoder.onnx on model-ready arrays (``model_images``, ``tokens``):
        ``encode`` in parts, so the service can time each one."""
        return self.run_condition(images, self.text_features(ids, mask), mask)

    def f(self, x_t: np.ndarray, t: np.ndarray, features: np.ndarray) -> np.ndarray:
        """f_θ(x_t, t, y) from y's ``Condition.consistency`` features (R rows, R = B or 1)."""
        return self._run_consistency({"x_t": x_t, "t": t, "consistency_condition": features})[0]

    def s(self, x_t: np.ndarray, t: np.ndarray, features: np.ndarray) -> np.ndarray:
        """s_φ(x_t, t, y) from y's ``Condition.score`` features."""
        return self._run_score({"x_t": x_t, "t": t, "score_condition": features})[0]

    def time_points(self, steps: int) -> list[float]:
        points = self.manifest.time_points.get(steps)
        if points is None:
            raise ValueError(f"this bundle has time points for {sorted(self.manifest.time_points)} steps, not {steps}")
        return points

    def points(self, steps: int) -> list[float]:
        """The time points ``sample`` uses (``core.sampler.time_points_for``)."""
        return time_points_for(steps, self.manifest.time_points, self.schedule)

    def sample(self, features: np.ndarray, sampler: str, steps: int, rng: np.random.Generator,
               batch: int | None = None) -> np.ndarray:
        """(B, G) grasp vectors in the model-input frame from the sampler's condition features
        (``Condition.for_sampler``): ``batch`` samples of one shared row (1, H), or one per
        row (B, H) when ``batch`` is None."""
        size = self.manifest.encoding.size
        if sampler == "consistency":
            return consistency_sample(self.f, features, self.points(steps), self.schedule, rng, size, batch)
        if sampler == "ode":
            return ode_sample(self.s, features, steps, self.schedule, rng, size, batch)
        raise ValueError(f"unknown sampler {sampler!r}; choose 'consistency' or 'ode'")

    def to_image(self, vectors: np.ndarray, image_size: tuple[int, int]) -> list[Grasp]:
        """Grasps in the original image's pixels from (K, G) model vectors."""
        return grasps_of(self.rects_in_image(vectors, image_size))

    def rects_in_image(self, vectors: np.ndarray, image_size: tuple[int, int]) -> np.ndarray:
        """``to_image`` as (K, 5) rectangle rows (``core.grasp.as_array``)."""
        s = self.manifest.preprocess.input_size
        return self.transform(image_size).to_image_rects(self.encoding.decode_rects(vectors, (s, s)))
