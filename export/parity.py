"""Parity of a bundle with the torch model it came from, and its int8 graphs: how they are
made (``add_int8``) and what they cost in success against float32 (``check_int8``).

Every sample the export reads is one of the run's own (``model.export_samples``): its
validation samples for parity, the int8 check and the start-up check's inputs, its training
samples for int8 calibration (``calibration_feeds``)."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from model.export_samples import CALIBRATION_SAMPLES

from core.grasp import is_success
from core.manifest import Check, Int8, load_manifest
from core.precision import INT8_CHECK_TOLERANCE, cpu_flags, instruction_set, int8_kernels, machine
from model.networks import LLGD
from model.predict import Predictor
from model.text import TextFeatures
from model.towers import TextTower
from service.runtime import Bundle

TOLERANCE = 1e-4
PARITY_STEPS = (1, 3)


def _max_diff(a, b) -> float:
    return float(np.max(np.abs(np.asarray(a, np.float64) - np.asarray(b, np.float64))))


def decisions(bundle: Bundle, samples, features: np.ndarray, steps: int, seed: int = 0) -> tuple[list[bool], np.ndarray]:
    """Success of one consistency sample per sample, from their ``Condition.consistency`` rows."""
    vectors = bundle.sample(features, "consistency", steps, np.random.default_rng(seed))
    flags = [is_success(bundle.to_image(v[None], (s.image.shape[1], s.image.shape[0]))[0], s.grasps) for v, s in zip(vectors, samples)]
    return flags, vectors


def random_tokens(bundle: Bundle, rng: np.random.Generator, rows: int, length: int) -> np.ndarray:
    """(rows, length + 2) ids as the bundle's tokenizer makes them: its start and end tokens
    around random ids of its vocabulary (any encoder's, not one vocabulary's numbers)."""
    start, end = bundle.tokenizer.encode("").ids[:1], bundle.tokenizer.encode("").ids[1:]
    body = rng.integers(0, bundle.tokenizer.get_vocab_size(), (rows, length))
    return np.concatenate([np.tile(np.array(start, np.int64), (rows, 1)), body, np.tile(np.array(end, np.int64), (rows, 1))], 1)


def check_parity(model: LLGD, text: TextTower, folder: Path, samples: list, log: Callable[[str], None],
                 tolerance: float = TOLERANCE) -> dict:
    """ONNX Runtime vs torch: random inputs, the run's own ``samples``, success decisions;
    every difference within ``tolerance`` (``--parity-tolerance`` may only tighten it)."""
    bundle = Bundle(folder)
    rng = np.random.default_rng(0)
    size, d = model.cfg.input_size, model.encoder.condition_size
    report: dict = {"tolerance": tolerance}

    # Random inputs, at batch sizes 1, 3 and 64.
    diffs = dict.fromkeys(("text_features", "condition", "presence", "x0", "x0_shared"), 0.0)
    # relative to their scale (1 + max |value|): the condition features and the score are
    # larger than the unit-scale outputs, and carry the condition's error scaled up
    diffs |= dict.fromkeys(("condition_features_relative", "score_relative", "score_shared_relative"), 0.0)
    for b in (1, 3, 64):
        image = rng.standard_normal((b, 3, size, size)).astype(np.float32)
        ids = random_tokens(bundle, rng, b, 10)
        mask = np.ones_like(ids)
        mask[0, 6:] = 0  # one padded row
        with torch.no_grad():
            feats = text(torch.from_numpy(ids), torch.from_numpy(mask))
            y, p, _ = model.encoder(torch.from_numpy(image), feats, torch.from_numpy(mask))
            fc, fs = model.consistency.condition_features(y), model.score.condition_features(y)
        enc = bundle.run_encoder(image, ids, mask)  # text.onnx, then encoder.onnx
        diffs["text_features"] = max(diffs["text_features"], _max_diff(bundle.text_features(ids, mask), feats))
        diffs["condition"] = max(diffs["condition"], _max_diff(enc.condition, y))
        diffs["presence"] = max(diffs["presence"], _max_diff(enc.presence, torch.sigmoid(p)))
        diffs["condition_features_relative"] = max(diffs["condition_features_relative"], *(
            _max_diff(ort, ref) / (1 + float(ref.abs().max())) for ort, ref in ((enc.consistency, fc), (enc.score, fs))))
        x = rng.standard_normal((b, 6)).astype(np.float32)
        t = rng.uniform(model.schedule.eps, model.schedule.T, b).astype(np.float32)
        c = torch.from_numpy(rng.standard_normal((b, d)).astype(np.float32))
        # a row each, then one (t, condition) row shared by all b rows of x_t, as the service calls them
        for rows, x0_key, score_key in ((b, "x0", "score_relative"), (1, "x0_shared", "score_shared_relative")):
            with torch.no_grad():
                args = (torch.from_numpy(x), torch.from_numpy(t[:rows]), c[:rows])
                f, score = model.consistency(*args).numpy(), model.score(*args).numpy()
                cf, sf = model.consistency.condition_features(c[:rows]).numpy(), model.score.condition_features(c[:rows]).numpy()
            diffs[x0_key] = max(diffs[x0_key], _max_diff(bundle.f(x, t[:rows], cf), f))
            diffs[score_key] = max(diffs[score_key], _max_diff(bundle.s(x, t[:rows], sf), score) / (1 + float(np.abs(score).max())))
    report["random"] = diffs

    # Real samples: the same model inputs (the service's preprocessing and tokens) and the
    # same noise on both sides; torch runs the networks, ONNX Runtime the bundle.
    images, prompts = [s.image for s in samples], [s.prompt for s in samples]
    enc = bundle.encode(images, prompts)
    ids, mask, _ = bundle.tokens(prompts)
    with torch.no_grad():
        m = torch.from_numpy(mask)
        y, p, _ = model.encoder(torch.from_numpy(bundle.model_images(images)), text(torch.from_numpy(ids), m), m)
    real = {"condition": _max_diff(enc.condition, y), "presence": _max_diff(enc.presence, torch.sigmoid(p))}
    # The trainer's own pipeline keeps text features in float16: recorded, not a check.
    predictor = Predictor(model, TextFeatures(text))
    real["condition_vs_float16_text_cache"] = _max_diff(enc.condition, predictor.condition(samples)[0])
    agree = {}
    for steps in PARITY_STEPS:
        predictor.time_points[steps] = bundle.time_points(steps)
        torch_vec = predictor.sample_vectors(y.numpy(), "consistency", steps, 0)  # same noise
        flags_ort, ort_vec = decisions(bundle, samples, enc.consistency, steps)
        flags_torch = [is_success(g, s.grasps) for g, s in zip(
            (bundle.to_image(v[None], (s.image.shape[1], s.image.shape[0]))[0] for v, s in zip(torch_vec, samples)), samples)]
        real[f"x0_{steps}_steps"] = _max_diff(ort_vec, torch_vec)
        agree[str(steps)] = {"same": int(sum(a == b for a, b in zip(flags_ort, flags_torch))), "n": len(samples),
                             "success_onnx": float(np.mean(flags_ort)), "success_torch": float(np.mean(flags_torch))}
    report["real"] = real
    report["decisions"] = agree
    checks = ([diffs[k] for k in ("text_features", "condition", "presence", "x0", "x0_shared")]
              + [real["condition"], real["presence"]]
              + [real[f"x0_{s}_steps"] for s in PARITY_STEPS])
    relative = max(diffs[k] for k in ("condition_features_relative", "score_relative", "score_shared_relative"))
    report["passed"] = bool(max(checks) <= tolerance and relative <= tolerance
                            and all(a["same"] == a["n"] for a in agree.values()))
    log(f"parity: random {diffs}; real {real}; decisions {agree}; passed {report['passed']}")
    return report


def encoder_latency_ms(bundle: Bundle, samples, repeats: int = 30) -> float:
    """Median time of encoder.onnx at batch 1 (image and prompt)."""
    times = []
    for s in (samples * repeats)[:repeats]:
        start = time.perf_counter()
        bundle.encode([s.image], [s.prompt])
        times.append(1000 * (time.perf_counter() - start))
    return float(np.median(times))


def calibration_feeds(folder: Path, samples: list) -> list[dict]:
    """encoder.onnx inputs of the run's calibration ``samples`` (training data, never the
    samples int8 is judged on), through the bundle's own preprocessing and text.onnx: what
    static quantization measures activation ranges on."""
    bundle = Bundle(folder, threads=1)
    feeds = []
    for s in samples:
        ids, mask, _ = bundle.tokens([s.prompt])
        feeds.append({"image": bundle.model_images([s.image]), "text_features": bundle.text_features(ids, mask), "attention_mask": mask})
    return feeds


INT8_FILES = {"text": "text.int8.onnx", "encoder": "encoder.int8.onnx"}
DYNAMIC = "dynamic int8, MatMul/Gemm weights"
INT8_METHOD = {"text.int8.onnx": DYNAMIC,
               "encoder.int8.onnx": f"static QDQ int8, Conv (per-channel weights, uint8 activations calibrated on {CALIBRATION_SAMPLES} training samples)"}


def int8_method(manifest) -> dict[str, str]:
    """How each int8 file is made: a pretrained image tower is a transformer, whose
    MatMul weights are most of its bytes and time, quantized as the text graph is."""
    tower = manifest.image_encoder is not None and manifest.image_encoder.kind in ("clip", "hf")
    return INT8_METHOD | ({"encoder.int8.onnx": DYNAMIC} if tower else {})
CHECK_FILE = "int8_check.npz"
STARTUP_CHECK_SAMPLES = 8  # fixed inputs the service's start-up check runs int8 on
CHECK_OUTPUTS = ["condition", "presence", "consistency_condition", "score_condition"]


def quantize_graphs(folder: Path, calibration: list) -> dict[str, str]:
    """int8 versions of the bundle's text and encoder graphs, written beside them
    (``INT8_FILES``); returns graph name -> int8 file.

    - text.onnx: dynamic quantization of the MatMul/Gemm weights. MiniLM's weights are most
      of its bytes, and at batch 1 reading them is most of its time.
    - encoder.onnx: static QDQ quantization of the convolutions (per-channel int8 weights,
      uint8 activations with ranges calibrated on training samples), which ONNX Runtime runs
      with VNNI int8 kernels. Dynamically quantized convolutions (ConvInteger) run slower
      than float32 here, and quantizing the fusion's MatMuls too cost accuracy for no speed.

    Calibration runs the float32 encoder in ONNX Runtime on this CPU, so the ranges (and the
    int8 file's bytes) are the same on every run here but may differ in the last bits on
    another CPU kind.
    """
    from onnxruntime.quantization import CalibrationDataReader, QuantFormat, QuantType, quantize_dynamic, quantize_static

    manifest = load_manifest(folder, verify=False)
    text, encoder = manifest.graphs["text"].file, manifest.graphs["encoder"].file
    quantize_dynamic(str(folder / text), str(folder / INT8_FILES["text"]), weight_type=QuantType.QInt8,
                     op_types_to_quantize=["MatMul", "Gemm"])

    class Feeds(CalibrationDataReader):
        def __init__(self) -> None:
            self.feeds = iter(calibration_feeds(folder, calibration))

        def get_next(self):
            return next(self.feeds, None)

    if int8_method(manifest)["encoder.int8.onnx"] == DYNAMIC:
        quantize_dynamic(str(folder / encoder), str(folder / INT8_FILES["encoder"]), weight_type=QuantType.QInt8,
                         op_types_to_quantize=["MatMul", "Gemm"])
    else:
        quantize_static(str(folder / encoder), str(folder / INT8_FILES["encoder"]), Feeds(), quant_format=QuantFormat.QDQ,
                        op_types_to_quantize=["Conv"], activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8,
                        per_channel=True)
    return dict(INT8_FILES)


def write_check(folder: Path, samples: list) -> Check:
    """The start-up check's file: encoder inputs of the first ``STARTUP_CHECK_SAMPLES`` of the run's
    validation ``samples`` and the float32 graphs' outputs for them (computed here by ONNX Runtime)."""
    from .bundle import write_arrays

    bundle = Bundle(folder, threads=1)
    samples = samples[:STARTUP_CHECK_SAMPLES]
    ids, mask, _ = bundle.tokens([s.prompt for s in samples])
    images = bundle.model_images([s.image for s in samples])
    c = bundle.run_encoder(images, ids, mask)
    outputs = {"condition": c.condition, "presence": c.presence, "consistency_condition": c.consistency, "score_condition": c.score}
    write_arrays(folder / CHECK_FILE, {"image": images, "input_ids": ids, "attention_mask": mask} | outputs)
    return Check(file=CHECK_FILE, outputs=CHECK_OUTPUTS, tolerance=INT8_CHECK_TOLERANCE)


def add_int8(folder: Path, check: list, calibration: list) -> Int8:
    """The int8 graphs (calibrated on the run's ``calibration`` samples) and the start-up
    check's file (from its ``check`` samples), added to the float32 bundle in ``folder``;
    returns the manifest's ``int8`` entry (the caller rewrites the manifest)."""
    graphs = quantize_graphs(folder, calibration)
    return Int8(graphs=graphs, method=int8_method(load_manifest(folder, verify=False)), check=write_check(folder, check))


INT8_STEPS = (1, 3, 10)
MAX_INT8_LOSS = 0.01  # success, averaged over INT8_STEPS: more is fatal where auto would serve int8


def success_by_steps(bundle: Bundle, samples, steps_list=INT8_STEPS, chunk: int = 100) -> dict[int, float]:
    """Success at each step count, one hypothesis a sample, the same noise for every bundle
    (the encoder runs in chunks: a batch of thousands of images would take gigabytes)."""
    features = np.concatenate([bundle.encode([s.image for s in samples[i:i + chunk]], [s.prompt for s in samples[i:i + chunk]]).consistency
                               for i in range(0, len(samples), chunk)])
    return {steps: float(np.mean(decisions(bundle, samples, features, steps)[0])) for steps in steps_list}


def int8_verdict(mean_drop: float, kernels: bool) -> tuple[bool, str]:
    """(fatal, verdict): fatal only where ``auto`` would serve int8 on this CPU kind
    (``kernels``: VNNI or AMX) and int8 loses more than ``MAX_INT8_LOSS`` of success."""
    loses = mean_drop > MAX_INT8_LOSS
    if kernels:
        return loses, "auto serves int8 on this CPU kind: " + ("int8 loses too much (fatal)" if loses else "int8 holds")
    return False, ("auto serves float32 on this CPU kind (no VNNI or AMX): int8's loss is recorded, not fatal"
                   + (" (it loses more than a point here)" if loses else ""))


def check_int8(folder: Path, samples: list, log: Callable[[str], None], flags: frozenset[str] | None = None,
               arch: str | None = None) -> dict:
    """int8 against float32 of the bundle in ``folder`` on the run's validation ``samples``: success
    at 1, 3 and 10 steps (the same noise for both), the encoder's latency and the start-up
    check's deviation, recorded with this CPU's instruction set (``flags``/``arch``: this
    machine's unless given). ``fatal`` where this CPU is one on which ``auto`` serves int8
    (``core.precision.int8_kernels``) and success drops by more than ``MAX_INT8_LOSS`` on
    average over the three step counts (one step count alone is noisier: on 1000 samples a
    paired difference has a standard error of about 0.7 points). Elsewhere int8 is not
    served by ``auto``, so its loss there is recorded, not fatal."""
    flags = cpu_flags() if flags is None else flags
    arch = machine() if arch is None else arch
    report: dict = {"samples": len(samples), "cpu": {"instruction_set": instruction_set(flags, arch), "arch": arch,
                                                     "int8_kernels": int8_kernels(flags, arch)}}
    for precision in ("float32", "int8"):
        bundle = Bundle(folder, threads=2, precision=precision)
        report[precision] = {"encoder_ms_batch1": encoder_latency_ms(bundle, samples)}
        report[precision] |= {f"success_{steps}": v for steps, v in success_by_steps(bundle, samples).items()}
        if precision == "int8":
            report["startup_check_deviation"] = bundle.int8_deviation()
    drops = [report["float32"][f"success_{s}"] - report["int8"][f"success_{s}"] for s in INT8_STEPS]
    report["max_success_drop"] = max(drops)
    report["mean_success_drop"] = float(np.mean(drops))
    report["speedup"] = report["float32"]["encoder_ms_batch1"] / report["int8"]["encoder_ms_batch1"]
    report["fatal"], report["verdict"] = int8_verdict(report["mean_success_drop"], report["cpu"]["int8_kernels"])
    report["method"] = int8_method(load_manifest(folder, verify=False))
    log(f"int8: {report}")
    return report
