"""Table 4: throughput and latency vs concurrency (1, 2, 4, 8, 16 clients), from the async
load generator (``bench.loadgen``) in another process against a real service process, each
level bounded in requests and seconds; a new prompt every request, 3 steps. Run for the
default settings and for the other way to share 2 cores (one request at a time on 2
threads), so the choice of defaults is measured, not assumed.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from .common import ROOT, service, table

CONFIGS = {
    "default (LLGD_MAX_CONCURRENCY=2, 1 thread each)": {},
    "LLGD_MAX_CONCURRENCY=1, 2 threads": {"max_concurrency": 1, "threads": 2},
}


def level(url: str, clients: int, requests: int, seconds: float, warmup: int = 10) -> dict:
    cmd = [sys.executable, "-m", "bench.loadgen", "--url", url, "--clients", str(clients), "--steps", "3"]
    subprocess.run(cmd + ["--requests", str(warmup), "--seconds", "10"], cwd=ROOT, check=True, capture_output=True)
    out = subprocess.run(cmd + ["--requests", str(requests), "--seconds", str(seconds)], cwd=ROOT, check=True,
                         capture_output=True, text=True)
    return json.loads(out.stdout)


def run(bundle: Path, levels=(1, 2, 4, 8, 16), requests: int = 400, seconds: float = 8.0, configs=None) -> dict:
    out = {"bundle": str(bundle), "requests_max": requests, "seconds_max": seconds, "configs": []}
    for name, settings in (configs or CONFIGS).items():
        with service(bundle, **settings) as server:
            rows = [level(server.url, c, requests, seconds) for c in levels]
        base = rows[0]["throughput_rps"]
        for r in rows:
            r["throughput_vs_1"] = r["throughput_rps"] / base if base else None
            r["p99_over_p50"] = r["p99"] / r["p50"] if r["p50"] else None
        out["configs"].append({"name": name, "settings": settings, "rows": rows})
    return out


def markdown(result: dict) -> str:
    parts = []
    for c in result["configs"]:
        rows = [[r["clients"], r["ok"], ", ".join(f"{k}: {v}" for k, v in sorted(r["statuses"].items())), r["throughput_rps"],
                 f"{r['throughput_vs_1']:.2f}×", r["p50"], r["p90"], r["p99"], f"{r['p99_over_p50']:.2f}"] for r in c["rows"]]
        parts.append(f"**{c['name']}**\n\n" + table(
            ["clients", "answered", "statuses", "throughput req/s", "vs 1 client", "p50 ms", "p90 ms", "p99 ms", "p99 / p50"], rows))
    return "\n\n".join(parts)


def plot(result: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(9, 3.4))
    for n, c in enumerate(result["configs"]):
        xs = [r["clients"] for r in c["rows"]]
        short = c["name"].split(" (")[0]
        line = a.plot(xs, [r["throughput_rps"] for r in c["rows"]], marker="o", label=c["name"])[0]
        b.plot(xs, [r["p50"] for r in c["rows"]], marker="o", color=line.get_color(), label=f"p50, {short}")
        b.plot(xs, [r["p99"] for r in c["rows"]], marker="x", linestyle="--", color=line.get_color(), label=f"p99, {short}")
    for ax in (a, b):
        ax.set_xscale("log", base=2)
        ax.set_xticks([1, 2, 4, 8, 16], labels=["1", "2", "4", "8", "16"])
        ax.set_xlabel("concurrent clients")
        ax.grid(True, alpha=0.3)
    a.set_ylabel("throughput (requests/s)")
    b.set_ylabel("latency (ms)")
    a.legend(fontsize=7)
    b.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
