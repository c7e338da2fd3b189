"""Tune a trained model's time points again on the validation set and write them into its
weights file (what training does at its end; use it after a change to the tuner).

    python -m model.tune --checkpoint models/default/model.pt [--steps 10]
"""

from __future__ import annotations

import argparse
import os

import torch

from .config import TrainConfig
from .predict import Predictor
from .train import load_weights, tune_time_points, validate
from .trainset import training_source


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--checkpoint", required=True, help="a model.pt written by model.train (rewritten in place)")
    parser.add_argument("--steps", type=int, default=10, help="tune every step count up to this one")
    parser.add_argument("--val-samples", type=int, help="synthetic source: validation samples (default: the run's val_samples)")
    args = parser.parse_args(argv)
    model, _, record = load_weights(args.checkpoint)
    if record["objective"] != "consistency":
        parser.error(f"{args.checkpoint} is a {record['objective']} model: it has no time points")
    cfg = TrainConfig.from_dict(record["train_config"])
    if args.val_samples:
        cfg.val_samples = args.val_samples  # the synthetic source's; a dataset's validation keys are fixed
    val = list(training_source(cfg)[2]())  # the run's own source's validation samples
    predictor = Predictor(model)
    points = tune_time_points(predictor, val, (args.steps,))
    print(", ".join(f"{k} {v:.3f}" for k, v in validate(predictor, val, steps_list=(1, 3, 10)).items()))
    record["time_points"] = {str(k): v for k, v in points.items()}
    torch.save(record, args.checkpoint + ".tmp")
    os.replace(args.checkpoint + ".tmp", args.checkpoint)
    print(f"time points of 1..{args.steps} steps written into {args.checkpoint}")


if __name__ == "__main__":
    main()
