"""Teach a trained model your objects: fine-tune its ``model.pt`` on a dataset of your own
(a folder of labelled photos, or any ``data.source``) with the recipe below, which keeps
what it knew of the synthetic kinds by replaying them.

    python -m model.finetune --set data.source=folder --set data.root=photos --set run_dir=runs/mine
    python -m model.finetune --start runs/other/model.pt --set ... --set max_steps=1200   # any key of model.train
    python -m model.finetune --set ... --resume                                          # go on where it stopped

Two stages, as the default model was trained (docs/model.md): stage 1 (``model.train``,
into ``run_dir/stage1``) with the start model's own configuration (its architecture,
schedule and losses, from the ``train_config`` its model.pt records), then ``RECIPE``, then
your ``--set`` keys; stage 2 (``model.refit``, into ``run_dir``: its ``model.pt`` is the
result) refits the heads for ``--refit-steps`` on the frozen conditions of your scenes and
of the replayed ones, in the same shares. Both tune their time points on your validation
scenes and the replayed ones. docs/real-data.md, "Fine-tuning", gives what the recipe was
measured to do.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

from . import cli
from .config import RefitConfig, TrainConfig, apply_overrides
from .data.sources import SYNTHETIC, DataConfig
from .refit import refit
from .train import WEIGHTS, read_record, train

DEFAULT_START = "models/default/model.pt"
# The recipe, measured on 300 scenes of a kind the default model never saw
# (docs/real-data.md, "Fine-tuning"):
RECIPE = {
    # half of each batch replays the synthetic training scenes: without replay the old kinds
    # are forgotten. Chosen on validation among 0.5, 0.7 and 0.9 (bench.finetune_check
    # --replays 0.5,0.7,0.9: validation H of the new kind's and the synthetic success 0.772,
    # 0.747, 0.668); on test it kept test_unseen within 0.5 points of the start
    "replay": 0.5,
    "lr": 4e-4,  # under half of training from scratch: the start's features are adapted, not replaced
    "warmup_steps": 50,
    "min_lr": 1e-5,
    "ema_decay": 0.99,  # the evaluated weights follow the last ~100 steps (0.999 would lag ~1,000)
    "max_steps": 1200,
    "max_minutes": 1000.0,  # the steps decide, not the clock
    "eval_every_minutes": 1000.0,  # the time points are tuned at the end
    "snapshot_minutes": (),
}
# Stage 2: the heads learn to send noise to the new kind's grasps from the largest t, as the
# start's own refit taught them for the old kinds (without it the new kind needs small time
# points that the old kinds do badly with). Measured at replay 0.5: test_unseen 9.8 points
# under the start after stage 1 alone, 0.5 after 3,000 refit steps (7 min alone), the new
# kind 0.622 -> 0.702 (docs/real-data.md)
REFIT_STEPS = 3000


def finetune_config(start: str | Path, overrides: list[str]) -> TrainConfig:
    """The start model's training configuration, then RECIPE, then ``overrides``. The data
    keys are the overrides' alone: the start's (a Cornell model's ``data.prompt``, a
    Grasp-Anything++ model's ``annotations_root``) describe what it trained on, not yours."""
    record = read_record(start)
    cfg = replace(TrainConfig.from_dict(record["train_config"]), init_from=str(start), data=DataConfig(), **RECIPE)
    cfg = apply_overrides(cfg, overrides)
    if cfg.data.source == SYNTHETIC:
        raise ValueError("give the data to fine-tune on, e.g. --set data.source=folder --set data.root=PHOTOS "
                         "(docs/real-data.md); the synthetic source is what the start model trained on")
    return cfg.checked()


def finetune(cfg: TrainConfig, refit_steps: int = REFIT_STEPS, resume: bool = False) -> Path:
    """Stage 1 into ``run_dir/stage1``, then the refit into ``run_dir`` (or, with
    ``refit_steps=0``, stage 1 alone into ``run_dir``): the path of the final model.pt."""
    if not refit_steps:
        return train(cfg, resume=resume)
    run = Path(cfg.run_dir)
    stage1 = replace(cfg, run_dir=str(run / "stage1"))
    first = run / "stage1" / WEIGHTS
    if not (resume and first.exists()):
        first = train(stage1, resume=resume)
    return refit(RefitConfig(checkpoint=str(first), run_dir=str(run), max_steps=refit_steps, threads=cfg.threads,
                             seed=cfg.seed).checked(), resume=resume)


def main(argv: list[str] | None = None) -> None:
    parser = cli.Parser(description="Fine-tune a trained model.pt on your own data (model.finetune's RECIPE).")
    parser.add_argument("--start", default=DEFAULT_START, help=f"the model.pt to start from ({DEFAULT_START})")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a config field")
    parser.add_argument("--refit-steps", type=int, default=REFIT_STEPS,
                        help=f"stage 2's steps ({REFIT_STEPS}; 0: stage 1 alone, into run_dir)")
    parser.add_argument("--resume", action="store_true", help="go on from the run's checkpoints")
    args = parser.parse_args(argv)
    if not Path(args.start).is_file():
        raise cli.UserError(f"--start {args.start}: no such model.pt; give one written by model.train (default {DEFAULT_START})")
    if args.refit_steps < 0:
        raise cli.UserError(f"--refit-steps must be 0 or more, got {args.refit_steps}")
    try:
        cfg = finetune_config(args.start, args.set)
    except ValueError as exc:  # finetune_config refuses the start file or the keys given: the user's to fix
        raise cli.ConfigError(str(exc)) from None
    finetune(cfg, args.refit_steps, resume=args.resume)


if __name__ == "__main__":
    cli.run(main)
