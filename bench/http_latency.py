"""Table 2: end-to-end latency over real HTTP (uvicorn on loopback, a 640x480 JPEG, one
client) at 1, 3 and 10 steps, for a prompt the service has seen and a new prompt every
request, with the median of each stage the server reports (``timing_ms``).

    .venv/bin/python -m bench.http_latency --bundle bundles/default --requests 100
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import httpx

from .common import STAGES, LeanClient, median, new_prompt, pct, precision, scene, service, table


def measure(url: str, jpeg: bytes, prompt: str, steps: int, requests: int, warmup: int, fresh: bool, start: int = 0,
            client: str = "lean") -> dict:
    """One row: ``requests`` timed POST /grasp after ``warmup``, from ``client`` "lean"
    (``common.LeanClient``) or "httpx" (httpx.Client, keep-alive, its multipart encoder)."""
    walls, stages = [], {s: [] for s in STAGES}
    post, close = _client(url, client)
    try:
        for i in range(warmup + requests):
            text = new_prompt(start + i, prompt) if fresh else prompt
            fields = {"prompt": text, "steps": str(steps), "seed": str(i)}
            t = time.perf_counter()
            answer = post(fields, jpeg)
            wall = (time.perf_counter() - t) * 1e3
            if i >= warmup:
                walls.append(wall)
                for s in STAGES:
                    stages[s].append(answer["timing_ms"][s])
    finally:
        close()
    out = {"steps": steps, "prompt": "new" if fresh else "seen", "client": client, "requests": requests,
           "p50": pct(walls, 50), "p90": pct(walls, 90), "p99": pct(walls, 99)}
    out["server_p50"] = {s: median(v) for s, v in stages.items()}
    out["outside_server_p50"] = median([w - t for w, t in zip(walls, stages["total"])])  # HTTP, client and loopback
    # the server's time outside the four stages: parsing the body, the queue, the worker hand-off, JSON
    out["server_other_p50"] = median([r[-1] - sum(r[:-1]) for r in zip(*(stages[s] for s in STAGES))])
    return out


def _client(url: str, kind: str):
    """(post(fields, jpeg) -> answer, close) for a client kind."""
    if kind == "lean":
        lean = LeanClient(url)
        return lean.grasp, lean.close
    if kind != "httpx":
        raise ValueError(f"unknown client {kind!r}; choose 'lean' or 'httpx'")
    client = httpx.Client(base_url=url, timeout=60)

    def post(fields: dict[str, str], jpeg: bytes) -> dict:
        r = client.post("/grasp", files={"image": ("scene.jpg", jpeg, "image/jpeg")}, data=fields)
        r.raise_for_status()
        return r.json()

    return post, client.close


def run(bundle: Path, requests: int = 100, warmup: int = 10, steps_list=(1, 3, 10), settings: dict | None = None,
        also: dict[str, Path] | None = None, also_steps=(3,), label: str = "float32", httpx_steps: int = 3) -> dict:
    """Rows for ``bundle`` at ``steps_list`` (and at ``httpx_steps`` with the httpx client too),
    and for each bundle of ``also`` (label -> folder) at ``also_steps``; the lean client
    unless a row says otherwise."""
    _, jpeg, prompt = scene()
    rows = []
    base = 0
    for name, folder, counts in [(label, bundle, steps_list)] + [(k, v, also_steps) for k, v in (also or {}).items()]:
        pinned = {"precision": name} if name in ("float32", "int8") else {}  # the row's label is what is served
        with service(folder, **(settings or {}) | pinned) as server:
            for steps in counts:
                for fresh in (False, True):
                    rows.append(measure(server.url, jpeg, prompt, steps, requests, warmup, fresh, start=base) | {"bundle": name})
                    base += warmup + requests
            if name == label and httpx_steps in counts:  # what a Python client built on httpx sees
                for fresh in (False, True):
                    rows.append(measure(server.url, jpeg, prompt, httpx_steps, requests, warmup, fresh, start=base,
                                        client="httpx") | {"bundle": name})
                    base += warmup + requests
    return {"bundle": str(bundle), "image": "640x480 JPEG", "jpeg_bytes": len(jpeg), "prompt": prompt,
            "settings": settings or {}, "label": label, "rows": rows}


def markdown(result: dict) -> str:
    header = (["bundle", "client", "steps", "prompt", "p50 ms", "p90 ms", "p99 ms"] + [f"{s} p50" for s in STAGES]
              + ["server other p50", "outside server p50"])
    rows = [[r.get("bundle", "float32"), r.get("client", "httpx"), r["steps"], r["prompt"], r["p50"], r["p90"], r["p99"]] + [r["server_p50"][s] for s in STAGES]
            + [r["server_other_p50"], r["outside_server_p50"]] for r in result["rows"]]
    return table(header, rows)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--bundle", type=Path, default=Path("bundles/default"))
    parser.add_argument("--requests", type=int, default=100, help="timed requests per row")
    parser.add_argument("--warmup", type=int, default=10)
    parser.add_argument("--steps", default="1,3,10")
    args = parser.parse_args()
    result = run(args.bundle, args.requests, args.warmup, tuple(int(s) for s in args.steps.split(",")),
                 label=precision(args.bundle))
    print(f"bundle {args.bundle}; {result['image']} ({result['jpeg_bytes']} bytes), one client, "
          f"{args.requests} requests per row; 'new' = a prompt the service has not seen, every request")
    print(markdown(result))


if __name__ == "__main__":
    main()
