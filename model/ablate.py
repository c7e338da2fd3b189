"""Ablations: each addition to the paper switched off in turn, and the direct-regression
baseline, all trained for the same short budget on the same packed data, then scored on
the fixed test splits at 3 steps.

    python -m model.ablate --minutes 6 --samples 500 --out docs/ablations.json

Writes the JSON and prints a Markdown table (docs/model.md quotes it).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from core.grasp import is_success
from core.metrics import harmonic_mean, success_rate

from .config import TrainConfig, apply_overrides
from .data.synthetic import SyntheticDataset
from .predict import Predictor
from .train import load_weights, train

# name -> overrides of the default config
ARMS = {
    "full model": [],
    "no grounding supervision": ["model.grounding=false"],
    "no 2-D positions": ["model.positional=false"],
    "no attention-centre coordinates": ["model.coords=false"],
    "no local features": ["model.local=false"],
    "no FiLM, 1 draw per condition": ["model.film=false", "draws_per_condition=1"],
    # x_0 the grasp the noise points to (docs/model.md)
    "coupled draw": ["grasp_draw=coupled"],
    "regression baseline": ["objective=regression"],
}


def score(weights: Path, count: int, seed: int = 0) -> dict[str, float]:
    model, time_points, _ = load_weights(weights)
    predictor = Predictor(model, None, time_points)
    sampler, steps = ("regression", None) if model.objective == "regression" else ("consistency", 3)
    out = {}
    for split in ("test_seen", "test_unseen"):
        samples = [s for s in SyntheticDataset(split, count) if s.present]
        preds = predictor.predict(samples, sampler, steps, seed)
        out[split] = success_rate(is_success(p, s.grasps) for p, s in zip(preds, samples))
    out["H"] = harmonic_mean(out["test_seen"], out["test_unseen"])
    return out


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--minutes", type=float, default=6.0, help="training budget of every arm")
    parser.add_argument("--samples", type=int, default=500, help="test samples per split")
    parser.add_argument("--runs", type=Path, default=Path("runs/ablations"))
    parser.add_argument("--out", type=Path, default=Path("docs/ablations.json"))
    parser.add_argument("--only", action="append", help="run only these arms (repeatable)")
    parser.add_argument("--set", action="append", default=[], help="extra overrides for every arm")
    args = parser.parse_args(argv)

    results = json.loads(args.out.read_text()) if args.out.exists() else {}
    for name, overrides in ARMS.items():
        if args.only and name not in args.only:
            continue
        run = args.runs / name.replace(" ", "-")
        cfg = apply_overrides(TrainConfig(), overrides + args.set + [
            f"run_dir={run}", f"max_minutes={args.minutes}", "eval_every_minutes=1000", "tune_steps=3"])
        print(f"== {name}: {' '.join(overrides) or 'defaults'}", file=sys.stderr, flush=True)
        weights = train(cfg)
        results[name] = ({"overrides": overrides, "minutes": cfg.max_minutes, "max_steps": cfg.max_steps, "samples": args.samples}
                         | score(weights, args.samples))
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(results, indent=2))
    print("| arm | test_seen | test_unseen | H |\n| --- | --- | --- | --- |")
    for name, r in results.items():
        print(f"| {name} | {r['test_seen']:.3f} | {r['test_unseen']:.3f} | {r['H']:.3f} |")


if __name__ == "__main__":
    main()
