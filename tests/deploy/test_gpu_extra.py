"""The serve-gpu extra is the serve extra with onnxruntime-gpu in place of onnxruntime (the
two distributions install the same `onnxruntime` module and cannot live in one venv)."""

from __future__ import annotations

import tomllib
from pathlib import Path

ROOT = Path(__file__).parents[2]


def test_serve_gpu_is_serve_with_the_gpu_runtime():
    extras = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["optional-dependencies"]
    serve, gpu = extras["serve"], extras["serve-gpu"]
    assert [d for d in gpu if not d.startswith("onnxruntime-gpu")] == [d for d in serve if not d.startswith("onnxruntime")]
    assert any(d.startswith("onnxruntime-gpu") for d in gpu) and not any(d.startswith("onnxruntime-gpu") for d in serve)
