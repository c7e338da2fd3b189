"""The paper's encoders at their real sizes, measured without their weights: random-weight
models built from the full configurations (CLIP ViT-B/16's vision and text towers,
BERT-base), each with its parameters, the bytes a frozen-feature cache stores per image
(patch tokens in float16), its ONNX graph's size in float32 and int8 (dynamic MatMul
quantization, as the bundle's text graph), and the latency at batch 1 of torch and of ONNX
Runtime in float32 and int8 on this CPU (median of ``--repeats``). Random weights cost what
trained ones cost: the numbers are the sizes', not the values'.

    .venv/bin/python -m bench.towers_full_size                 # ~7 minutes on 2 cores, training and bundle included
    .venv/bin/python -m bench.towers_full_size --repeats 5 --only bert-base --train-steps 0 --bundle-requests 0

Then training: model.train's steps a second with the random-weight CLIP ViT-B/16 vision
tower frozen as ``model.encoder`` (224 px, the default fusion and heads, MiniLM's prompt
features as always precomputed), run live on every batch (``image_feature_cache=false``)
and reading its packed patch tokens (the default), with the bytes the pack stores per image
and the packer's rate with the tower (``--train-steps 0`` leaves this out).

Then a whole bundle of the paper's pairing, the random CLIP ViT-B/16 as both towers: trained
two steps, exported with int8, served by a real ``python -m service`` (``clip_bundle``;
``--bundle-requests 0`` leaves this out).

Prints the tables and writes them to ``--out`` (bench/results/towers_full_size.json).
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

from .common import cpu_model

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


def training_rates(work: Path, steps: int, batch: int) -> dict:
    """model.train with the full-size random CLIP ViT-B/16 vision tower, frozen: the median
    seconds a step (after the first two) live and cached, the pack's bytes per image and
    its packing rate."""
    from transformers import CLIPVisionConfig, CLIPVisionModel

    from model.config import TrainConfig, apply_overrides
    from model.train import train
    from model.trainset import TOKENS

    folder = work / "clip-b16-vision"
    torch.manual_seed(0)
    CLIPVisionModel(CLIPVisionConfig(patch_size=16)).save_pretrained(str(folder))
    rows = {}
    for mode, cached in (("cached", "true"), ("live", "false")):
        cfg = apply_overrides(TrainConfig(), [
            f"model.encoder=clip:{folder}", "model.input_size=224", f"train_samples={4 * batch}", "val_samples=8",
            f"batch_size={batch}", f"max_steps={steps if cached == 'true' else max(4, steps // 5)}", "log_every=1",
            "warmup_steps=1", "eval_every_minutes=1000", "tune_steps=1", f"image_feature_cache={cached}", "bf16=false",
            f"run_dir={work / mode}", f"cache_dir={work / ('cache-' + mode)}"])
        start = time.perf_counter()
        weights = train(cfg)
        log = [json.loads(line) for line in (weights.parent / "log.jsonl").read_text().splitlines()]
        minutes = [r["minutes"] for r in log if r["kind"] == "train"]
        per_step = statistics.median(np.diff(minutes[1:]) * 60)
        rows[mode] = {"steps": len(minutes), "s_per_step": round(per_step, 3), "steps_per_s": round(1 / per_step, 3),
                      "run_s": round(time.perf_counter() - start, 1)}
        pack = next((work / ("cache-" + mode)).glob("*-shards"))
        if cached == "true":
            tokens = sum(p.stat().st_size for p in pack.glob(f"shard-*/{TOKENS}.npy"))
            rows[mode]["cache_bytes_per_image"] = tokens // (4 * batch)
        rows[mode]["pack_bytes_per_image"] = sum(p.stat().st_size for p in pack.rglob("*.npy")) // (4 * batch)
    rows["batch_size"], rows["speedup"] = batch, round(rows["live"]["s_per_step"] / rows["cached"]["s_per_step"], 1)
    return rows


def write_full_clip(folder: Path) -> Path:
    """A random-weight CLIP ViT-B/16 (openai/clip-vit-base-patch16's configuration: both
    towers in one folder, as the hub's) with the tests' small CLIP tokenizer (the same
    pipeline; its few hundred tokens are ids the 49,408-row embedding holds) and CLIP's
    preprocessing at 224 px."""
    import sys

    from transformers import CLIPConfig, CLIPModel

    sys.path.insert(0, str(Path(__file__).parents[1] / "tests" / "model"))
    from tower_fixtures import CLIP_MAX_POSITIONS, CLIP_MEAN, CLIP_SPECIALS, CLIP_STD, clip_tokenizer

    tok = clip_tokenizer()
    bos, eos = (tok.token_to_id(t) for t in CLIP_SPECIALS)
    torch.manual_seed(0)
    config = CLIPConfig(text_config={"bos_token_id": bos, "eos_token_id": eos, "pad_token_id": eos},
                        vision_config={"patch_size": 16}, attn_implementation="eager")
    CLIPModel(config).save_pretrained(str(folder))
    tok.save(str(folder / "tokenizer.json"))
    (folder / "tokenizer_config.json").write_text(json.dumps(
        {"tokenizer_class": "CLIPTokenizer", "model_max_length": CLIP_MAX_POSITIONS}))
    (folder / "preprocessor_config.json").write_text(json.dumps(
        {"image_mean": CLIP_MEAN, "image_std": CLIP_STD, "size": {"shortest_edge": 224},
         "crop_size": {"height": 224, "width": 224}}))
    return folder


# The service's default shares the cores out among the requests that may compute at once (2
# at once: 1 ONNX Runtime thread each on 2 cores); a lone client's latency is the other row's.
SERVICE_SETTINGS = {"default settings": {}, "one request at a time": {"max_concurrency": 1}}


def clip_bundle(work: Path, requests: int) -> dict:
    """The paper's pairing as a whole bundle: the full-size random CLIP ViT-B/16 as both
    towers, trained two cached steps with the default fusion and heads, exported by
    ``python -m export --quantize int8`` (its parity and int8 checks), then served by a
    real ``python -m service`` in float32 and in int8, each with SERVICE_SETTINGS: the
    bundle's files and their sizes, the export's minutes, the service's resident memory once
    ready, and /grasp's latency (640x480 JPEG, 3 steps, a seen and a new prompt;
    bench.http_latency's measure)."""
    import subprocess
    import sys

    from model.config import TrainConfig, apply_overrides
    from model.train import train

    from .common import descendants, rss_mib, scene, service
    from .http_latency import measure

    def resident(pid: int) -> float:  # the service's process and any children, MiB
        return round(sum(rss_mib(p) for p in [pid, *descendants(pid)]), 1)

    folder = write_full_clip(work / "clip-b16")
    cfg = apply_overrides(TrainConfig(), [
        f"model.encoder=clip:{folder}", f"model.text_encoder=clip:{folder}", "model.input_size=224",
        "train_samples=64", "val_samples=8", "batch_size=32", "max_steps=2", "log_every=1", "warmup_steps=1",
        "eval_every_minutes=1000", "tune_steps=3", "bf16=false", f"run_dir={work / 'clip-run'}",
        f"cache_dir={work / 'clip-cache'}"])
    weights = train(cfg)
    bundle = work / "clip-bundle"
    start = time.perf_counter()
    subprocess.run([sys.executable, "-m", "export", "--checkpoint", str(weights), "--out", str(bundle),
                    "--parity-samples", "8", "--quantize", "int8", "--int8-samples", "8"], check=True,
                   cwd=Path(__file__).parents[1])
    export_min = round((time.perf_counter() - start) / 60, 1)
    files = {p.name: p.stat().st_size for p in sorted(bundle.iterdir())}
    int8_only = {"encoder.int8.onnx", "text.int8.onnx", "int8_check.npz"}
    _, jpeg, prompt = scene()
    served = {}
    for precision in ("float32", "int8"):
        for label, settings in SERVICE_SETTINGS.items():
            with service(bundle, precision=precision, **settings) as server:
                row = served[f"{precision}, {label}"] = {"rss_mib_ready": resident(server.process.pid)}
                for fresh in (False, True):
                    got = measure(server.url, jpeg, prompt, 3, requests, 3, fresh)
                    row["new" if fresh else "seen"] = {k: got[k] for k in ("p50", "p90", "server_p50")}
                row["rss_mib_after"] = resident(server.process.pid)
    return {"files": files, "total_mb": round(sum(files.values()) / 1e6, 1),
            "float32_only_mb": round(sum(v for k, v in files.items() if k not in int8_only) / 1e6, 1),
            "export_minutes": export_min, "requests": requests, "served": served,
            "parity": json.loads((work / "clip-bundle.report.json").read_text()).get("parity", {}).get("passed")}


# The paper's configuration (CLIP ViT-B/16 towers, an ALBEF fusion at BERT-base's width and
# depth, the two heads) and a smaller one for a CPU: docs/model.md's recipe
CONFIGS = {
    "paper": ["model.dim=768", "model.heads=12", "model.fusion_layers=6", "model.condition_dim=768", "model.hidden=1024"],
    "cpu": [],  # the default fusion and heads (d 128, 2 layers)
}


def training_flops(folder: Path, batch: int = 4) -> dict:
    """FLOPs a sample (torch's FlopCounterMode: matmuls and convolutions, 2 per multiply-add)
    of the frozen tower's forward and of a cached training step (the fusion and heads'
    forward and backward, the losses' 8 noise draws included), for each of CONFIGS."""
    from torch.utils.flop_counter import FlopCounterMode

    from model.config import TrainConfig, apply_overrides
    from model.losses import Batch, objective_losses
    from model.networks import LLGD
    from model.train import head_options, schedule_of, total_loss

    out = {}
    for name, keys in CONFIGS.items():
        cfg = apply_overrides(TrainConfig(), [f"model.encoder=clip:{folder}", "model.input_size=224", *keys])
        model = LLGD(cfg.model, schedule_of(cfg))
        enc = model.encoder.image
        image = torch.zeros(batch, 3, 224, 224)
        with torch.no_grad(), FlopCounterMode(display=False) as tower:
            tokens = enc.patch_tokens(image)
        text = torch.zeros(batch, 16, 384)
        grasps = torch.zeros(batch, 4, 6)
        b = Batch(tokens, text, torch.ones(batch, 16, dtype=torch.long), torch.ones(batch, dtype=torch.bool), grasps,
                  torch.ones(batch, 4, dtype=torch.bool), torch.zeros(batch, 2))
        boundaries = torch.tensor(model.schedule.boundaries(cfg.N), dtype=torch.float32)
        with FlopCounterMode(display=False) as step:
            losses = objective_losses(model, model, b, boundaries, cfg.grounding_sigma, **head_options(cfg, cfg.grasp_draw))
            total_loss(losses, cfg).backward()
        trained = sum(p.numel() for p in model.parameters() if p.requires_grad)
        out[name] = {"keys": keys, "trained_parameters_m": round(trained / 1e6, 2),
                     "tower_gflops_per_image": round(tower.get_total_flops() / batch / 1e9, 2),
                     "cached_step_gflops_per_sample": round(step.get_total_flops() / batch / 1e9, 3)}
    return out


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--only", action="append", help="measure only these towers (repeatable)")
    parser.add_argument("--train-steps", type=int, default=20, help="cached training steps (live: a fifth); 0: none")
    parser.add_argument("--batch-size", type=int, default=32, help="training batch")
    parser.add_argument("--bundle-requests", type=int, default=20,
                        help="timed /grasp requests a row of the full-size CLIP bundle; 0: no bundle")
    parser.add_argument("--out", type=Path, default=Path("bench/results/towers_full_size.json"))
    args = parser.parse_args(argv)
    rows, training, bundle = {}, None, None
    with tempfile.TemporaryDirectory() as work:
        for name, (build, role) in towers().items():
            if args.only and name not in args.only:
                continue
            print(f"measuring {name} ...", flush=True)
            rows[name] = measure(name, build, role, args.repeats, Path(work))
        if args.train_steps:
            print("training with the CLIP ViT-B/16 vision tower, cached and live ...", flush=True)
            training = training_rates(Path(work), args.train_steps, args.batch_size)
            training["flops"] = training_flops(Path(work) / "clip-b16-vision")
        if args.bundle_requests:
            print("a whole bundle of the full-size CLIP ViT-B/16 towers: train, export, serve ...", flush=True)
            bundle = clip_bundle(Path(work), args.bundle_requests)
    cpu = cpu_model()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"cpu": cpu, "threads": torch.get_num_threads(), "repeats": args.repeats,
                                    "rows": rows, "training": training, "bundle": bundle}, indent=1))
    print(f"| tower | parameters | cache / image | ONNX fp32 / int8 | torch | ORT fp32 | ORT int8 |  ({cpu}, batch 1)")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for name, r in rows.items():
        cache = f"{r['cache_bytes_per_image'] / 1024:.0f} KiB" if "cache_bytes_per_image" in r else "—"
        print(f"| {name} | {r['parameters_m']} M | {cache} | {r['onnx_fp32_mb']} / {r['onnx_int8_mb']} MB | {r['torch_ms']} ms | "
              f"{r['onnx_fp32_ms']} ms | {r['onnx_int8_ms']} ms |")
    if training:
        print(f"\ntraining, CLIP ViT-B/16 vision frozen, batch {training['batch_size']}: live "
              f"{training['live']['s_per_step']} s a step, cached {training['cached']['s_per_step']} s a step "
              f"({training['speedup']}x); the pack stores {training['cached']['cache_bytes_per_image'] / 1024:.0f} KiB "
              f"of tokens an image ({training['cached']['pack_bytes_per_image'] / 1024:.0f} KiB in all)")
        for name, f in training["flops"].items():
            print(f"FLOPs a sample, {name} configuration ({f['trained_parameters_m']} M trained): the tower's forward "
                  f"{f['tower_gflops_per_image']} G, a cached training step {f['cached_step_gflops_per_sample']} G")

    if bundle:
        print(f"\nthe full-size CLIP bundle: {bundle['total_mb']} MB ({bundle['float32_only_mb']} MB without the int8 "
              f"files), exported in {bundle['export_minutes']} min, parity passed: {bundle['parity']}")
        for name, size in bundle["files"].items():
            print(f"  {name}: {size / 1e6:.1f} MB")
        for precision, r in bundle["served"].items():
            print(f"  served {precision}: {r['rss_mib_ready']} MiB resident when ready ({r['rss_mib_after']} after); "
                  f"/grasp p50 {r['seen']['p50']:.0f} ms a seen prompt, {r['new']['p50']:.0f} ms a new one")

if __name__ == "__main__":
    main()
