"""The paper's encoders end to end: a tiny random-weight CLIP folder as both towers
(``model.encoder=clip:DIR``, ``model.text_encoder=clip:DIR``) -> ``python -m model.train``
(a few steps) -> ``python -m export`` with its parity checks -> a real ``python -m service``
process in which torch cannot be imported, answering ``/grasp`` from the CLIP bundle."""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import httpx
import onnx

sys.path.insert(0, str(Path(__file__).parent / "model"))  # the tests are not a package
from tower_fixtures import IMAGE, SMALL, write_tiny_clip  # noqa: E402

_spec = importlib.util.spec_from_file_location("llgd_service_live", Path(__file__).parent / "service" / "live.py")
live = sys.modules.setdefault("llgd_service_live", importlib.util.module_from_spec(_spec))
_spec.loader.exec_module(live)

ROOT = Path(__file__).parents[1]
TINY = [
    f"model.input_size={IMAGE['image_size']}", "model.dim=32", "model.heads=2", "model.fusion_layers=1",
    "model.condition_dim=32", "model.hidden=64", "model.local_grid=3", "train_samples=120", "val_samples=16",
    "batch_size=8", "warmup_steps=2", "log_every=2", "data_workers=1", "tune_steps=2,3", "N=50",
    "eval_every_minutes=1000", "bf16=false", "max_steps=4", "threads=1",
]
# torch (and the training side) blocked in the service's process: a sitecustomize on its path
NO_TORCH = textwrap.dedent("""
    import importlib.abc, sys
    class _Block(importlib.abc.MetaPathFinder):
        def find_spec(self, name, path=None, target=None):
            if name.split(".")[0] in ("torch", "transformers", "model", "export"):
                raise ImportError("blocked in the service: " + name)
    sys.meta_path.insert(0, _Block())
""")


def _run(*args: str, cwd: Path = ROOT) -> subprocess.CompletedProcess:
    env = os.environ | {"HF_HUB_OFFLINE": "1"}
    done = subprocess.run([sys.executable, *args], cwd=cwd, capture_output=True, text=True, timeout=900, env=env)
    assert done.returncode == 0, done.stderr[-3000:]
    return done


def test_a_clip_model_trains_exports_with_parity_and_serves_without_torch(tmp_path):
    clip = write_tiny_clip(tmp_path / "clip-tiny")
    run = tmp_path / "run"
    keys = TINY + [f"model.encoder=clip:{clip}", f"model.text_encoder=clip:{clip}", f"run_dir={run}",
                   f"cache_dir={tmp_path / 'cache'}"]
    _run("-m", "model.train", *[a for kv in keys for a in ("--set", kv)])
    bundle = tmp_path / "bundle"
    _run("-m", "export", "--checkpoint", str(run / "model.pt"), "--out", str(bundle), "--parity-samples", "8",
         "--quantize", "int8", "--int8-samples", "8")
    report = json.loads((tmp_path / "bundle.report.json").read_text())
    assert report["parity"]["passed"], report["parity"]
    manifest = json.loads((bundle / "manifest.json").read_text())
    assert manifest["text"]["kind"] == "clip" and manifest["text"]["encoder"].startswith("clip:clip-tiny@")
    assert manifest["text"]["special_tokens"]["end"]["token"] == "<|endoftext|>"
    image = manifest["image_encoder"]
    assert image["kind"] == "clip" and image["name"] == manifest["text"]["encoder"]  # one folder, both towers
    assert (image["resolution"], image["patch"], image["dim"]) == (IMAGE["image_size"], IMAGE["patch_size"], 32)
    # the tower is a transformer: its int8 graph quantizes the MatMul weights, as the text graph's
    assert manifest["int8"]["method"]["encoder.int8.onnx"].startswith("dynamic int8")
    # and it does: the frozen tower's weights are the graph's initializers, not Constant
    # nodes (which the quantizer leaves in float32): six MatMuls a layer (q, k, v, out, fc1, fc2)
    int8 = onnx.load(str(bundle / "encoder.int8.onnx"))
    quantized = [n.name for n in int8.graph.node if n.op_type == "MatMulInteger" and "/tower/" in n.name]
    assert len(quantized) == 6 * SMALL["num_hidden_layers"], quantized
    assert report["int8"]["startup_check_deviation"] is not None

    blocker = tmp_path / "no-torch"
    blocker.mkdir()
    (blocker / "sitecustomize.py").write_text(NO_TORCH)
    server = live.start(bundle, tmp_path, PYTHONPATH=f"{blocker}{os.pathsep}{ROOT}")
    try:
        answer = httpx.post(f"{server.url}/grasp", **live.multipart(_scene_png()), timeout=60)
    finally:
        live.stop(server)
    assert answer.status_code == 200, answer.text
    assert answer.json()["grasps"]


def _scene_png() -> bytes:
    """A synthetic scene at the release size, as a photo is sent."""
    import cv2

    from model.data.synthetic import SyntheticDataset
    from model.data.synthetic.copy import at_release_size

    scene = at_release_size(next(s for s in SyntheticDataset("test_seen", 4) if s.present))
    ok, data = cv2.imencode(".png", cv2.cvtColor(scene.image, cv2.COLOR_RGB2BGR))
    assert ok
    return data.tobytes()
