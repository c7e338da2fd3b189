"""Compare consistency checkpoints on the same test scenes, over several noise seeds.

    python -m model.compare runs/a/model.pt runs/b/model.pt [...] [--steps 3] [--seeds 4] [--samples 1000]

For each checkpoint: H (of test_seen and test_unseen success, one draw) at ``--steps`` for
each seed and their mean; then, for every other checkpoint against the FIRST, the mean
difference of H and a paired bootstrap over scenes of the seed-averaged per-scene success
(95 % interval, and the share of resamples at or below 0). ``model.evaluate`` scores one
seed; a difference of a point of H is within its noise, which is what this is for.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from core.metrics import harmonic_mean

from .data.synthetic import SyntheticDataset
from .evaluate import SPLITS, _successes
from .predict import Predictor
from .train import load_weights


def per_scene_success(checkpoint: str, scenes: dict[str, list], steps: int, seeds: int) -> dict[str, np.ndarray]:
    """{split: (seeds, scenes) bool}: one draw of the consistency sampler per scene and seed."""
    model, time_points, _ = load_weights(checkpoint)
    if model.objective != "consistency":
        raise ValueError(f"{checkpoint} is a {model.objective!r} model; model.compare scores the consistency sampler")
    predictor = Predictor(model, None, time_points)
    out = {}
    for split, present in scenes.items():
        condition = predictor.condition(present)
        out[split] = np.array([_successes(predictor, present, "consistency", steps, seed, condition) for seed in range(seeds)])
    return out


def paired_bootstrap(a: dict[str, np.ndarray], b: dict[str, np.ndarray], resamples: int = 2000, seed: int = 0) -> np.ndarray:
    """(resamples,) H(a) − H(b) over scenes drawn with replacement, the same scenes for both,
    each scene's success averaged over the seeds."""
    rng = np.random.default_rng(seed)
    mean_a = {split: v.mean(0) for split, v in a.items()}
    mean_b = {split: v.mean(0) for split, v in b.items()}
    diffs = np.empty(resamples)
    for r in range(resamples):
        pick = {split: rng.integers(0, len(v), len(v)) for split, v in mean_a.items()}
        h = [harmonic_mean(*(m[split][pick[split]].mean() for split in SPLITS)) for m in (mean_a, mean_b)]
        diffs[r] = h[0] - h[1]
    return diffs


def seed_h(flags: dict[str, np.ndarray]) -> np.ndarray:
    """(seeds,) H of each seed's draws."""
    return np.array([harmonic_mean(flags[SPLITS[0]][s].mean(), flags[SPLITS[1]][s].mean()) for s in range(len(flags[SPLITS[0]]))])


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("checkpoints", nargs="+", help="model.pt files of consistency models; the first is the reference")
    parser.add_argument("--steps", type=int, default=3, help="calls of the consistency network (default 3)")
    parser.add_argument("--seeds", type=int, default=4, help="noise seeds 0 .. N-1 (default 4)")
    parser.add_argument("--samples", type=int, default=1000, help="samples per split, as model.evaluate (default 1000)")
    args = parser.parse_args(argv)
    for path in args.checkpoints:
        if not Path(path).exists():
            parser.error(f"no checkpoint at {path}")
    scenes = {split: [s for s in SyntheticDataset(split, args.samples) if s.present] for split in SPLITS}
    flags = {}
    for path in args.checkpoints:
        flags[path] = per_scene_success(path, scenes, args.steps, args.seeds)
        h = seed_h(flags[path])
        print(f"{path}: H by seed {' '.join(f'{v:.4f}' for v in h)}  mean {h.mean():.4f}", flush=True)
    reference = args.checkpoints[0]
    for path in args.checkpoints[1:]:
        diffs = paired_bootstrap(flags[path], flags[reference])
        mean = seed_h(flags[path]).mean() - seed_h(flags[reference]).mean()
        low, high = np.percentile(diffs, [2.5, 97.5])
        print(f"{path} - {reference}: H {mean:+.4f}, 95 % [{low:+.4f}, {high:+.4f}], resamples <= 0: {np.mean(diffs <= 0):.3f}")


if __name__ == "__main__":
    main()
