"""Fixtures of the service tests: a tiny real bundle (a random model exported exactly as
`make bundle` exports a trained one), apps on it, and images.

The bundle is built once per session in a temporary folder (30-60 s: the export traces the
real MiniLM text encoder and checks parity). ``LLGD_TEST_BUNDLE=/some/folder`` reuses one
built before, to iterate faster; it is built there when the folder does not exist.
"""

from __future__ import annotations

import os
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np
import pytest

ROOT = Path(__file__).parents[2]
TINY = dict(input_size=64, width=8, dim=32, heads=2, fusion_layers=1, condition_dim=32, hidden=32, local_grid=3)
# Stored time points for 1 and 3 steps only: every other step count exercises the
# service's derived (default) time points.
TIME_POINTS = {1: [1000.0], 3: [1000.0, 300.0, 30.0]}


def build_bundle(out: Path) -> Path:
    import torch

    from core.schedule import NoiseSchedule
    from export.__main__ import main as export_main
    from model.config import TrainConfig
    from model.networks import LLGD, ModelConfig
    from model.train import save_weights

    out.parent.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(0)
    cfg = TrainConfig(model=ModelConfig(**TINY))
    model = LLGD(cfg.model, NoiseSchedule()).eval()
    checkpoint = out.parent / (out.name + "-model.pt")
    save_weights(checkpoint, model, cfg, TIME_POINTS, {"steps": 0, "train_minutes": 0.0, "hardware": "test"})
    assert export_main(["--checkpoint", str(checkpoint), "--out", str(out), "--parity-samples", "12"]) == 0
    return out


@pytest.fixture(scope="session")
def bundle_dir(tmp_path_factory) -> Path:
    reuse = os.environ.get("LLGD_TEST_BUNDLE")
    if reuse:
        path = Path(reuse)
        return path if (path / "manifest.json").is_file() else build_bundle(path)
    return build_bundle(tmp_path_factory.mktemp("service") / "bundle")


@pytest.fixture(scope="session")
def bundle(bundle_dir):
    """One opened bundle shared by the in-process apps (opening the text encoder's graph is
    the slow part of a start)."""
    from service.runtime import Bundle

    return Bundle(bundle_dir, threads=1)


def settings_for(bundle_dir: Path, **overrides):
    from service.settings import Settings

    values = dict(bundle_dir=bundle_dir, min_presence=0.0, threads=1, hypotheses=8)
    values.update(overrides)
    return Settings(**values)


def wait_ready(client, timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        r = client.get("/readyz")
        if r.status_code == 200:
            return
        assert "could not be loaded" not in r.text, r.text
        time.sleep(0.02)
    raise AssertionError(f"not ready after {timeout} s: {client.get('/readyz').text}")


@contextmanager
def running_client(bundle, bundle_dir: Path, **overrides) -> Iterator:
    """A TestClient on an app serving ``bundle``, lifespan started and warmed up."""
    from fastapi.testclient import TestClient

    from service.app import create_app

    app = create_app(settings_for(bundle_dir, **overrides), bundle=bundle)
    with TestClient(app, raise_server_exceptions=False) as client:
        wait_ready(client)
        yield client


@pytest.fixture(scope="module")
def client(bundle, bundle_dir):
    with running_client(bundle, bundle_dir) as c:
        yield c


def encode(image: np.ndarray, ext: str = ".png", params: list[int] | None = None) -> bytes:
    """RGB (or gray / RGBA / 16-bit) array -> encoded bytes (OpenCV wants BGR order)."""
    if image.ndim == 3 and image.shape[2] == 3:
        image = image[:, :, ::-1]
    elif image.ndim == 3 and image.shape[2] == 4:
        image = image[:, :, [2, 1, 0, 3]]
    ok, data = cv2.imencode(ext, np.ascontiguousarray(image), params or [])
    assert ok
    return data.tobytes()


def scene(width: int = 96, height: int = 64, seed: int = 0) -> np.ndarray:
    """A small RGB test picture: a red disc and a blue bar on gray, with noise."""
    rng = np.random.default_rng(seed)
    img = np.full((height, width, 3), 128, np.uint8)
    cv2.circle(img, (width // 3, height // 2), max(2, min(width, height) // 5), (220, 30, 30), -1)
    cv2.rectangle(img, (2 * width // 3, height // 4), (2 * width // 3 + max(2, width // 10), 3 * height // 4), (30, 30, 220), -1)
    return np.clip(img + rng.integers(-10, 10, img.shape), 0, 255).astype(np.uint8)


@pytest.fixture(scope="session")
def png() -> bytes:
    return encode(scene())


# Test modules are imported with --import-mode=importlib and cannot import this file, so
# its helpers travel as fixtures.


@pytest.fixture(scope="session")
def make_client(bundle, bundle_dir):
    """``with make_client(**settings) as client:`` an app on the shared bundle, ready."""
    return lambda **overrides: running_client(bundle, bundle_dir, **overrides)


@pytest.fixture(scope="session")
def encoded():
    return encode


@pytest.fixture(scope="session")
def picture():
    return scene
