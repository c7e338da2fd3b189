"""The paper's encoders at their real sizes, measured without their weights: random-weight
models built from the full configurations (CLIP ViT-B/16's vision and text towers,
BERT-base), each with its parameters, the bytes a frozen-feature cache stores per image
(patch tokens in float16), its ONNX graph's size in float32 and int8 (dynamic MatMul
quantization, as the bundle's text graph), and the latency at batch 1 of torch and of ONNX
Runtime in float32 and int8 on this CPU (median of ``--repeats``). Random weights cost what
trained ones cost: the numbers are the sizes', not the values'.

    .venv/bin/python -m bench.towers_full_size                 # ~5 minutes on 2 cores
    .venv/bin/python -m bench.towers_full_size --repeats 5 --only bert-base

Prints a table and writes it to ``--out`` (bench/results/towers_full_size.json).
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np
import torch

TEXT_TOKENS = 16  # a grasp prompt's length in tokens, with its special tokens


def towers() -> dict:
    """name -> (a builder of the random-weight module, its role)."""
    from transformers import BertConfig, BertModel, CLIPTextConfig, CLIPTextModel, CLIPVisionConfig, CLIPVisionModel

    eager = {"attn_implementation": "eager"}
    return {
        # CLIP ViT-B/16 (openai/clip-vit-base-patch16): the vision config's defaults but the patch
        "clip-b16-vision": (lambda: CLIPVisionModel(CLIPVisionConfig(patch_size=16, **eager)), "image"),
        "clip-b16-text": (lambda: CLIPTextModel(CLIPTextConfig(**eager)), "text"),
        "bert-base": (lambda: BertModel(BertConfig(**eager), add_pooling_layer=False), "text"),
    }


class TokensOf(torch.nn.Module):
    """A tower's token features as its one output: what the bundle's graphs take."""

    def __init__(self, model, role: str) -> None:
        super().__init__()
        self.model, self.role = model, role

    def forward(self, *inputs):
        if self.role == "image":
            return self.model(pixel_values=inputs[0]).last_hidden_state
        return self.model(input_ids=inputs[0], attention_mask=inputs[1]).last_hidden_state


def _median_ms(run, repeats: int) -> float:
    run()  # the first call builds kernels
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        run()
        times.append((time.perf_counter() - start) * 1000)
    return round(statistics.median(times), 2)


def measure(name: str, build, role: str, repeats: int, work: Path) -> dict:
    import onnxruntime as ort
    from onnxruntime.quantization import QuantType, quantize_dynamic

    torch.manual_seed(0)
    model = build().eval()
    cfg = model.config
    wrapped = TokensOf(model, role).eval()
    if role == "image":
        inputs = (torch.zeros(1, 3, cfg.image_size, cfg.image_size),)
        names, feeds = ["image"], {"image": inputs[0].numpy()}
    else:
        ids = torch.randint(0, cfg.vocab_size, (1, TEXT_TOKENS))
        inputs = (ids, torch.ones_like(ids))
        names, feeds = ["input_ids", "attention_mask"], {"input_ids": ids.numpy(), "attention_mask": inputs[1].numpy()}
    fp32, int8 = work / f"{name}.onnx", work / f"{name}.int8.onnx"
    with warnings.catch_warnings(), torch.no_grad():
        warnings.simplefilter("ignore")
        torch.onnx.export(wrapped, inputs, str(fp32), input_names=names, output_names=["tokens"], opset_version=17,
                          dynamo=False, do_constant_folding=True)
        out = wrapped(*inputs)
        torch_ms = _median_ms(lambda: wrapped(*inputs), repeats)
    quantize_dynamic(str(fp32), str(int8), weight_type=QuantType.QInt8, op_types_to_quantize=["MatMul", "Gemm"])
    row = {"role": role, "parameters_m": round(sum(p.numel() for p in model.parameters()) / 1e6, 2),
           "dim": cfg.hidden_size, "tokens": out.shape[1], "torch_ms": torch_ms}
    if role == "image":
        patches = (cfg.image_size // cfg.patch_size) ** 2
        row |= {"resolution": cfg.image_size, "patch": cfg.patch_size, "cache_bytes_per_image": patches * cfg.hidden_size * 2}
    for kind, path in (("fp32", fp32), ("int8", int8)):
        session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
        got = session.run(None, feeds)[0]
        row[f"onnx_{kind}_mb"] = round(path.stat().st_size / 1e6, 1)
        row[f"onnx_{kind}_ms"] = _median_ms(lambda: session.run(None, feeds), repeats)
        row[f"onnx_{kind}_max_diff"] = float(np.abs(got - out.numpy()).max())
    return row


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--only", action="append", help="measure only these towers (repeatable)")
    parser.add_argument("--out", type=Path, default=Path("bench/results/towers_full_size.json"))
    args = parser.parse_args(argv)
    rows = {}
    with tempfile.TemporaryDirectory() as work:
        for name, (build, role) in towers().items():
            if args.only and name not in args.only:
                continue
            print(f"measuring {name} ...", flush=True)
            rows[name] = measure(name, build, role, args.repeats, Path(work))
    cpu = next((line.split(":", 1)[1].strip() for line in Path("/proc/cpuinfo").read_text().splitlines()
                if line.startswith("model name")), "unknown CPU")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"cpu": cpu, "repeats": args.repeats, "rows": rows}, indent=1))
    print(f"| tower | parameters | cache / image | ONNX fp32 / int8 | torch | ORT fp32 | ORT int8 |  ({cpu}, batch 1)")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for name, r in rows.items():
        cache = f"{r['cache_bytes_per_image'] / 1024:.0f} KiB" if "cache_bytes_per_image" in r else "—"
        print(f"| {name} | {r['parameters_m']} M | {cache} | {r['onnx_fp32_mb']} / {r['onnx_int8_mb']} MB | {r['torch_ms']} ms | "
              f"{r['onnx_fp32_ms']} ms | {r['onnx_int8_ms']} ms |")


if __name__ == "__main__":
    main()
