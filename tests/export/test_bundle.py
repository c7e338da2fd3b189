"""Export of a tiny model: the bundle round-trips, verifies itself, refuses altered files and
newer formats, takes dynamic batch sizes, and runs where torch cannot be imported."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch

from core.manifest import FORMAT_VERSION, BundleError, load_manifest
from core.schedule import NoiseSchedule
from export.__main__ import main as export_main
from model.config import TrainConfig
from model.networks import LLGD, ModelConfig
from model.train import save_weights
from service.runtime import Bundle

ROOT = Path(__file__).parents[2]
TINY = dict(input_size=64, width=8, dim=32, heads=2, fusion_layers=1, condition_dim=32, hidden=32, local_grid=3)


@pytest.fixture(scope="module")
def bundle_dir(tmp_path_factory) -> Path:
    tmp = tmp_path_factory.mktemp("export")
    torch.manual_seed(0)
    cfg = TrainConfig(model=ModelConfig(**TINY, film=False))  # the layout without FiLM; with it, below
    model = LLGD(cfg.model, NoiseSchedule()).eval()
    points = {1: [1000.0], 2: [1000.0, 100.0], 3: [1000.0, 300.0, 30.0]}
    save_weights(tmp / "model.pt", model, cfg, points, {"steps": 0, "train_minutes": 0.0, "hardware": "test"})
    out = tmp / "bundle"
    assert export_main(["--checkpoint", str(tmp / "model.pt"), "--out", str(out), "--parity-samples", "12"]) == 0
    return out


def test_a_film_model_exports_and_passes_parity(tmp_path):
    """With FiLM, what the networks read of the condition is wider (γ(y) too); the bundle
    carries it through encoder.onnx to the step graphs."""
    torch.manual_seed(0)
    cfg = TrainConfig(model=ModelConfig(**TINY, film=True))
    model = LLGD(cfg.model, NoiseSchedule()).eval()
    for net in (model.consistency.F, model.score.net):  # away from the zero initialisation
        torch.nn.init.normal_(net.film.weight, std=0.3)
    save_weights(tmp_path / "model.pt", model, cfg, {1: [1000.0], 2: [1000.0, 100.0], 3: [1000.0, 300.0, 30.0]}, {"steps": 0, "train_minutes": 0.0, "hardware": "test"})
    out = tmp_path / "bundle"
    assert export_main(["--checkpoint", str(tmp_path / "model.pt"), "--out", str(out), "--parity-samples", "6"]) == 0
    assert load_manifest(out).parity["passed"]
    enc = Bundle(out).encode([np.zeros((64, 64, 3), np.uint8)], ["pick up the ball"])
    hidden = TINY["hidden"]
    assert enc.consistency.shape == (1, hidden + hidden // 2 + 2) and enc.score.shape == (1, hidden + hidden // 2)


def test_a_refine_model_exports_and_passes_parity(tmp_path):
    """With ``refine``, the consistency network's condition carries the refine map, and its
    graph samples the map at each x_t (ONNX GridSample): parity at R = 1 and R = B."""
    torch.manual_seed(0)
    cfg = TrainConfig(model=ModelConfig(**TINY, refine=True, refine_channels=4))
    model = LLGD(cfg.model, NoiseSchedule()).eval()
    torch.nn.init.normal_(model.consistency.refine_in.weight, std=0.3)  # away from the zero initialisation
    save_weights(tmp_path / "model.pt", model, cfg, {1: [1000.0], 2: [1000.0, 20.0], 3: [1000.0, 300.0, 20.0]}, {"steps": 0, "train_minutes": 0.0, "hardware": "test"})
    out = tmp_path / "bundle"
    assert export_main(["--checkpoint", str(tmp_path / "model.pt"), "--out", str(out), "--parity-samples", "6"]) == 0
    assert load_manifest(out).parity["passed"]
    enc = Bundle(out).encode([np.zeros((64, 64, 3), np.uint8)], ["pick up the ball"])
    hidden, side = TINY["hidden"], 64 // 4
    assert enc.consistency.shape == (1, hidden + hidden // 2 + 2 + 4 * side * side)


def test_bundle_holds_the_contract(bundle_dir):
    names = {p.name for p in bundle_dir.iterdir()}
    assert names == {"text.onnx", "encoder.onnx", "consistency.onnx", "score.onnx", "tokenizer.json", "manifest.json"}
    m = load_manifest(bundle_dir)
    assert m.format_version == FORMAT_VERSION and set(m.files) == names - {"manifest.json"}
    assert m.parity["passed"] and m.parity["random"]["condition"] <= 1e-4 and m.parity["random"]["text_features"] <= 1e-4
    assert m.graphs["text"].outputs == ["text_features"] and "text_features" in m.graphs["encoder"].inputs
    assert m.time_points[3] == [1000.0, 300.0, 30.0] and m.preprocess.input_size == 64
    tok = json.loads((bundle_dir / "tokenizer.json").read_text())
    assert tok["truncation"]["max_length"] == m.text.max_tokens and tok["padding"] is None


@pytest.mark.parametrize("batch", [1, 3, 64])
def test_dynamic_batch_sizes(bundle_dir, batch):
    b = Bundle(bundle_dir)
    rng = np.random.default_rng(batch)
    images = [rng.integers(0, 255, (48 + i, 80, 3), dtype=np.uint8) for i in range(batch)]
    prompts = ["grasp the red mug by its handle", "pick up the ball"] * batch
    enc = b.encode(images, prompts[:batch])
    assert enc.condition.shape == (batch, b.manifest.condition_size) and enc.presence.shape == (batch,)
    assert np.all((enc.presence >= 0) & (enc.presence <= 1))
    assert enc.consistency.shape[0] == batch and enc.score.shape[0] == batch
    x0 = b.sample(enc.for_sampler("consistency"), "consistency", 3, rng)
    assert x0.shape == (batch, 6) and np.isfinite(x0).all()
    assert b.sample(enc.for_sampler("ode"), "ode", 4, rng).shape == (batch, 6)


@pytest.mark.parametrize("batch", [1, 5, 64])
def test_one_condition_row_is_broadcast_over_the_batch(bundle_dir, batch):
    """Format 3: consistency.onnx and score.onnx take one (t, condition) row for all rows of
    x_t, with the answer of that row repeated; the parity report checked it against torch."""
    b = Bundle(bundle_dir)
    rng = np.random.default_rng(batch)
    enc = b.encode([rng.integers(0, 255, (50, 70, 3), dtype=np.uint8)], ["grasp the red mug by its handle"])
    x = rng.standard_normal((batch, 6)).astype(np.float32)
    t = np.array([640.0], np.float32)
    for net, features in ((b.f, enc.consistency), (b.s, enc.score)):
        assert features.shape[0] == 1
        np.testing.assert_allclose(net(x, t, features), net(x, np.repeat(t, batch), np.repeat(features, batch, 0)), atol=1e-5)
    shared = b.sample(enc.consistency, "consistency", 3, np.random.default_rng(0), batch)
    repeated = b.sample(np.repeat(enc.consistency, batch, 0), "consistency", 3, np.random.default_rng(0))
    np.testing.assert_allclose(shared, repeated, atol=1e-5)
    random = b.manifest.parity["random"]
    assert max(random["x0_shared"], random["score_shared_relative"], random["condition_features_relative"]) <= 1e-4


@pytest.mark.parametrize("name", ["text.onnx", "encoder.onnx", "consistency.onnx", "score.onnx", "tokenizer.json"])
def test_a_flipped_byte_is_refused_naming_the_file(bundle_dir, tmp_path, name):
    copy = tmp_path / "bundle"
    copy.mkdir()
    for p in bundle_dir.iterdir():
        (copy / p.name).write_bytes(p.read_bytes())
    data = bytearray((copy / name).read_bytes())
    data[len(data) // 2] ^= 0x01
    (copy / name).write_bytes(bytes(data))
    with pytest.raises(BundleError, match=name.replace(".", r"\.")):
        Bundle(copy)


def test_a_newer_format_is_refused(bundle_dir, tmp_path):
    copy = tmp_path / "bundle"
    copy.mkdir()
    for p in bundle_dir.iterdir():
        (copy / p.name).write_bytes(p.read_bytes())
    manifest = json.loads((copy / "manifest.json").read_text())
    manifest["format_version"] = FORMAT_VERSION + 1
    (copy / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(BundleError, match="newer"):
        load_manifest(copy)


def test_an_older_format_is_refused_with_the_rebuild_command(bundle_dir, tmp_path):
    copy = tmp_path / "bundle"
    copy.mkdir()
    for p in bundle_dir.iterdir():
        (copy / p.name).write_bytes(p.read_bytes())
    manifest = json.loads((copy / "manifest.json").read_text())
    manifest["format_version"] = 2  # graphs that need the condition repeated for each row
    (copy / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(BundleError, match="older.*make bundle"):
        load_manifest(copy)


def test_missing_file_and_missing_manifest(bundle_dir, tmp_path):
    with pytest.raises(BundleError, match="no manifest.json"):
        load_manifest(tmp_path)
    copy = tmp_path / "bundle"
    copy.mkdir()
    for p in bundle_dir.iterdir():
        if p.name != "score.onnx":
            (copy / p.name).write_bytes(p.read_bytes())
    with pytest.raises(BundleError, match="score.onnx is missing"):
        load_manifest(copy)


def test_the_bundle_runs_without_torch(bundle_dir):
    """A fresh process where torch, transformers and sentence-transformers cannot be
    imported loads the bundle through service/ and samples grasps."""
    script = textwrap.dedent(f"""
        import sys, importlib.abc
        class Block(importlib.abc.MetaPathFinder):
            def find_spec(self, name, path=None, target=None):
                if name.split(".")[0] in ("torch", "transformers", "sentence_transformers", "model", "export"):
                    raise ImportError("blocked: " + name)
        sys.meta_path.insert(0, Block())
        import numpy as np
        from service.runtime import Bundle
        b = Bundle({str(bundle_dir)!r})
        enc = b.encode([np.full((60, 90, 3), 120, np.uint8)], ["grasp the mug"])
        x0 = b.sample(enc.consistency, "consistency", 3, np.random.default_rng(0))
        g = b.to_image(x0, (90, 60))[0]
        assert not any(m.split(".")[0] in ("torch", "transformers", "sentence_transformers") for m in sys.modules)
        print("ok", g.width > 0)
    """)
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout.strip() == "ok True"


def test_int8_graphs_are_quantized_and_stay_close(bundle_dir, tmp_path):
    """quantize_graphs: MiniLM's MatMuls dynamically, the image encoder's convolutions
    statically (calibrated on training samples); the int8 bundle verifies and runs, and its
    condition stays near float32's on a real scene."""
    import onnx

    from export.parity import quantize_graphs
    from model.data.synthetic import SyntheticDataset
    from core.manifest import sha256_of, write_manifest

    copy = tmp_path / "int8"
    copy.mkdir()
    for p in bundle_dir.iterdir():
        (copy / p.name).write_bytes(p.read_bytes())
    assert quantize_graphs(bundle_dir, copy) == ["text.onnx", "encoder.onnx"]
    ops = {name: {n.op_type for n in onnx.load(str(copy / name)).graph.node} for name in ("text.onnx", "encoder.onnx")}
    assert "MatMulInteger" in ops["text.onnx"] or "DynamicQuantizeMatMul" in ops["text.onnx"]
    assert {"QuantizeLinear", "DequantizeLinear", "Conv"} <= ops["encoder.onnx"]
    m = load_manifest(bundle_dir)
    write_manifest(copy, m.model_copy(update={"files": dict(m.files) | {n: sha256_of(copy / n) for n in ("text.onnx", "encoder.onnx")}}))
    s = SyntheticDataset("test_seen", 1)[0]
    f32, i8 = Bundle(bundle_dir).encode([s.image], [s.prompt]), Bundle(copy).encode([s.image], [s.prompt])
    a, b = f32.condition.ravel(), i8.condition.ravel()
    cosine = float(a @ b / (np.linalg.norm(a) * np.linalg.norm(b)))
    assert not np.array_equal(a, b) and cosine > 0.95, cosine  # changed by rounding, not broken


def test_quantize_int8_serves_int8_where_it_holds_and_float32_where_not(bundle_dir, tmp_path):
    """`make bundle`'s form: <out>-float32 gets the float32 bundle, the int8 one is measured
    against it, and --out gets int8 when the report holds, else a copy of float32 with the
    int8 one kept at <out>-int8 (this tiny model's report may go either way here)."""
    out = tmp_path / "served"
    checkpoint = bundle_dir.parent / "model.pt"
    assert export_main(["--checkpoint", str(checkpoint), "--out", str(out), "--quantize", "int8", "--parity-samples", "8",
                        "--int8-samples", "8"]) == 0
    f32 = load_manifest(tmp_path / "served-float32")
    assert f32.parity["passed"]
    served = load_manifest(out)
    int8_dir = tmp_path / "served-int8"
    holds = "int8" in served.parity
    i8 = served if holds else load_manifest(int8_dir)
    report = i8.parity["int8"]
    assert report["holds"] == holds and int8_dir.exists() != holds
    assert i8.version == f32.version + "-int8"
    assert set(report) >= {"float32", "int8", "max_success_drop", "mean_success_drop", "speedup", "holds"}
    assert set(report["int8"]) == {"encoder_ms_batch1", "success_1", "success_3", "success_10"} and report["samples"] == 8
    if not holds:
        assert served == f32  # the float32 bundle, files and all
    assert Bundle(out).encode([np.full((60, 90, 3), 120, np.uint8)], ["grasp the mug"]).condition.shape == (1, i8.condition_size)


@pytest.mark.parametrize("holds", [True, False])
def test_place_served_puts_the_chosen_bundle_at_out(bundle_dir, tmp_path, holds):
    """Both outcomes of the int8 report, on a real float32 bundle and its int8 quantization."""
    from export.bundle import place_served
    from export.parity import quantize_graphs

    int8 = tmp_path / "int8"
    shutil.copytree(bundle_dir, int8)
    quantize_graphs(bundle_dir, int8)
    out = tmp_path / "served"
    out.mkdir()
    (out / "stale.onnx").write_bytes(b"from an earlier export")
    assert place_served(bundle_dir, int8, out, holds) == ("int8" if holds else "float32")
    assert not (out / "stale.onnx").exists() and int8.exists() != holds
    served, float32 = ((folder / "text.onnx").read_bytes() for folder in (out, bundle_dir))
    assert (served != float32) if holds else (served == float32)
    assert (bundle_dir / "manifest.json").is_file()  # the float32 bundle stays where it was
