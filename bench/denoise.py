"""The denoise stage alone, in process: K hypotheses sampled with the consistency network
(one ONNX Runtime call per step for all K), turned into rectangles in the 640x480 image and
merged. Its cost per step is the slope of a least-squares line through 1, 3 and 10 steps
of the sampling alone (noise, network calls, rectangles; the merge runs once a request, not
once a step); the merge is timed on its own, against the pair-by-pair merge it replaced
(kept here, and only here, for that ratio).
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from .common import median, scene, table


def pairwise_merge(grasps, num_grasps):
    """The merge rule written out with one scalar test per pair (what merge ran before it ran
    on arrays): the reference the vectorised merge is tested against."""
    from core.grasp import iou, is_success

    clusters: list[list[int]] = []
    for i, g in enumerate(grasps):
        for c in clusters:
            if is_success(g, [grasps[c[0]]]):
                c.append(i)
                break
        else:
            clusters.append([i])
    clusters.sort(key=len, reverse=True)
    out = []
    for c in clusters[:num_grasps]:
        # each pair's IoU in one order (later, earlier), as merge computes it, so ties stay ties
        pair = lambda i, j: (grasps[max(i, j)], grasps[min(i, j)])  # noqa: E731
        votes = [sum(iou(*pair(i, j)) for j in c if j != i and is_success(pair(i, j)[0], [pair(i, j)[1]])) for i in c]
        out.append((grasps[c[votes.index(max(votes))]], len(c) / len(grasps), len(c)))
    return out


def run(bundle_dir: Path, hypotheses=(1, 16, 64), steps_list=(1, 3, 10), repeats: int = 30) -> dict:
    from service.engine import Engine
    from core.grasp import grasps_of
    from core.merge import merge, merge_rects
    from service.runtime import Bundle

    image, _, prompt = scene()
    bundle = Bundle(bundle_dir, threads=1)
    condition = bundle.encode([image], [prompt])
    size = (image.shape[1], image.shape[0])
    rows, merges = [], []
    for k in hypotheses:
        engine = Engine(bundle, k, 0.0, 25_000_000, 0)
        per_steps = {}
        for steps in steps_list:
            times, sample_times = [], []
            for i in range(repeats + 3):
                t = time.perf_counter()
                rects = engine.hypotheses_in_image(condition, "consistency", steps, i, size)
                t1 = time.perf_counter()
                merge_rects(rects, 1)
                if i >= 3:
                    times.append((time.perf_counter() - t) * 1e3)
                    sample_times.append((t1 - t) * 1e3)
            per_steps[steps] = {"denoise_ms": median(times), "sample_ms": median(sample_times)}
        xs = np.array(steps_list, float)
        # per step: the slope of the sampling alone (the merge is once per request, and its
        # cost depends on how the K answers cluster, which differs between step counts)
        slope = float(np.polyfit(xs, [per_steps[s]["sample_ms"] for s in steps_list], 1)[0])
        rows.append({"hypotheses": k, "by_steps": {str(s): v for s, v in per_steps.items()}, "per_step_ms": slope})
        grasps = grasps_of(engine.hypotheses_in_image(condition, "consistency", 3, 0, size))
        old = [_time(lambda: pairwise_merge(grasps, 1)) for _ in range(max(3, repeats // (1 + k // 8)))]
        new = [_time(lambda: merge(grasps, 1)) for _ in range(repeats)]
        same = pairwise_merge(grasps, 64) == [(r.grasp, r.score, r.members) for r in merge(grasps, 64)]
        merges.append({"hypotheses": k, "pairwise_ms": median(old), "arrays_ms": median(new), "ratio": median(old) / median(new),
                       "same_answer": same})
    return {"bundle": str(bundle_dir), "threads": 1, "rows": rows, "merge": merges}


def _time(fn) -> float:
    t = time.perf_counter()
    fn()
    return (time.perf_counter() - t) * 1e3


def markdown(result: dict) -> str:
    steps = list(result["rows"][0]["by_steps"])
    a = table(["K hypotheses"] + [f"denoise ms, {s} step{'s' if s != '1' else ''}" for s in steps]
              + [f"sampling alone ms, {s} step{'s' if s != '1' else ''}" for s in steps] + ["per step ms (slope of sampling)"],
              [[r["hypotheses"]] + [r["by_steps"][s]["denoise_ms"] for s in steps] + [r["by_steps"][s]["sample_ms"] for s in steps]
               + [f"{r['per_step_ms']:.3f}"] for r in result["rows"]])
    b = table(["K hypotheses", "merge, pair by pair (before) ms", "merge on arrays (now) ms", "speed-up", "same answer"],
              [[m["hypotheses"], f"{m['pairwise_ms']:.3f}", f"{m['arrays_ms']:.3f}", f"{m['ratio']:.0f}×", "yes" if m["same_answer"] else "NO"]
               for m in result["merge"]])
    return a + "\n\n" + b
