"""Run a trained LLGD model on samples in torch: the condition once, then the numpy samplers
of ``core.sampler`` (the same loop the service runs with ONNX Runtime)."""

from __future__ import annotations

from typing import Sequence

import numpy as np
import torch

from core.encoding import GRASP_VECTOR_SIZE
from core.grasp import Grasp, as_array
from core.merge import merge_rects
from core.sampler import consistency_sample, ode_sample, time_points_for

from .data.sample import Sample
from .networks import LLGD
from .pipeline import model_image, normalise, transform_for, vectors_to_image
from .text import TextFeatures

SAMPLERS = ("consistency", "ode", "regression")


class Predictor:
    """``model`` in eval mode with its text features (by default the process's shared ones of
    the model's ``text_encoder``) and the time points of each step count."""

    def __init__(self, model: LLGD, text: TextFeatures | None = None, time_points: dict[int, list[float]] | None = None,
                 batch_size: int = 128):
        self.model = model.eval()
        spec = model.cfg.text_encoder
        self.text = TextFeatures.shared(spec) if text is None else text
        if self.text.spec != spec:
            raise ValueError(f"the model reads the text encoder {spec!r}; these text features are {self.text.spec!r}'s")
        self.time_points = {int(k): list(v) for k, v in (time_points or {}).items()}
        self.batch_size = batch_size
        self.device = next(model.parameters()).device  # the inputs follow the model (CPU or a GPU)

    def _in(self, array: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(array).to(self.device)

    def points(self, steps: int) -> list[float]:
        return time_points_for(steps, self.time_points, self.model.schedule)

    @torch.inference_mode()
    def condition(self, samples: Sequence[Sample], prompts: Sequence[str] | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(y (B, D), presence probability (B,)) for the samples (or other prompts on them)."""
        prompts = [s.prompt for s in samples] if prompts is None else list(prompts)
        size = self.model.cfg.input_size
        ys, ps = [], []
        for a in range(0, len(samples), self.batch_size):
            chunk = samples[a : a + self.batch_size]
            images = np.stack([model_image(s.image, size) for s in chunk])
            text, mask = self.text.batch(prompts[a : a + self.batch_size])
            y, presence, _ = self.model.encoder(self._in(normalise(images)), text.to(self.device), mask.to(self.device))
            ys.append(y.cpu().numpy())
            ps.append(torch.sigmoid(presence).cpu().numpy())
        return np.concatenate(ys), np.concatenate(ps)

    def _net(self, module):
        def call(x_t: np.ndarray, t: np.ndarray, y: np.ndarray) -> np.ndarray:
            with torch.inference_mode():
                return module(self._in(x_t), self._in(t), self._in(y)).cpu().numpy()

        return call

    def sample_vectors(self, y: np.ndarray, sampler: str, steps: int | None, seed: int) -> np.ndarray:
        """(B, G) grasp vectors in the model-input frame, one per row of ``y``."""
        rng = np.random.default_rng(seed)
        if sampler == "consistency":
            return consistency_sample(self._net(self.model.consistency), y, self.points(steps), self.model.schedule, rng, GRASP_VECTOR_SIZE)
        if sampler == "ode":
            return ode_sample(self._net(self.model.score), y, steps, self.model.schedule, rng, GRASP_VECTOR_SIZE)
        if sampler == "regression":
            with torch.inference_mode():
                return self.model.regression(self._in(y)).cpu().numpy()
        raise ValueError(f"unknown sampler {sampler!r}; choose one of {', '.join(SAMPLERS)}")

    def predict(
        self, samples: Sequence[Sample], sampler: str = "consistency", steps: int | None = 3, seed: int = 0,
        condition: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> list[Grasp]:
        """One grasp per sample, in the sample image's own pixels."""
        y, _ = condition if condition is not None else self.condition(samples)
        vectors = self.sample_vectors(y, sampler, steps, seed)
        size = self.model.cfg.input_size
        return [vectors_to_image(v[None], transform_for(s.image, size))[0] for s, v in zip(samples, vectors)]

    def predict_merged(
        self, samples: Sequence[Sample], steps: int, seed: int, hypotheses: int,
        condition: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> list[Grasp]:
        """The service's answer for each sample: ``hypotheses`` consistency draws, merged
        (``core.merge``), the best-ranked grasp, in the sample image's own pixels."""
        y, _ = condition if condition is not None else self.condition(samples)
        vectors = self.sample_vectors(np.repeat(y, hypotheses, axis=0), "consistency", steps, seed)
        size = self.model.cfg.input_size
        return [merge_rects(as_array(vectors_to_image(v, transform_for(s.image, size))), 1)[0].grasp
                for s, v in zip(samples, vectors.reshape(len(samples), hypotheses, -1))]
