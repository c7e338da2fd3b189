"""Evaluate a trained LLGD model on the fixed synthetic test splits.

    python -m model.evaluate --checkpoint runs/default/model.pt --json eval.json \
        [--regression runs/regression/model.pt] [--samples 1000]

Writes ``{"rows": [...], "by_part": [...], "by_kind": [...], "presence": [...]}``:

- ``rows``: ``{"sampler", "steps", "split", "success", "n", "latency_ms"}``, the consistency
  sampler at 1, 3, 10 steps, the teacher PF-ODE at 10, 100, 1000, the regression baseline
  (when given), and ``consistency-swapped`` at 3 steps: each prompt replaced by one that
  names another object of the same scene, scored against the ORIGINAL target (one-object
  scenes left out), so a model that ignores the prompt scores high there; and
  ``consistency-merged`` at 3 steps: the service's answer, the best-ranked grasp of
  ``core.merge.DEFAULT_HYPOTHESES`` draws merged (the other consistency rows score one draw);
- ``by_part`` / ``by_kind``: consistency at 3 steps by the part the prompt names
  (``whole`` for none) and, on test_unseen, by what the sample holds out;
- ``presence``: accuracy (at probability 0.5) and AUROC of the absent-target decision.

Success is Grasp-Anything's (``core.grasp.is_success``), one grasp per sample, on samples
whose target is present; absent-target prompts are scored apart, in ``presence``. The
same seed gives every sampler the same noise. ``latency_ms`` is the model's time per sample
at batch 1 in torch (text encoder, condition, sampler), the median over 20 samples.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np

from core.grasp import is_success
from core.merge import DEFAULT_HYPOTHESES
from core.metrics import auroc, harmonic_mean, success_rate

from .data.synthetic import SyntheticDataset
from .predict import Predictor
from .text import TextFeatures
from .train import load_weights

SPLITS = ("test_seen", "test_unseen")
CONSISTENCY_STEPS = (1, 3, 10)
ODE_STEPS = (10, 100, 1000)
LATENCY_SAMPLES = 20


def _successes(predictor: Predictor, samples, sampler: str, steps, seed: int, condition=None) -> list[bool]:
    preds = predictor.predict(samples, sampler, steps, seed, condition=condition)
    return [is_success(p, s.grasps) for p, s in zip(preds, samples)]


def latency_ms(predictor: Predictor, samples, sampler: str, steps, merged: bool = False) -> float:
    """Median time of one sample at batch 1: prompt features, condition, sampling (and with
    ``merged``, the service's K draws and their merge)."""
    times = []
    for s in samples[:LATENCY_SAMPLES]:
        predictor.text._cache.pop(s.prompt, None)  # the text encoder runs, as for a new prompt
        start = time.perf_counter()
        if merged:
            predictor.predict_merged([s], steps, 0, DEFAULT_HYPOTHESES)
        else:
            predictor.predict([s], sampler, steps, 0)
        times.append(1000 * (time.perf_counter() - start))
    return statistics.median(times)


def swapped(ds: SyntheticDataset, samples) -> tuple[list, list[str]]:
    """(samples kept, prompts naming another object of each one's scene)."""
    kept, prompts = [], []
    for s in samples:
        others = [o["id"] for o in s.meta["objects"] if o["id"] != s.meta["object_id"]]
        if others:
            kept.append(s)
            prompts.append(ds.sample(s.meta["index"], target=others[0]).prompt)
    return kept, prompts


def evaluate(checkpoint: str, regression: str | None, count: int, seed: int, log=print) -> dict:
    model, time_points, _ = load_weights(checkpoint)
    text = TextFeatures()
    predictor = Predictor(model, text, time_points)
    reg_predictor = None
    if regression:
        reg_model, _, _ = load_weights(regression)
        if reg_model.objective != "regression":
            raise ValueError(f"{regression} is not a regression-baseline model")
        reg_predictor = Predictor(reg_model, text)
    rows, by_part, by_kind, presence = [], [], [], []
    for split in SPLITS:
        ds = SyntheticDataset(split, count)
        log(f"{split}: rendering {count} samples")
        samples = list(ds)
        present = [s for s in samples if s.present]
        y, prob = predictor.condition(samples)
        labels = np.array([s.present for s in samples])
        presence.append({"split": split, "accuracy": float(((prob >= 0.5) == labels).mean()),
                         "auroc": auroc(prob, labels), "n": len(samples)})
        cond = (y[labels], prob[labels])

        def row(sampler, steps, flags, lat):
            rows.append({"sampler": sampler, "steps": steps, "split": split, "success": success_rate(flags),
                         "n": len(flags), "latency_ms": lat})
            log(f"  {sampler:20s} steps {str(steps):5s} success {rows[-1]['success']:.3f}  ({lat:.1f} ms/sample)")

        for steps in CONSISTENCY_STEPS:
            flags = _successes(predictor, present, "consistency", steps, seed, cond)
            row("consistency", steps, flags, latency_ms(predictor, present, "consistency", steps))
            if steps == 3:
                for part in sorted({s.meta["part"] or "whole" for s in present}):
                    pf = [f for f, s in zip(flags, present) if (s.meta["part"] or "whole") == part]
                    by_part.append({"part": part, "split": split, "steps": 3, "success": success_rate(pf), "n": len(pf)})
                if split == "test_unseen":
                    for kind in sorted({s.meta["heldout"] for s in present}):
                        kf = [f for f, s in zip(flags, present) if s.meta["heldout"] == kind]
                        by_kind.append({"kind": kind, "split": split, "steps": 3, "success": success_rate(kf), "n": len(kf)})
        preds = predictor.predict_merged(present, 3, seed, DEFAULT_HYPOTHESES, cond)
        row("consistency-merged", 3, [is_success(p, s.grasps) for p, s in zip(preds, present)],
            latency_ms(predictor, present, "consistency", 3, merged=True))
        for steps in ODE_STEPS:
            flags = _successes(predictor, present, "ode", steps, seed, cond)
            row("ode", steps, flags, latency_ms(predictor, present, "ode", steps))
        if reg_predictor is not None:
            flags = _successes(reg_predictor, present, "regression", None, seed)
            row("regression", None, flags, latency_ms(reg_predictor, present, "regression", None))
        kept, prompts = swapped(ds, present)
        swap_cond = predictor.condition(kept, prompts)
        preds = predictor.predict(kept, "consistency", 3, seed, condition=swap_cond)
        row("consistency-swapped", 3, [is_success(p, s.grasps) for p, s in zip(preds, kept)], float("nan"))
    return {"checkpoint": str(checkpoint), "seed": seed, "time_points": {str(k): v for k, v in time_points.items()},
            "rows": rows, "by_part": by_part, "by_kind": by_kind, "presence": presence, "summary": summary(rows)}


def summary(rows: list[dict]) -> list[dict]:
    """H per sampler and step count, from the seen and unseen rows."""
    out = []
    keys = sorted({(r["sampler"], r["steps"]) for r in rows}, key=str)
    for sampler, steps in keys:
        got = {r["split"]: r["success"] for r in rows if r["sampler"] == sampler and r["steps"] == steps}
        if set(got) == set(SPLITS):
            out.append({"sampler": sampler, "steps": steps, "seen": got["test_seen"], "unseen": got["test_unseen"],
                        "H": harmonic_mean(got["test_seen"], got["test_unseen"])})
    return out


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--checkpoint", required=True, help="a model.pt written by model.train")
    parser.add_argument("--regression", help="the regression baseline's model.pt")
    parser.add_argument("--json", required=True, type=Path, help="where to write the results")
    parser.add_argument("--samples", type=int, default=1000, help="samples per split (default 1000)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    if not Path(args.checkpoint).exists():
        parser.error(f"no checkpoint at {args.checkpoint}")
    result = evaluate(args.checkpoint, args.regression, args.samples, args.seed, log=lambda m: print(m, file=sys.stderr, flush=True))
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(result, indent=2, allow_nan=True))
    for r in result["summary"]:
        print(f"{r['sampler']:20s} steps {str(r['steps']):5s} seen {r['seen']:.3f} unseen {r['unseen']:.3f} H {r['H']:.3f}")
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
