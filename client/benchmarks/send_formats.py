"""How much each way of sending a numpy array costs the client, end to end over HTTP.

    make serve &    # or any running service
    .venv/bin/python client/benchmarks/send_formats.py --url http://127.0.0.1:8000

Sends a 640x480 synthetic test_unseen scene (RGB array) as BMP (the default for small
8-bit arrays), as PNG at level 1 (what larger arrays get), and as JPEG 90, interleaved
request by request so that all three share the machine's load; prints the client's wall
time and the server's own total (its `timing_ms.total`), p50 over the requests. Run from
the repository root (it reads the synthetic dataset of the project's `model` package).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parents[2]))  # the checkout, for model.data.synthetic

import cv2  # noqa: E402

from llgd_client import GraspClient, _images  # noqa: E402
from model.data.synthetic import SyntheticDataset  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--url", default="http://127.0.0.1:8000")
    parser.add_argument("--requests", type=int, default=40)
    args = parser.parse_args()
    sample = SyntheticDataset("test_unseen", 20, image_size=480)[0]
    image = cv2.resize(sample.image, (640, 480))
    # name -> (client options, BMP size limit while sending: 0 forces PNG)
    ways = {"bmp (default)": ({}, _images.BMP_MAX_BYTES), "png level 1": ({}, 0),
            "jpeg 90": ({"jpeg_quality": 90}, _images.BMP_MAX_BYTES)}
    clients = {name: GraspClient(args.url, **options) for name, (options, _) in ways.items()}
    wall: dict[str, list[float]] = {name: [] for name in ways}
    server: dict[str, list[float]] = {name: [] for name in ways}
    for i in range(args.requests + 1):
        for name, (_, bmp_max) in ways.items():
            _images.BMP_MAX_BYTES = bmp_max
            start = time.perf_counter()
            result = clients[name].grasp(image, sample.prompt, seed=i)
            if i:  # the first round warms up
                wall[name].append((time.perf_counter() - start) * 1e3)
                server[name].append(result.timing_ms["total"])
    for name in ways:
        print(f"{name:14s} client p50 {statistics.median(wall[name]):6.1f} ms   "
              f"server total p50 {statistics.median(server[name]):6.1f} ms   ({args.requests} requests)")


if __name__ == "__main__":
    main()
