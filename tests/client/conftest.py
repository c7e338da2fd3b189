"""Fixtures of the client tests: the committed default model exported as `make bundle`
exports it, served by real uvicorn processes (one open, one with an API key), and a
synthetic test_unseen scene to send.

The bundle is exported once per session (about 20 s). ``LLGD_TEST_DEFAULT_BUNDLE=/folder``
reuses one exported before, to iterate faster; it is exported there when missing.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import cv2
import httpx
import pytest

ROOT = Path(__file__).parents[2]
CHECKPOINT = ROOT / "models" / "default" / "model.pt"
API_KEY = "test-key-0123456789"


def export_default(out: Path) -> Path:
    from export.__main__ import main as export_main

    assert export_main(["--checkpoint", str(CHECKPOINT), "--out", str(out), "--parity-samples", "8"]) == 0
    return out


@pytest.fixture(scope="session")
def default_bundle(tmp_path_factory) -> Path:
    reuse = os.environ.get("LLGD_TEST_DEFAULT_BUNDLE")
    if reuse:
        path = Path(reuse)
        return path if (path / "manifest.json").is_file() else export_default(path)
    return export_default(tmp_path_factory.mktemp("client") / "bundle")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextmanager
def serve(bundle: Path, **env: str) -> Iterator[str]:
    """``python -m service`` on ``bundle`` at a free loopback port, until ready -> its URL."""
    port = free_port()
    # float32 pinned: a reused LLGD_TEST_DEFAULT_BUNDLE from `make bundle` holds int8 too, and
    # the docs' pictures and answers are float32's
    environ = os.environ | {"LLGD_BUNDLE_DIR": str(bundle), "LLGD_PORT": str(port), "LLGD_LOG_LEVEL": "WARNING",
                            "LLGD_PRECISION": "float32"} | env
    proc = subprocess.Popen([sys.executable, "-m", "service"], cwd=ROOT, env=environ,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 180
        while True:
            assert proc.poll() is None, f"the service exited with {proc.returncode}"
            try:
                ready = httpx.get(url + "/readyz", timeout=5)
                if ready.status_code == 200:
                    break
                assert "could not be loaded" not in ready.text, ready.text  # a stale LLGD_TEST_DEFAULT_BUNDLE?
            except httpx.TransportError:
                pass
            assert time.monotonic() < deadline, "the service was not ready after 180 s"
            time.sleep(0.2)
        yield url
    finally:
        proc.terminate()
        proc.wait(30)


@pytest.fixture(scope="session")
def server(default_bundle) -> Iterator[str]:
    with serve(default_bundle) as url:
        yield url


@pytest.fixture(scope="session")
def keyed_server(default_bundle) -> Iterator[str]:
    with serve(default_bundle, LLGD_API_KEY=API_KEY) as url:
        yield url


@pytest.fixture(scope="session")
def api_key() -> str:
    return API_KEY


@dataclass(frozen=True)
class Scene:
    image: object  # (H, W, 3) uint8 RGB
    prompt: str
    path: Path  # the same image as a PNG file
    grasps: list  # ground truth, core.grasp.Grasp


@pytest.fixture(scope="session")
def scene(tmp_path_factory) -> Scene:
    """A test_unseen scene whose target is present, and its PNG on disk."""
    from model.data.synthetic import SyntheticDataset

    s = next(s for s in SyntheticDataset("test_unseen", 20) if s.present)
    path = tmp_path_factory.mktemp("scene") / "scene.png"
    assert cv2.imwrite(str(path), cv2.cvtColor(s.image, cv2.COLOR_RGB2BGR))
    return Scene(s.image, s.prompt, path, list(s.grasps))
