"""An HTTP load generator: ``clients`` concurrent async httpx clients, each sending its next
request as soon as its last one is answered, until ``requests`` are done or ``seconds``
have passed (bounded both ways). Runs in its own process; prints one JSON object.

    .venv/bin/python -m bench.loadgen --url http://127.0.0.1:8000 --clients 8 --requests 400 --seconds 10
"""

from __future__ import annotations

import argparse
import asyncio
import json
import time

import httpx

from .common import new_prompt, pct, scene


async def main_async(url: str, clients: int, requests: int, seconds: float, steps: int, fresh: bool) -> dict:
    _, jpeg, prompt = scene()
    latencies: list[float] = []
    statuses: dict[str, int] = {}
    counter = iter(range(10**9))
    deadline = time.perf_counter() + seconds
    limits = httpx.Limits(max_connections=clients, max_keepalive_connections=clients)

    async def client_loop(client: httpx.AsyncClient) -> None:
        while time.perf_counter() < deadline:
            i = next(counter)
            if i >= requests:
                return
            fields = {"prompt": new_prompt(i, prompt) if fresh else prompt, "steps": str(steps), "seed": str(i)}
            t = time.perf_counter()
            try:
                r = await client.post("/grasp", files={"image": ("scene.jpg", jpeg, "image/jpeg")}, data=fields)
                code = str(r.status_code)
            except httpx.HTTPError as exc:
                code = type(exc).__name__
            statuses[code] = statuses.get(code, 0) + 1
            if code == "200":
                latencies.append((time.perf_counter() - t) * 1e3)

    async with httpx.AsyncClient(base_url=url, timeout=60, limits=limits) as client:
        start = time.perf_counter()
        await asyncio.gather(*(client_loop(client) for _ in range(clients)))
        elapsed = time.perf_counter() - start
    ok = len(latencies)
    return {"clients": clients, "requests": sum(statuses.values()), "ok": ok, "statuses": statuses, "seconds": elapsed,
            "throughput_rps": ok / elapsed, "p50": pct(latencies, 50) if ok else None, "p90": pct(latencies, 90) if ok else None,
            "p99": pct(latencies, 99) if ok else None, "steps": steps, "prompt": "new" if fresh else "seen"}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--url", required=True)
    parser.add_argument("--clients", type=int, default=1)
    parser.add_argument("--requests", type=int, default=200, help="at most this many requests")
    parser.add_argument("--seconds", type=float, default=10.0, help="and for at most this long")
    parser.add_argument("--steps", type=int, default=3)
    parser.add_argument("--seen", action="store_true", help="the same prompt every request (else a new one each)")
    args = parser.parse_args()
    print(json.dumps(asyncio.run(main_async(args.url, args.clients, args.requests, args.seconds, args.steps, not args.seen))))


if __name__ == "__main__":
    main()
