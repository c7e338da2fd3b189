"""How fast the synthetic generator makes samples (the issue's floor: 10,000 at 224 px in
under a minute on 2 cores). Prints its figures; asserts nothing.

    .venv/bin/python bench/synthetic_speed.py --count 10000 --image-size 224 --workers 2
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from multiprocessing import get_context

from model.data import SyntheticDataset


def _render_range(args: tuple[str, int, int, int]) -> int:
    split, image_size, start, stop = args
    ds = SyntheticDataset(split, stop, image_size=image_size)
    for i in range(start, stop):
        ds[i]
    return stop - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--count", type=int, default=10_000)
    parser.add_argument("--image-size", type=int, default=224)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--split", default="train")
    args = parser.parse_args()

    chunks = max(args.workers * 8, 1)
    bounds = [round(k * args.count / chunks) for k in range(chunks + 1)]
    jobs = [(args.split, args.image_size, a, b) for a, b in zip(bounds, bounds[1:]) if b > a]
    start = time.perf_counter()
    with get_context("fork").Pool(args.workers) as pool:
        done = sum(pool.imap_unordered(_render_range, jobs))
    elapsed = time.perf_counter() - start
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cpus")
    print(f"{done} samples of {args.split} at {args.image_size}x{args.image_size} px with {args.workers} processes: "
          f"{elapsed:.1f} s, {done / elapsed:.0f} samples/s, {1000 * elapsed * args.workers / done:.2f} ms per sample per process")


if __name__ == "__main__":
    main()
