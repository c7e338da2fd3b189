"""The training stream's batch sampler at full size: one batch of draws from a million
samples, each weighted by its named part (``model.stream.WeightedDraws``), against numpy's
``rng.choice(N, n, p=)``, which rebuilds the distribution every call. The indices are
simulated (the sampler sees only the weights: the pack's reads are bench.shards_scale's).

    .venv/bin/python -m bench.draws_scale [--samples 1000000] [--batch 64]

Prints the median time of a batch's draws and of making the sampler once, and writes
bench/results/draws_scale.json.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from model.stream import WeightedDraws

from .common import cpu_model, median, save

REPEATS = 50


def _median_ms(fn, repeats: int = REPEATS) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return 1e3 * median(times)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--samples", type=int, default=1_000_000)
    parser.add_argument("--batch", type=int, default=64)
    args = parser.parse_args(argv)
    # part weights as the stream makes them: frequency(part)^-0.3 over 40 parts of skewed shares
    parts = np.random.default_rng(0).zipf(1.5, args.samples) % 40
    freq = np.bincount(parts, minlength=40) / args.samples
    weights = np.where(freq[parts] > 0, freq[parts], 1.0) ** -0.3
    p = weights / weights.sum()
    rng = np.random.default_rng(1)
    draws = WeightedDraws(p)
    result = {
        "cpu": cpu_model(), "samples": args.samples, "batch": args.batch,
        "choice_ms": _median_ms(lambda: rng.choice(args.samples, args.batch, p=p)),
        "weighted_draws_ms": _median_ms(lambda: draws(rng, args.batch)),
        "weighted_draws_setup_ms": _median_ms(lambda: WeightedDraws(p), 5),
    }
    save("draws_scale", result)
    print(f"{args.samples:,} samples, batch {args.batch}, {result['cpu']}: rng.choice {result['choice_ms']:.3f} ms a batch, "
          f"WeightedDraws {result['weighted_draws_ms']:.4f} ms a batch ({result['weighted_draws_setup_ms']:.1f} ms once "
          "to make)")


if __name__ == "__main__":
    main()
