"""The bundle at run time: ONNX Runtime sessions, the tokenizer and the manifest's facts.
Imports ``core`` only (never torch, ``model`` or ``export``)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from core.encoding import InputTransform, normalise_images
from core.grasp import Grasp, grasps_of
from core.manifest import BundleError, Manifest, load_manifest
from core.precision import Choice, choose, cpu_flags, machine
from core.sampler import consistency_sample, ode_sample, time_points_for

PROVIDERS = {"cpu": "CPUExecutionProvider", "cuda": "CUDAExecutionProvider"}


class DeviceError(Exception):
    """LLGD_DEVICE names a device this ONNX Runtime cannot run on (one line, for the start)."""


def providers(device: str, available: Sequence[str]) -> list[str]:
    """ONNX Runtime's execution providers for ``device`` given the ``available`` ones
    (``onnxruntime.get_available_providers()``): CUDA first with the CPU behind it for the
    few nodes CUDA lacks, or the CPU alone. DeviceError where CUDA is asked and absent."""
    if device == "cpu":
        return [PROVIDERS["cpu"]]
    if device != "cuda":
        raise DeviceError(f"LLGD_DEVICE={device!r}: choose cpu or cuda")
    if PROVIDERS["cuda"] not in available:
        raise DeviceError("LLGD_DEVICE=cuda, but this ONNX Runtime has no CUDA execution provider (it has "
                          f"{', '.join(available) or 'none'}): install the serve-gpu extra (onnxruntime-gpu in place of "
                          "onnxruntime) on a machine with an NVIDIA GPU and its driver, or set LLGD_DEVICE=cpu")
    return [PROVIDERS["cuda"], PROVIDERS["cpu"]]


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
    its output per prompt; ``run_condition`` takes those features, ``run_encoder`` both.

    ``precision``: "int8" runs the bundle's int8 text and encoder graphs (the step graphs
    are float32 in both); ``device``: "cuda" runs every graph with ONNX Runtime's CUDA
    provider. Which to use is the service's choice (``open_served``)."""

    def __init__(self, folder: str | Path, threads: int = 0, spinning: bool = False, precision: str = "float32",
                 device: str = "cpu") -> None:
        import onnxruntime as ort
        from tokenizers import Tokenizer

        self.folder = Path(folder)
        self.manifest: Manifest = load_manifest(self.folder)  # refuses altered files, newer formats
        m = self.manifest
        if precision not in ("float32", "int8"):
            raise ValueError(f"precision {precision!r}: choose float32 or int8")
        if precision == "int8" and m.int8 is None:
            raise BundleError(f"{self.folder} has no int8 graphs; export it with --quantize int8 (make bundle does)")
        self.precision, self.device = precision, device
        chosen = providers(device, ort.get_available_providers())
        files = {name: g.file for name, g in m.graphs.items()} | (m.int8.graphs if precision == "int8" and m.int8 else {})
        self.schedule = m.schedule.build()
        self.encoding = m.encoding.build()
        options = ort.SessionOptions()
        options.intra_op_num_threads = threads
        options.inter_op_num_threads = 1
        options.add_session_config_entry("session.intra_op.allow_spinning", "1" if spinning else "0")

        def session(name: str):
            return ort.InferenceSession(str(self.folder / files[name]), options, providers=chosen)

        self.text = session("text")
        self.encoder, self.consistency, self.score = session("encoder"), session("consistency"), session("score")
        self._run_text, self._run_encoder = _runner(self.text), _runner(self.encoder)
        self._run_consistency, self._run_score = _runner(self.consistency), _runner(self.score)
        self.tokenizer = Tokenizer.from_file(str(self.folder / m.text.tokenizer))
        self.tokenizer.enable_truncation(m.text.max_tokens)
        self.tokenizer.no_padding()

    def int8_deviation(self) -> dict[str, float]:
        """This bundle's encoder outputs on the manifest's check inputs against the float32
        outputs shipped with them: max |this - float32| / (1 + max |float32|) per output."""
        check = self.manifest.int8.check if self.manifest.int8 else None
        if check is None:
            raise BundleError(f"{self.folder} has no int8 check (a float32-only bundle)")
        with np.load(self.folder / check.file, allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files}
        c = self.run_encoder(arrays["image"], arrays["input_ids"], arrays["attention_mask"])
        got = {"condition": c.condition, "presence": c.presence, "consistency_condition": c.consistency, "score_condition": c.score}
        out = {}
        for name in check.outputs:
            ref = arrays[name].astype(np.float64)
            out[name] = float(np.max(np.abs(got[name].astype(np.float64) - ref)) / (1.0 + np.max(np.abs(ref))))
        return out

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
        """(B, L, T) token features of the frozen text encoder, T its width (the manifest's ``text.dim``)."""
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


def open_served(folder: str | Path, requested: str = "auto", device: str = "cpu", threads: int = 0,
                flags: frozenset[str] | None = None, arch: str | None = None) -> tuple[Bundle, Choice]:
    """The bundle opened in the precision the service serves, by ``core.precision.choose``
    on this CPU's flags (``flags``/``arch`` replace them in tests). Where the rule picks int8,
    the start-up check runs it on the bundle's check inputs; where any output deviates from
    the shipped float32 outputs by more than the manifest's tolerance, float32 is served
    instead and the reason says so."""
    manifest = load_manifest(folder)
    flags = cpu_flags() if flags is None else flags
    arch = machine() if arch is None else arch
    choice = choose(requested, device, flags, arch, manifest.int8 is not None)
    bundle = Bundle(folder, threads=threads, precision=choice.precision, device=device)
    if choice.check:
        assert manifest.int8 is not None
        tolerance = manifest.int8.check.tolerance
        deviation = bundle.int8_deviation()
        worst = max(deviation, key=deviation.__getitem__)
        if deviation[worst] > tolerance:
            choice = Choice("float32", False, f"{choice.reason}, but the int8 start-up check failed ({worst} deviates "
                            f"{deviation[worst]:.3g} from float32, tolerance {tolerance:g}): serving float32")
            bundle = Bundle(folder, threads=threads, precision="float32", device=device)
        else:
            choice = Choice("int8", True, f"{choice.reason}; the int8 start-up check passed (largest deviation "
                            f"{deviation[worst]:.3g}, tolerance {tolerance:g})")
    return bundle, choice
