"""Table 5: for the text encoder, the image encoder + fusion and one consistency
step of the default model: the larger of FLOPs / this CPU's matmul rate and weight bytes /
its memory bandwidth, both measured in the same run, and the measured time over that floor.

- FLOPs: counted by torch's FlopCounterMode on the very modules the graphs were exported
  from, at the inputs timed (batch 1, the test prompt's tokens; K = 16 for the step).
- Weight bytes: the graph's initializers, except embedding tables read by a Gather, of
  which only the rows looked up (one per token) are read.
- Matmul rate: ONNX Runtime's own MatMul (MLAS) on a 1024^3 float32 product, per thread
  count; memory bandwidth: numpy copying a 1 GiB array (bytes read + written), one thread.
- Measured: ONNX Runtime at batch 1, on the thread count of the service's default (1).
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from .common import median, scene, table
from .engines import parts_onnx, timed


def matmul_rate(threads: int, n: int = 1024, repeats: int = 7) -> float:
    """GFLOP/s of ONNX Runtime's float32 MatMul, n x n x n."""
    import onnx
    import onnxruntime as ort
    from onnx import TensorProto, helper, numpy_helper

    b = numpy_helper.from_array(np.random.default_rng(0).standard_normal((n, n)).astype(np.float32), "B")
    graph = helper.make_graph([helper.make_node("MatMul", ["A", "B"], ["C"])], "mm",
                              [helper.make_tensor_value_info("A", TensorProto.FLOAT, [n, n])],
                              [helper.make_tensor_value_info("C", TensorProto.FLOAT, [n, n])], [b])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
    sess = ort.InferenceSession(model.SerializeToString(), opts, providers=["CPUExecutionProvider"])
    a = np.random.default_rng(1).standard_normal((n, n)).astype(np.float32)
    ms = timed(lambda: sess.run(None, {"A": a}), repeats)
    return 2 * n**3 / (ms * 1e-3) / 1e9


def bandwidth(gib: float = 1.0, repeats: int = 5) -> float:
    """GB/s of one thread copying ``gib`` GiB (read + write counted)."""
    src = np.ones(int(gib * 2**30) // 4, np.float32)
    dst = np.empty_like(src)
    np.copyto(dst, src)  # touch every page first
    out = []
    for _ in range(repeats):
        t = time.perf_counter()
        np.copyto(dst, src)
        out.append(time.perf_counter() - t)
    return 2 * src.nbytes / median(out) / 1e9


def weight_bytes(path: Path, tokens: int) -> dict:
    import onnx
    from onnx import numpy_helper

    model = onnx.load(str(path))
    gathered = {n.input[0] for n in model.graph.node if n.op_type == "Gather"}
    total = read = 0
    for init in model.graph.initializer:
        arr = numpy_helper.to_array(init)
        total += arr.nbytes
        if init.name in gathered and arr.ndim == 2:
            read += min(tokens, arr.shape[0]) * arr.shape[1] * arr.itemsize  # the rows looked up
        else:
            read += arr.nbytes
    return {"all": total, "read": read}


def flops(checkpoint: Path, bundle, image: np.ndarray, prompt: str, hypotheses: int) -> dict:
    import torch
    from torch.utils.flop_counter import FlopCounterMode

    from export.bundle import EncoderGraph
    from model.text import TextEncoder
    from model.train import load_weights

    model, _, _ = load_weights(checkpoint)
    text = TextEncoder()
    ids, mask, _ = bundle.tokens([prompt])
    ids_t, mask_t = torch.from_numpy(ids), torch.from_numpy(mask)
    images = torch.from_numpy(bundle.model_images([image]))
    out = {}
    with torch.no_grad():
        feats = text(ids_t, mask_t)
        encoder = EncoderGraph(model)  # what encoder.onnx computes
        cond = encoder(images, feats, mask_t)[2]
        calls = {"text": lambda: text(ids_t, mask_t), "image+fusion": lambda: encoder(images, feats, mask_t),
                 "consistency step": lambda: model.consistency.step(torch.zeros(hypotheses, 6), torch.full((1,), 500.0), cond)}
        for name, call in calls.items():
            counter = FlopCounterMode(display=False)
            with counter:
                call()
            out[name] = int(counter.get_total_flops())
    return out


def run(bundle_dir: Path, checkpoint: Path, hypotheses: int = 16, repeats: int = 60) -> dict:
    from service.runtime import Bundle

    image, _, prompt = scene()
    rates = {t: matmul_rate(t) for t in (1, 2)}
    bw = bandwidth()
    bundle = Bundle(bundle_dir, threads=1)
    tokens = int(bundle.tokens([prompt])[0].shape[1])
    parts, _ = parts_onnx(bundle, image, prompt, hypotheses)
    counted = flops(checkpoint, bundle, image, prompt, hypotheses)
    files = {"text": "text", "image+fusion": "encoder", "consistency step": "consistency"}
    rows = []
    for name, graph in files.items():
        w = weight_bytes(bundle_dir / bundle.manifest.graphs[graph].file, tokens)
        compute_ms = counted[name] / (rates[1] * 1e9) * 1e3
        memory_ms = w["read"] / (bw * 1e9) * 1e3
        floor_ms = max(compute_ms, memory_ms)
        measured = timed(parts[name], repeats)
        rows.append({"part": name, "gflop": counted[name] / 1e9, "weight_mb_read": w["read"] / 1e6, "weight_mb_all": w["all"] / 1e6,
                     "compute_floor_ms": compute_ms, "memory_floor_ms": memory_ms, "floor_ms": floor_ms,
                     "bound": "compute" if compute_ms >= memory_ms else "memory", "measured_ms": measured,
                     "measured_over_floor": measured / floor_ms})
    # The encoder as the service runs it for a new prompt: text.onnx then encoder.onnx.
    ids, mask, _ = bundle.tokens([prompt])
    images = bundle.model_images([image])
    both = [r for r in rows if r["part"] in ("text", "image+fusion")]
    gflop, mb = sum(r["gflop"] for r in both), sum(r["weight_mb_read"] for r in both)
    compute_ms, memory_ms = gflop / rates[1] * 1e3, mb / 1e3 / bw * 1e3
    measured = timed(lambda: bundle.run_encoder(images, ids, mask), repeats)
    floor_ms = max(compute_ms, memory_ms)
    rows.append({"part": "encoder (text + image+fusion)", "gflop": gflop, "weight_mb_read": mb,
                 "weight_mb_all": sum(r["weight_mb_all"] for r in both), "compute_floor_ms": compute_ms, "memory_floor_ms": memory_ms,
                 "floor_ms": floor_ms, "bound": "compute" if compute_ms >= memory_ms else "memory", "measured_ms": measured,
                 "measured_over_floor": measured / floor_ms})
    return {"matmul_gflops": {str(k): v for k, v in rates.items()}, "bandwidth_gbs_1thread": bw, "tokens": tokens,
            "hypotheses": hypotheses, "threads": 1, "rows": rows}


def markdown(result: dict) -> str:
    rows = [[r["part"], f"{r['gflop']:.3f}", f"{r['weight_mb_read']:.1f}", r["compute_floor_ms"], r["memory_floor_ms"], r["bound"],
             r["measured_ms"], f"{r['measured_over_floor']:.1f}×"] for r in result["rows"]]
    head = (f"Measured in this run: ONNX Runtime MatMul {result['matmul_gflops']['1']:.0f} GFLOP/s on 1 thread, "
            f"{result['matmul_gflops']['2']:.0f} on 2; memory copy {result['bandwidth_gbs_1thread']:.1f} GB/s on 1 thread. "
            f"Batch 1, {result['tokens']} tokens; the step for K = {result['hypotheses']} hypotheses; 1 thread.\n\n")
    return head + table(["part", "GFLOP", "weights read MB", "compute floor ms", "memory floor ms", "bound by",
                         "measured ms", "measured / floor"], rows)
