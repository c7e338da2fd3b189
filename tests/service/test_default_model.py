"""The committed default model, exported as `make bundle` exports it and served by a real
uvicorn process: its answers over HTTP are good grasps on synthetic test scenes."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import cv2
import httpx
import pytest

from core.grasp import Grasp, is_success
from model.data.synthetic import SyntheticDataset

ROOT = Path(__file__).parents[2]
CHECKPOINT = ROOT / "models" / "default" / "model.pt"
SAMPLES = 12


@pytest.fixture(scope="module")
def default_bundle(tmp_path_factory) -> Path:
    from export.__main__ import main as export_main

    out = tmp_path_factory.mktemp("default") / "bundle"
    assert export_main(["--checkpoint", str(CHECKPOINT), "--out", str(out), "--parity-samples", "20"]) == 0
    return out


@pytest.fixture(scope="module")
def server(default_bundle):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    # float32 pinned: the success bar below is float32's (auto serves int8 on a VNNI or AMX CPU)
    env = os.environ | {"LLGD_BUNDLE_DIR": str(default_bundle), "LLGD_PORT": str(port), "LLGD_PRECISION": "float32"}
    proc = subprocess.Popen([sys.executable, "-m", "service"], cwd=ROOT, env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        try:
            if httpx.get(url + "/readyz").status_code == 200:
                break
        except httpx.TransportError:
            pass
        assert proc.poll() is None, "the service exited"
        time.sleep(0.2)
    yield url
    proc.terminate()
    proc.wait(30)


def test_default_model_answers_with_good_grasps(server):
    samples = [s for s in SyntheticDataset("test_unseen", 20) if s.present][:SAMPLES]
    hits = 0
    with httpx.Client(base_url=server, timeout=30) as client:
        for s in samples:
            ok, png = cv2.imencode(".png", cv2.cvtColor(s.image, cv2.COLOR_RGB2BGR))
            r = client.post("/grasp", files={"image": ("scene.png", png.tobytes(), "image/png")},
                            data={"prompt": s.prompt, "seed": "3"})
            assert r.status_code == 200, r.text
            body = r.json()
            assert body["found"] and body["model"]["name"] == "llgd-synthetic"
            g = body["grasps"][0]
            hits += is_success(Grasp(g["x"], g["y"], g["width"], g["height"], g["angle"]), s.grasps)
    # The model scores about 0.7 on test_unseen; seeds are fixed, so this is deterministic.
    assert hits >= SAMPLES // 2, f"{hits} of {SAMPLES} successes"


def test_default_model_says_not_found_for_an_absent_target(server):
    s = next(s for s in SyntheticDataset("test_seen", 60) if not s.present)
    ok, png = cv2.imencode(".png", cv2.cvtColor(s.image, cv2.COLOR_RGB2BGR))
    with httpx.Client(base_url=server, timeout=30) as client:
        body = client.post("/grasp", files={"image": ("scene.png", png.tobytes(), "image/png")},
                           data={"prompt": s.prompt}).json()
    assert body["found"] is False and body["grasps"] == [] and body["presence"] < 0.5, (s.prompt, body["presence"])
