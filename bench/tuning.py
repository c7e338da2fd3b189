"""ONNX Runtime settings, each measured on the model's share of a request (text encoder,
image encoder + fusion, 3 consistency steps for K = 16) in process:

- intra-op threads 1 or 2, spinning on or off: the latency of one stream alone, and the
  throughput and latency of two streams at once (what LLGD_MAX_CONCURRENCY=2 does);
- batching: the per-request time of the text encoder and of the image encoder + fusion
  at batch 1, 2, 4 and 8 (different prompts, padded to the longest): what micro-batching
  concurrent requests through the encoder could gain at best, on one thread;
- the graph optimised at export and saved (``SessionOptions.optimized_model_filepath``),
  then loaded with optimisation off, against optimising on every load: session creation
  time and run time.
"""

from __future__ import annotations

import tempfile
import threading
import time
from pathlib import Path

from .common import median, pct, scene, table
from .engines import parts_onnx, timed


def streams(fn, count: int, seconds: float) -> dict:
    """``count`` threads calling ``fn`` back to back for ``seconds``: throughput and latency."""
    latencies: list[float] = []
    lock = threading.Lock()
    stop = time.perf_counter() + seconds

    def loop():
        while time.perf_counter() < stop:
            t = time.perf_counter()
            fn()
            with lock:
                latencies.append((time.perf_counter() - t) * 1e3)

    workers = [threading.Thread(target=loop) for _ in range(count)]
    start = time.perf_counter()
    for w in workers:
        w.start()
    for w in workers:
        w.join()
    return {"per_s": len(latencies) / (time.perf_counter() - start), "p50": median(latencies), "p99": pct(latencies, 99)}


def load_times(bundle_dir: Path, graph_file: str, repeats: int = 3) -> dict:
    import onnxruntime as ort

    ort.set_default_logger_severity(3)  # its note that a saved NCHWc-optimised graph is for this CPU only
    src = bundle_dir / graph_file
    with tempfile.TemporaryDirectory() as tmp:
        optimised = Path(tmp) / ("optimised-" + graph_file)
        opts = ort.SessionOptions()
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        opts.optimized_model_filepath = str(optimised)
        opts.intra_op_num_threads = 1
        ort.InferenceSession(str(src), opts, providers=["CPUExecutionProvider"])

        def create(path: Path, level):
            o = ort.SessionOptions()
            o.graph_optimization_level = level
            o.intra_op_num_threads = 1
            t = time.perf_counter()
            s = ort.InferenceSession(str(path), o, providers=["CPUExecutionProvider"])
            return (time.perf_counter() - t) * 1e3, s

        fresh = [create(src, ort.GraphOptimizationLevel.ORT_ENABLE_ALL) for _ in range(repeats)]
        saved = [create(optimised, ort.GraphOptimizationLevel.ORT_DISABLE_ALL) for _ in range(repeats)]
        return {"graph": graph_file, "load_ms_optimise_on_load": median([f[0] for f in fresh]),
                "load_ms_saved_optimised": median([s[0] for s in saved]), "sessions": (fresh[-1][1], saved[-1][1]),
                "saved_mb": optimised.stat().st_size / 1e6}


def run(bundle_dir: Path, hypotheses: int = 16, repeats: int = 40, seconds: float = 3.0) -> dict:
    import numpy as np

    from service.runtime import Bundle

    image, _, prompt = scene()
    rows = []
    for threads in (1, 2):
        for spinning in (False, True):
            bundle = Bundle(bundle_dir, threads=threads, spinning=spinning)
            whole = parts_onnx(bundle, image, prompt, hypotheses)[0]["model share (3 steps)"]
            alone = timed(whole, repeats)
            two = streams(whole, 2, seconds)
            rows.append({"threads": threads, "spinning": spinning, "alone_ms": alone, "two_streams_per_s": two["per_s"],
                         "two_streams_p50": two["p50"], "two_streams_p99": two["p99"]})
    loads = []
    bundle = Bundle(bundle_dir, threads=1)
    ids, mask, _ = bundle.tokens([prompt])
    feed = {"text.onnx": {"input_ids": ids, "attention_mask": mask},
            "encoder.onnx": {"image": bundle.model_images([image]), "text_features": bundle.text_features(ids, mask), "attention_mask": mask}}
    for graph_file, inputs in feed.items():
        info = load_times(bundle_dir, graph_file)
        fresh, saved = info.pop("sessions")
        info["run_ms_optimise_on_load"] = timed(lambda: fresh.run(None, inputs), repeats)
        info["run_ms_saved_optimised"] = timed(lambda: saved.run(None, inputs), repeats)
        a, b = fresh.run(None, inputs)[0], saved.run(None, inputs)[0]
        info["max_abs_difference"] = float(np.max(np.abs(a - b)))
        loads.append(info)
    batching = []
    for b in (1, 2, 4, 8):
        prompts = [f"{prompt} ({i})" for i in range(b)]
        ids, mask, _ = bundle.tokens(prompts)
        images = bundle.model_images([image] * b)
        feats = bundle.text_features(ids, mask)
        batching.append({"batch": b, "text_ms_per_request": timed(lambda: bundle.text_features(ids, mask), repeats) / b,
                         "image_fusion_ms_per_request": timed(lambda: bundle.run_condition(images, feats, mask), repeats) / b})
    return {"bundle": str(bundle_dir), "hypotheses": hypotheses, "threads_spinning": rows, "saved_optimisation": loads,
            "batching": batching}


def markdown(result: dict) -> str:
    a = table(["intra-op threads", "spinning", "one stream alone ms", "two streams: req/s", "two streams p50 ms", "two streams p99 ms"],
              [[r["threads"], "on" if r["spinning"] else "off", r["alone_ms"], r["two_streams_per_s"], r["two_streams_p50"],
                r["two_streams_p99"]] for r in result["threads_spinning"]])
    b = table(["graph", "load ms (optimise on load)", "load ms (saved optimised)", "run ms (optimise on load)",
               "run ms (saved optimised)", "max abs difference"],
              [[r["graph"], r["load_ms_optimise_on_load"], r["load_ms_saved_optimised"], r["run_ms_optimise_on_load"],
                r["run_ms_saved_optimised"], f"{r['max_abs_difference']:.1e}"] for r in result["saved_optimisation"]])
    c = table(["batch", "text ms per request", "image+fusion ms per request"],
              [[r["batch"], r["text_ms_per_request"], r["image_fusion_ms_per_request"]] for r in result.get("batching", [])])
    return a + "\n\n" + c + "\n\n" + b
