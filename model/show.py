"""A picture of a model's predictions: test samples with the ground truth (blue openings,
red jaws) and the model's grasp (green openings, yellow jaws), right and wrong ones.

    python -m model.show --checkpoint models/default/model.pt --split test_unseen --out docs/predictions.png
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2

from core.grasp import is_success

from .data.contact_sheet import contact_sheet
from .data.synthetic import SPLITS, SyntheticDataset
from .predict import Predictor
from .train import load_weights


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--checkpoint", required=True)
    parser.add_argument("--split", default="test_unseen", choices=SPLITS)
    parser.add_argument("--right", type=int, default=9, help="successes to show")
    parser.add_argument("--wrong", type=int, default=9, help="misses to show")
    parser.add_argument("--steps", type=int, default=3)
    parser.add_argument("--out", type=Path, default=Path("docs/predictions.png"))
    args = parser.parse_args(argv)

    model, time_points, _ = load_weights(args.checkpoint)
    predictor = Predictor(model, None, time_points)
    samples = [s for s in SyntheticDataset(args.split, 200) if s.present]
    preds = predictor.predict(samples, "consistency", args.steps, seed=0)
    flags = [is_success(p, s.grasps) for p, s in zip(preds, samples)]
    right = [i for i, f in enumerate(flags) if f][: args.right]
    wrong = [i for i, f in enumerate(flags) if not f][: args.wrong]
    chosen = right + wrong
    sheet = contact_sheet([samples[i] for i in chosen], columns=6, predictions=[(preds[i], flags[i]) for i in chosen])
    args.out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(args.out), cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR))
    print(f"wrote {args.out}: {len(right)} successes then {len(wrong)} misses of {args.split} at {args.steps} steps")


if __name__ == "__main__":
    main()
