"""End-to-end latency over real HTTP: a uvicorn process on loopback, a 640x480 JPEG, one
client, at 1, 3 and 10 steps. Prints p50 / p90 / p99 of the client's wall time and the
median of each stage the server reports (``timing_ms``). Asserts nothing.

    .venv/bin/python bench/http_latency.py --bundle bundles/default --requests 100
"""

from __future__ import annotations

import argparse
import os
import platform
import socket
import statistics
import subprocess
import sys
import time
from pathlib import Path

import cv2
import httpx
import numpy as np

STAGES = ("decode", "preprocess", "encode", "denoise", "total")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def scene_jpeg(index: int) -> tuple[bytes, str]:
    """A synthetic test scene stretched to 640x480, as JPEG, and its prompt."""
    from model.data.synthetic import SyntheticDataset

    s = SyntheticDataset("test_unseen", index + 1)[index]
    image = cv2.resize(s.image, (640, 480), interpolation=cv2.INTER_LINEAR)
    ok, jpeg = cv2.imencode(".jpg", cv2.cvtColor(image, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 90])
    assert ok
    return jpeg.tobytes(), s.prompt


def percentile(values: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(values), q))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--bundle", type=Path, default=Path("bundles/default"))
    parser.add_argument("--requests", type=int, default=100, help="timed requests per step count")
    parser.add_argument("--warmup", type=int, default=10)
    parser.add_argument("--steps", default="1,3,10")
    args = parser.parse_args()

    port = free_port()
    env = os.environ | {"LLGD_BUNDLE_DIR": str(args.bundle), "LLGD_PORT": str(port), "LLGD_LOG_LEVEL": "warning"}
    server = subprocess.Popen([sys.executable, "-m", "service"], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    url = f"http://127.0.0.1:{port}"
    try:
        with httpx.Client(base_url=url, timeout=30) as client:
            deadline = time.monotonic() + 120
            while True:
                try:
                    if client.get("/readyz").status_code == 200:
                        break
                except httpx.TransportError:
                    pass
                if time.monotonic() > deadline or server.poll() is not None:
                    raise SystemExit(f"the service did not become ready: {server.stderr.read().decode()[-2000:]}")
                time.sleep(0.2)
            jpeg, prompt = scene_jpeg(4)
            print(f"machine: {platform.machine()}, {os.cpu_count()} cpus; bundle {args.bundle}; 640x480 JPEG "
                  f"({len(jpeg)} bytes), prompt {prompt!r}, one client, {args.requests} requests per row")
            print("| steps | p50 ms | p90 ms | p99 ms | " + " | ".join(f"server {s} p50" for s in STAGES) + " |")
            print("| --- " * (4 + len(STAGES)) + "|")
            for steps in (int(s) for s in args.steps.split(",")):
                fields = {"prompt": prompt, "steps": str(steps), "seed": "1"}
                walls, stages = [], {s: [] for s in STAGES}
                for i in range(args.warmup + args.requests):
                    start = time.perf_counter()
                    r = client.post("/grasp", files={"image": ("scene.jpg", jpeg, "image/jpeg")}, data=fields)
                    wall = 1000 * (time.perf_counter() - start)
                    r.raise_for_status()
                    if i >= args.warmup:
                        walls.append(wall)
                        for s in STAGES:
                            stages[s].append(r.json()["timing_ms"][s])
                cells = [f"{percentile(walls, q):.1f}" for q in (50, 90, 99)]
                cells += [f"{statistics.median(stages[s]):.2f}" for s in STAGES]
                print(f"| {steps} | " + " | ".join(cells) + " |")
    finally:
        server.terminate()
        server.wait(30)


if __name__ == "__main__":
    main()
