"""float32 against int8 of one bundle over HTTP on this CPU, in interleaved rounds, and what
``LLGD_PRECISION=auto`` picks here (docs/export.md, "Which precision is served").

    .venv/bin/python -m bench.precision --bundle bundles/default --rounds 5 --requests 60

Two services run side by side on the same bundle, one with LLGD_PRECISION=float32 and one
with int8 (forced: no start-up check); each round times ``requests`` POST /grasp (640x480
JPEG, 3 steps, one lean keep-alive client) on each in turn, for a seen and a new prompt, so
that drift of a shared CPU falls on both alike. Prints each round's p50 and, per
precision and prompt, the median and range of the rounds' p50s.
"""

from __future__ import annotations

import argparse
import json
from contextlib import ExitStack
from pathlib import Path

import httpx

from .common import machine, median, scene, service
from .http_latency import measure


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--bundle", type=Path, default=Path("bundles/default"))
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--requests", type=int, default=60, help="timed requests per row and round")
    parser.add_argument("--warmup", type=int, default=10)
    parser.add_argument("--steps", type=int, default=3)
    args = parser.parse_args()
    _, jpeg, prompt = scene()
    precisions = ("float32", "int8")
    rounds: list[dict] = []
    with ExitStack() as stack:
        auto = stack.enter_context(service(args.bundle, precision="auto"))
        picked = httpx.get(auto.url + "/v1/model", timeout=10).json()["precision"]
        auto.process.terminate()  # only its choice is needed: free the cores for the timed two
        servers = {p: stack.enter_context(service(args.bundle, precision=p)) for p in precisions}
        start = 0
        for r in range(args.rounds):
            row = {}
            for p in (precisions if r % 2 == 0 else precisions[::-1]):  # alternate who goes first
                for fresh in (False, True):
                    m = measure(servers[p].url, jpeg, prompt, args.steps, args.requests, args.warmup, fresh, start=start)
                    start += args.warmup + args.requests
                    row[f"{p} {'new' if fresh else 'seen'}"] = round(m["p50"], 2)
            rounds.append(row)
            print(json.dumps({"round": r + 1, **row}), flush=True)
    summary = {k: {"median": round(median([x[k] for x in rounds]), 2), "min": min(x[k] for x in rounds),
                   "max": max(x[k] for x in rounds)} for k in rounds[0]}
    print(json.dumps({"machine": machine(), "auto_picks": picked, "steps": args.steps, "requests_per_round": args.requests,
                      "rounds": args.rounds, "p50_ms": summary}, indent=2))


if __name__ == "__main__":
    main()
