"""Table 1: accuracy vs steps vs latency, the counterpart of the paper's Table II.

Success on test_seen, test_unseen and their harmonic mean H comes from the model's
evaluation (``make evaluate`` writes models/default/evaluation.json; re-running it takes
many minutes on 2 cores). The latency is measured here, per request, in process through the
service's engine (decode a 640x480 JPEG, preprocess, encode with a new prompt each request,
K hypotheses sampled and merged): the consistency sampler at 1, 3 and 10 steps and the
teacher ODE at 10, 100 and 1000 steps.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

from .common import median, new_prompt, pct, scene, table

ROWS = [("consistency", 1), ("consistency", 3), ("consistency", 10), ("ode", 10), ("ode", 100), ("ode", 1000)]


def run(bundle: Path, evaluation: Path, requests: int = 30, threads: int = 1, hypotheses: int = 16) -> dict:
    from service.engine import Engine
    from service.runtime import Bundle

    summary = {(r["sampler"], r["steps"]): r for r in json.loads(evaluation.read_text())["summary"]}
    engine = Engine(Bundle(bundle, threads=threads), hypotheses, 0.0, 25_000_000)
    _, jpeg, prompt = scene()
    engine.warm_up(3)
    rows, n = [], 0
    for sampler, steps in ROWS:
        count = max(3, requests // 10) if steps >= 1000 else requests
        walls = []
        for i in range(count + 2):
            n += 1
            t = time.perf_counter()
            engine.run(jpeg, new_prompt(n, prompt), steps, 1, i, sampler)
            if i >= 2:  # two warm-up requests per row
                walls.append((time.perf_counter() - t) * 1e3)
        acc = summary.get((sampler, steps), {})
        rows.append({"sampler": sampler, "steps": steps, "seen": acc.get("seen"), "unseen": acc.get("unseen"), "H": acc.get("H"),
                     "latency_p50_ms": median(walls), "latency_p90_ms": pct(walls, 90), "requests": count})
    return {"bundle": str(bundle), "evaluation": str(evaluation), "threads": threads, "hypotheses": hypotheses,
            "evaluation_checkpoint": json.loads(evaluation.read_text()).get("checkpoint"), "rows": rows}


def markdown(result: dict) -> str:
    def share(v):
        return "–" if v is None else f"{100 * v:.1f}"

    rows = [[r["sampler"], r["steps"], share(r["seen"]), share(r["unseen"]), share(r["H"]), r["latency_p50_ms"], r["latency_p90_ms"]]
            for r in result["rows"]]
    return table(["sampler", "steps", "seen %", "unseen %", "H %", "latency p50 ms", "latency p90 ms"], rows)


def plot(result: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.6))
    for sampler, marker in (("consistency", "o"), ("ode", "s")):
        rs = [r for r in result["rows"] if r["sampler"] == sampler and r["H"] is not None]
        ax.plot([r["latency_p50_ms"] for r in rs], [100 * r["H"] for r in rs], marker=marker, label=sampler)
        for r in rs:
            ax.annotate(f"{r['steps']}", (r["latency_p50_ms"], 100 * r["H"]), textcoords="offset points", xytext=(4, 4), fontsize=8)
    ax.set_xscale("log")
    ax.set_xlabel("latency per request, p50 (ms, log scale)")
    ax.set_ylabel("success H (%)")
    ax.set_title("Accuracy vs latency (labels: steps)")
    ax.grid(True, alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
