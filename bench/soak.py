"""Soak: a steady load on one real service process for minutes, printing p99 latency and
resident memory per window, to see that both stay flat (no leak, no slow drift). Outside
the tests and CI (it takes 5 minutes by default).

    .venv/bin/python -m bench.soak                   # make soak: 5 minutes on bundles/default
    .venv/bin/python -m bench.soak --minutes 1       # shorter

The load is what a fleet of robots sends: ``--clients`` concurrent clients, each posting
the 640x480 test JPEG back to back; most prompts are from a fixed set of 20 (the text
cache serves them), one in ten is new (the cache fills to its bound, then evicts), and one
in a hundred requests is junk (a 400), so the error path runs too. The new prompts make the
text cache grow until it holds ``LLGD_TEXT_CACHE_SIZE`` entries (by design: bounded, then
flat; at the default 1024 entries of ~18 KB that is ~1 MiB a minute here for 15 minutes);
``--set text_cache_size=32`` reaches the bound at once and shows the rest flat. RSS is the server's
VmRSS from /proc. "Flat" means: after the first window (warm-up), RSS grew by less than
``--rss-tolerance`` MiB and the last window's p99 is within ``--p99-tolerance`` x the
second window's.
"""

from __future__ import annotations

import argparse
import asyncio
import itertools
import time
from collections import Counter
from pathlib import Path

import httpx
import numpy as np

from .common import machine, pct, rss_mib, save, scene, service, training_jobs

PROMPTS = [f"grasp the {colour} {thing}" for colour in ("red", "blue", "green", "yellow")
           for thing in ("mug", "cup", "bowl", "box", "bottle")]


async def soak(url: str, pid: int, jpeg: bytes, minutes: float, clients: int, window_s: float,
               steps: int) -> list[dict]:
    counter = itertools.count()
    latencies: list[float] = []
    statuses: Counter = Counter()
    end = time.monotonic() + minutes * 60

    async def client_loop(client: httpx.AsyncClient) -> None:
        while time.monotonic() < end:
            i = next(counter)
            prompt = f"{PROMPTS[i % len(PROMPTS)]} ({i})" if i % 10 == 9 else PROMPTS[i % len(PROMPTS)]
            image = b"not an image" if i % 100 == 57 else jpeg
            t = time.perf_counter()
            try:
                r = await client.post("/grasp", files={"image": ("scene.jpg", image, "image/jpeg")},
                                      data={"prompt": prompt, "steps": str(steps), "seed": str(i)})
                statuses[r.status_code] += 1
                if r.status_code == 200:
                    latencies.append((time.perf_counter() - t) * 1e3)
            except httpx.TransportError as exc:
                statuses[type(exc).__name__] += 1

    windows: list[dict] = []
    started = time.monotonic()

    async def reporter() -> None:
        while time.monotonic() < end:
            await asyncio.sleep(min(window_s, max(0.0, end - time.monotonic())))
            window = list(latencies)
            latencies.clear()
            counts = dict(statuses)
            statuses.clear()
            row = {"t_s": round(time.monotonic() - started, 1), "requests": sum(counts.values()), "statuses": counts,
                   "p50_ms": pct(window, 50) if window else None, "p99_ms": pct(window, 99) if window else None,
                   "rss_mib": round(rss_mib(pid), 1)}
            windows.append(row)
            p50 = f"{row['p50_ms']:7.1f}" if window else "      -"
            p99 = f"{row['p99_ms']:7.1f}" if window else "      -"
            print(f"{row['t_s']:7.1f} s  {row['requests']:6d} req  p50 {p50} ms  p99 {p99} ms  "
                  f"RSS {row['rss_mib']:7.1f} MiB  {counts}", flush=True)

    limits = httpx.Limits(max_connections=clients)
    async with httpx.AsyncClient(base_url=url, timeout=60, limits=limits) as client:
        await asyncio.gather(reporter(), *[client_loop(client) for _ in range(clients)])
    return windows


def verdict(windows: list[dict], rss_tolerance: float, p99_tolerance: float) -> dict:
    steady = [w for w in windows[1:] if w["p99_ms"] is not None]  # the first window is the warm-up
    if len(steady) < 2:
        return {"flat": None, "why": "too short: need at least 3 windows"}
    rss = np.array([w["rss_mib"] for w in steady])
    t_min = np.array([w["t_s"] for w in steady]) / 60
    slope = float(np.polyfit(t_min, rss, 1)[0])  # MiB per minute
    growth = float(rss[-1] - rss[0])
    p99_ratio = steady[-1]["p99_ms"] / steady[0]["p99_ms"]
    flat = growth < rss_tolerance and p99_ratio < p99_tolerance
    return {"flat": flat, "rss_first_mib": float(rss[0]), "rss_last_mib": float(rss[-1]), "rss_growth_mib": growth,
            "rss_slope_mib_per_min": slope, "p99_first_ms": steady[0]["p99_ms"], "p99_last_ms": steady[-1]["p99_ms"],
            "p99_ratio": p99_ratio}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--bundle", type=Path, default=Path("bundles/default"))
    parser.add_argument("--minutes", type=float, default=5.0)
    parser.add_argument("--clients", type=int, default=4,
                        help="concurrent clients (the default limits: 2 computing, 16 waiting)")
    parser.add_argument("--window", type=float, default=15.0, help="seconds per printed window")
    parser.add_argument("--steps", type=int, default=3)
    parser.add_argument("--rss-tolerance", type=float, default=32.0,
                        help="MiB of RSS growth after warm-up still called flat")
    parser.add_argument("--p99-tolerance", type=float, default=1.5, help="last/first p99 ratio still called flat")
    parser.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                        help="a service setting, e.g. --set text_cache_size=64 (LLGD_TEXT_CACHE_SIZE)")
    args = parser.parse_args()
    settings = dict(item.split("=", 1) for item in args.set)

    _, jpeg, _ = scene()
    busy = training_jobs()
    print(f"soak: {args.minutes} min, {args.clients} clients, 640x480 JPEG, {args.steps} steps, bundle {args.bundle}"
          + (f", settings {settings}" if settings else "")
          + (f"; NOTE {len(busy)} training job(s) share the CPU" if busy else ""))
    with service(args.bundle, **settings) as server:
        windows = asyncio.run(soak(server.url, server.process.pid, jpeg, args.minutes, args.clients, args.window,
                                   args.steps))
    result = verdict(windows, args.rss_tolerance, args.p99_tolerance)
    total = Counter()
    for w in windows:
        total.update(w["statuses"])
    print(f"total {sum(total.values())} requests: {dict(total)}")
    if result["flat"] is None:
        print(result["why"])
    else:
        print(f"RSS {result['rss_first_mib']:.1f} -> {result['rss_last_mib']:.1f} MiB after warm-up "
              f"({result['rss_growth_mib']:+.1f} MiB, slope {result['rss_slope_mib_per_min']:+.2f} MiB/min); "
              f"p99 {result['p99_first_ms']:.1f} -> {result['p99_last_ms']:.1f} ms (x{result['p99_ratio']:.2f}); "
              f"flat: {'yes' if result['flat'] else 'NO'} (tolerances {args.rss_tolerance} MiB, x{args.p99_tolerance})")
    path = save("soak", {"machine": machine(), "training_jobs": len(busy),
                         "settings": vars(args) | {"bundle": str(args.bundle)},
                         "windows": windows, "totals": dict(total), "verdict": result})
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
