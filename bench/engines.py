"""Table 3: the same model in torch eager and in the ONNX Runtime bundle (ratios from one
run, same inputs, same thread count), and the float32 bundle against the int8 one (latency
and success, same noise).

Parts timed at batch 1 on the test scene and its prompt: the text encoder (MiniLM), the
image encoder + fusion, one consistency step for K = 16 hypotheses, and the model's whole
share of a request (text + image/fusion + 3 steps).
"""

from __future__ import annotations

import json

import time
from pathlib import Path

import numpy as np

from .common import median, scene, table


def timed(fn, repeats: int, budget_s: float = 1.5) -> float:
    """Median ms of ``fn()`` over ``repeats`` calls after 3 warm-up calls, or over as many as
    fit in ``budget_s`` (at least 3): a suite stays bounded when something is slow."""
    for _ in range(3):
        fn()
    out: list[float] = []
    stop = time.perf_counter() + budget_s
    while len(out) < repeats and (len(out) < 3 or time.perf_counter() < stop):
        t = time.perf_counter()
        fn()
        out.append((time.perf_counter() - t) * 1e3)
    return median(out)


def parts_onnx(bundle, image: np.ndarray, prompt: str, hypotheses: int):
    ids, mask, _ = bundle.tokens([prompt])
    images = bundle.model_images([image])
    feats = bundle.text_features(ids, mask)
    cond = bundle.run_condition(images, feats, mask).consistency  # one row: shared by the K rows, as the service does
    x = np.random.default_rng(0).standard_normal((hypotheses, 6)).astype(np.float32)
    t = np.full((1,), 1000.0, np.float32)
    points = bundle.points(3)

    def whole():
        f = bundle.text_features(ids, mask)
        c = bundle.run_condition(images, f, mask)
        bundle.sample(c.consistency, "consistency", 3, np.random.default_rng(0), hypotheses)

    return {"text": lambda: bundle.text_features(ids, mask), "image+fusion": lambda: bundle.run_condition(images, feats, mask),
            "consistency step": lambda: bundle.f(x, t, cond), "model share (3 steps)": whole}, (ids, mask, images, points)


def parts_torch(model, text, bundle, inputs, hypotheses: int):
    import torch

    from core.sampler import consistency_sample
    from export.bundle import EncoderGraph

    ids, mask, images, points = inputs
    ids_t, mask_t, images_t = torch.from_numpy(ids), torch.from_numpy(mask), torch.from_numpy(images)
    encoder = EncoderGraph(model)  # what encoder.onnx computes: y, presence and the networks' condition features
    with torch.no_grad():
        feats = text(ids_t, mask_t)
        cond = encoder(images_t, feats, mask_t)[2]
    x = torch.from_numpy(np.random.default_rng(0).standard_normal((hypotheses, 6)).astype(np.float32))
    t = torch.full((1,), 1000.0)

    def f(x_t, tt, c):
        return model.consistency.step(torch.from_numpy(x_t), torch.from_numpy(tt), torch.from_numpy(c)).numpy()

    def whole():
        fe = text(ids_t, mask_t)
        c = encoder(images_t, fe, mask_t)[2].numpy()
        consistency_sample(f, c, points, bundle.schedule, np.random.default_rng(0), 6, hypotheses)

    return {"text": lambda: text(ids_t, mask_t), "image+fusion": lambda: encoder(images_t, feats, mask_t),
            "consistency step": lambda: model.consistency.step(x, t, cond), "model share (3 steps)": whole}


def run(bundle_dir: Path, int8_dir: Path | None, checkpoint: Path, repeats: int = 50, thread_counts=(1, 2),
        hypotheses: int = 16, samples: int = 200) -> dict:
    import torch

    from model.text import TextEncoder
    from model.train import load_weights
    from service.runtime import Bundle

    image, _, prompt = scene()
    model, _, _ = load_weights(checkpoint)
    text = TextEncoder()
    out: dict = {"checkpoint": str(checkpoint), "bundle": str(bundle_dir), "hypotheses": hypotheses, "torch": torch.__version__,
                 "eager_vs_onnx": [], "float32_vs_int8": []}
    with torch.no_grad():
        for threads in thread_counts:
            torch.set_num_threads(threads)
            bundle = Bundle(bundle_dir, threads=threads)
            onnx_parts, inputs = parts_onnx(bundle, image, prompt, hypotheses)
            torch_parts = parts_torch(model, text, bundle, inputs, hypotheses)
            for name in onnx_parts:
                # interleaved, so a burst of load from elsewhere hits both sides alike
                tt, to = [], []
                for _ in range(3):
                    tt.append(timed(torch_parts[name], repeats // 3))
                    to.append(timed(onnx_parts[name], repeats // 3))
                out["eager_vs_onnx"].append({"threads": threads, "part": name, "torch_ms": median(tt), "onnx_ms": median(to),
                                             "ratio": median(tt) / median(to)})
    torch.set_num_threads(len(__import__("os").sched_getaffinity(0)))
    if int8_dir is not None and (int8_dir / "manifest.json").is_file() and json.loads((int8_dir / "manifest.json").read_text()).get("int8"):
        from export.parity import success_by_steps
        from model.data.synthetic import SyntheticDataset

        # present targets of the fixed test splits, half from each (the default model's)
        chosen = [s for split, n in (("test_seen", samples // 2), ("test_unseen", samples - samples // 2))
                  for s in [s for s in SyntheticDataset(split, n + n // 5 + 5) if s.present][:n]]
        for name, folder in (("float32", bundle_dir), ("int8", int8_dir)):  # one folder, both precisions
            bundle = Bundle(folder, threads=1, precision=name)
            parts, _ = parts_onnx(bundle, image, prompt, hypotheses)
            m = bundle.manifest  # the ONNX files this precision runs
            files = {g: graph.file for g, graph in m.graphs.items()} | (m.int8.graphs if name == "int8" and m.int8 else {})
            size = sum((folder / f).stat().st_size for f in files.values())
            row = {"bundle": name, "text_ms": timed(parts["text"], repeats), "image_fusion_ms": timed(parts["image+fusion"], repeats),
                   "onnx_mb": size / 1e6}
            row |= {f"success_{k}": v for k, v in success_by_steps(bundle, chosen).items()}
            row["samples"] = len(chosen)
            out["float32_vs_int8"].append(row)
    return out


def markdown(result: dict) -> str:
    a = table(["threads", "part", "torch eager ms", "ONNX Runtime ms", "torch / ONNX"],
              [[r["threads"], r["part"], r["torch_ms"], r["onnx_ms"], f"{r['ratio']:.2f}×"] for r in result["eager_vs_onnx"]])
    if not result["float32_vs_int8"]:
        return a
    b = table(["bundle", "text ms", "image+fusion ms", "success 1 step %", "success 3 steps %", "success 10 steps %", "ONNX files MB"],
              [[r["bundle"], r["text_ms"], r["image_fusion_ms"], f"{100 * r['success_1']:.1f}", f"{100 * r['success_3']:.1f}",
                f"{100 * r.get('success_10', float('nan')):.1f}", f"{r['onnx_mb']:.0f}"] for r in result["float32_vs_int8"]])
    return a + "\n\n" + b
