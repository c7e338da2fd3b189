"""Stage 2 of training: the heads (s_φ and F_θ, or the regression's MLP) of a trained
``model.pt`` trained further with its condition encoder frozen.

    python -m model.refit --set checkpoint=runs/default/model.pt --set run_dir=runs/default/refit
    python -m model.refit --set checkpoint=... --set run_dir=... --resume   # go on from the last checkpoint

Why: a step of joint training spends nearly all its time in the image encoder and fusion,
and the heads see only batch_size conditions a step. Where the encoder is frozen and the
training set is fixed (the packed set has no augmentation), the condition y of every
training sample is computed once, and the heads then train on hundreds of conditions a
step (256 × 8 draws at 6–7 steps a second on 2 cores): tens of millions of (x_T, x_0)
pairs in under an hour, which
is what teaches F_θ to send different noise to different grasps (the selective draw,
docs/model.md). Same losses as ``model.train`` (``model.losses.head_losses``: L_score,
L_consistency against the EMA target θ⁻, L_detection), same EMA, schedule and λ(t); the
encoder and the presence head are left as they are.

Writes to ``run_dir``: ``conditions.npz`` (the frozen conditions, reused on resume),
``log.jsonl``, ``checkpoint.pt``, and ``model.pt`` (the EMA weights with time points tuned
again on validation; the record keeps the first stage's ``train_config`` and adds ``refit``).
"""

from __future__ import annotations

import copy
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch
from torch import nn

from core.manifest import sha256_of

from . import cli, export_samples, trainset
from .config import RefitConfig, TrainConfig, apply_overrides
from .data.sources import located
from .losses import head_losses, mean_is_grasp
from .networks import LLGD
from .predict import Predictor
from .stream import WeightedDraws, batch_of, pad_grasps, to_batch
from .text import TextFeatures
from .train import (CHECKPOINT, WEIGHTS, ema_update, head_options, load_weights, lr_at, read_record, save_weights,
                    tune_time_points, validate)

CONDITIONS = "conditions.npz"
REPLAY_CONDITIONS = "replay_conditions.npz"


@torch.inference_mode()
def frozen_conditions(model: LLGD, data: trainset.Shards, rows: np.ndarray, input_size: int, batch: int = 256, log=print):
    """(y (R, D) float32, mean_is_grasp (R,) bool) for the training rows ``rows``, from the
    encoder in eval mode (as it runs at inference: BatchNorm's running statistics)."""
    model.eval()
    ys, uniform = [], []
    start = time.perf_counter()
    for a in range(0, len(rows), batch):
        b = to_batch(batch_of(data.read(rows[a : a + batch])), torch.device("cpu"))
        ys.append(model.encoder(b.image, b.text, b.text_mask)[0].float().numpy())
        uniform.append(mean_is_grasp(b.grasps, b.grasp_mask, input_size).numpy())
        done = a + len(b.grasps)
        if (a // batch) % 50 == 0 or done == len(rows):
            rate = done / (time.perf_counter() - start)
            log(f"conditions: {done}/{len(rows)} ({rate:.0f}/s, {(len(rows) - done) / rate:.0f} s left)")
    return np.concatenate(ys), np.concatenate(uniform)


def load_conditions(path: Path, digest: str, model: LLGD, data: trainset.Shards, rows: np.ndarray, input_size: int, log=print):
    """The frozen conditions, from ``path`` (in the run folder) when it was made from this
    checkpoint, else computed (16 minutes for 143,926 samples on 2 cores) and kept there."""
    if path.exists():
        saved = np.load(path)
        if str(saved["digest"]) == digest and np.array_equal(saved["rows"], rows):
            log(f"conditions: {len(rows)} read from {path}")
            return saved["y"], saved["uniform"]
        log(f"conditions: {path} was made from another checkpoint; computing them again")
    y, uniform = frozen_conditions(model, data, rows, input_size, log=log)
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez(tmp, y=y, uniform=uniform, rows=rows, digest=np.array(digest))
    os.replace(tmp, path)
    return y, uniform


def frozen_set(run: Path, file: str, digest: str, model: LLGD, cfg: TrainConfig, name: str, source, limit: int | None,
               text: TextFeatures, log=print):
    """(conditions, mean_is_grasp, draw weights, grasps) of the present rows of one pack
    (the first ``limit`` of them, or all), packed again where this machine lacks it."""
    data = trainset.Shards(trainset.build_for(cfg, name, source, text, log))
    rows = np.flatnonzero(data.column("present") & (data.column("counts") > 0))[:limit]
    y, uniform = load_conditions(run / file, digest, model, data, rows, cfg.model.input_size, log)
    return y, uniform, data.draw_weights(rows, cfg.part_balance), data.grasps(rows)


def heads(model: LLGD) -> nn.ModuleList:
    """What the refit trains: s_φ and F_θ, or the regression's head."""
    return nn.ModuleList([model.score, model.consistency] if model.objective == "consistency" else [model.regression])


def refit(rcfg: RefitConfig, resume: bool = False) -> Path:
    if rcfg.threads:
        torch.set_num_threads(rcfg.threads)
    log = lambda msg: print(msg, file=sys.stderr, flush=True)  # noqa: E731
    run = Path(rcfg.run_dir)
    run.mkdir(parents=True, exist_ok=True)
    (run / "refit_config.json").write_text(json.dumps(vars(rcfg), indent=2))
    torch.manual_seed(rcfg.seed)

    model, _, record = load_weights(rcfg.checkpoint)
    cfg = TrainConfig.from_dict(record["train_config"])
    digest = sha256_of(Path(rcfg.checkpoint))
    text = TextFeatures.shared(cfg.model.text_encoder)
    # the stage-1 run's packed set of its own source (packed again if this machine lacks it),
    # and its validation samples: the time points are tuned on the same source
    name, source, validation = trainset.training_source(cfg)
    sets = [frozen_set(run, CONDITIONS, digest, model, cfg, name, source, None, text, log)]
    if cfg.replay:  # a fine-tune's replayed synthetic scenes, in its share: the heads keep the old kinds too
        sets.append(frozen_set(run, REPLAY_CONDITIONS, digest, model, cfg, *trainset.replay_source(cfg),
                               rcfg.replay_rows, text, log))
    shares = [1.0 - cfg.replay, cfg.replay] if cfg.replay else [1.0]
    y_all = torch.from_numpy(np.concatenate([y for y, _, _, _ in sets]))
    uniform_all = torch.from_numpy(np.concatenate([u for _, u, _, _ in sets]))
    draw = WeightedDraws(np.concatenate([share * p / p.sum() for share, (_, _, p, _) in zip(shares, sets)]))
    grasps_all = [g for _, _, _, grasps in sets for g in grasps]  # every grasp of each row, padded a batch at a time
    log(f"refit: {len(y_all)} frozen conditions of {rcfg.checkpoint} ({record.get('steps', '?')} steps), "
        f"objective {model.objective}, grasp_draw {rcfg.grasp_draw}; the mean is a grasp for {uniform_all.float().mean():.1%}")
    val_samples = list(validation())
    export_samples.write(run, source, val_samples, cfg.model.input_size, log)

    model.requires_grad_(False)
    params = list(heads(model).requires_grad_(True).parameters())
    ema = copy.deepcopy(model).eval().requires_grad_(False)
    target = copy.deepcopy(model).eval().requires_grad_(False)
    optimizer = torch.optim.AdamW(params, lr=rcfg.lr, weight_decay=cfg.weight_decay)
    boundaries = torch.tensor(model.schedule.boundaries(cfg.N), dtype=torch.float32)
    step, elapsed_before = 0, 0.0
    if resume and (run / CHECKPOINT).exists():
        ckpt = torch.load(run / CHECKPOINT, map_location="cpu", weights_only=False)
        if ckpt["digest"] != digest:
            raise ValueError(f"--resume: {run / CHECKPOINT} refits another checkpoint than {rcfg.checkpoint}")
        model.load_state_dict(ckpt["model"]), ema.load_state_dict(ckpt["ema"]), target.load_state_dict(ckpt["target"])
        optimizer.load_state_dict(ckpt["optimizer"])
        step, elapsed_before = ckpt["step"], ckpt["elapsed"]
        log(f"resumed from {run / CHECKPOINT} at step {step}")
    rng = np.random.default_rng([rcfg.seed, step])

    def save_checkpoint() -> None:
        torch.save({"model": model.state_dict(), "ema": ema.state_dict(), "target": target.state_dict(),
                    "optimizer": optimizer.state_dict(), "step": step, "elapsed": time.perf_counter() - start,
                    "digest": digest, "config": vars(rcfg)}, run / (CHECKPOINT + ".tmp"))
        os.replace(run / (CHECKPOINT + ".tmp"), run / CHECKPOINT)

    from tqdm import tqdm

    start = time.perf_counter() - elapsed_before
    last_ckpt = time.perf_counter()
    log_file = open(run / "log.jsonl", "a")
    bar = tqdm(total=rcfg.max_steps, initial=step, unit="step", file=sys.stderr, mininterval=2 if sys.stderr.isatty() else 60)
    running: dict[str, float] = {}
    model.train()
    while step < rcfg.max_steps:
        for group in optimizer.param_groups:
            group["lr"] = lr_at(rcfg, step, step / rcfg.max_steps)
        idx = draw(rng, rcfg.batch_size)
        grasps, masks = map(torch.from_numpy, pad_grasps([grasps_all[i] for i in idx]))
        idx = torch.from_numpy(idx)
        losses = head_losses(model, target, y_all[idx], grasps, masks, boundaries,
                             uniform_rows=uniform_all[idx], **head_options(cfg, rcfg.grasp_draw))
        loss = sum(losses.values())
        if not torch.isfinite(loss):
            raise FloatingPointError(f"loss is {loss.item()} at step {step}: {({k: v.item() for k, v in losses.items()})}")
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        grad_norm = nn.utils.clip_grad_norm_(params, cfg.grad_clip)
        optimizer.step()
        # only the heads move: the frozen encoder's copies stay equal without being averaged
        ema_update(heads(ema), heads(model), cfg.ema_decay, step)
        ema_update(heads(target), heads(model), cfg.target_ema_decay)
        step += 1
        bar.update(1)
        for k, v in losses.items():
            running[k] = 0.98 * running.get(k, v.item()) + 0.02 * v.item()
        if step % rcfg.log_every == 0:
            bar.set_postfix({k: f"{v:.3f}" for k, v in running.items()})
            row = {"kind": "train", "step": step, "minutes": (time.perf_counter() - start) / 60, "lr": optimizer.param_groups[0]["lr"],
                   "loss": loss.item(), "grad_norm": float(grad_norm)} | running
            log_file.write(json.dumps(row) + "\n")
            log_file.flush()
        if model.objective == "consistency" and step % rcfg.eval_every_steps == 0 and step < rcfg.max_steps:
            result = validate(Predictor(ema, text), val_samples)
            log_file.write(json.dumps({"kind": "val", "step": step, "minutes": (time.perf_counter() - start) / 60} | result) + "\n")
            log_file.flush()
            bar.write(f"step {step}: " + ", ".join(f"{k} {v:.3f}" for k, v in result.items()))
        if time.perf_counter() - last_ckpt >= rcfg.checkpoint_every_minutes * 60:
            save_checkpoint()
            last_ckpt = time.perf_counter()
    bar.close()
    minutes = (time.perf_counter() - start) / 60
    save_checkpoint()

    time_points: dict[int, list[float]] = {1: [cfg.T]}
    if model.objective == "consistency":
        predictor = Predictor(ema, text)
        time_points = tune_time_points(predictor, val_samples, cfg.tune_steps, log=log)
        result = validate(predictor, val_samples, steps_list=(1, 3, 10))
        log_file.write(json.dumps({"kind": "val", "step": step, "minutes": minutes, "tuned": True} | result) + "\n")
        log(", ".join(f"{k} {v:.3f}" for k, v in result.items()))
    log_file.close()
    extra = {k: record[k] for k in ("steps", "train_minutes", "hardware") if k in record}
    # "steps": the refit steps run, the key the export and older checkpoints read
    extra["refit"] = vars(rcfg) | {"steps": step, "from_digest": digest, "minutes": minutes, "threads": torch.get_num_threads()}
    save_weights(run / WEIGHTS, ema, cfg, time_points, extra)
    log(f"done: {step} refit steps in {minutes:.1f} min; weights in {run / WEIGHTS}")
    return run / WEIGHTS


def main(argv: list[str] | None = None) -> None:
    parser = cli.Parser(description=__doc__.split("\n")[0])
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a RefitConfig field")
    parser.add_argument("--resume", action="store_true", help="continue from run_dir/checkpoint.pt")
    args = parser.parse_args(argv)
    rcfg = apply_overrides(RefitConfig(), args.set).checked()
    if not Path(rcfg.checkpoint).is_file():
        raise cli.UserError(f"checkpoint={rcfg.checkpoint}: no such file; give the model.pt of a model.train run "
                            "(--set checkpoint=runs/NAME/model.pt)")
    # the stage-1 run's dataset, read to find (or make again) its pack: its folders are
    # refused in one line here, before the refit starts
    located(TrainConfig.from_dict(read_record(rcfg.checkpoint)["train_config"]).data)
    refit(rcfg, resume=args.resume)


if __name__ == "__main__":
    cli.run(main)
