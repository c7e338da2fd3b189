"""Does fine-tuning teach the model a new kind, and does it keep the old ones? The default
model fine-tuned (``model.finetune``, its recipe) on 300 scenes of scissors, a kind it never
saw, in the folder format, once for each replay share of ``--replays``; each share is scored
on validation (the scissors validation scenes, and the synthetic validation scenes
``model.train`` validates on), the share to keep is chosen there, and only then are the
start, the chosen share's stage 1 alone and its whole recipe (stage 1, then the refit)
scored on 300 held-out scissors scenes and the fixed synthetic test splits, with every
share's test row beside them for the record. One draw (seed 0) at 3 steps throughout.

    .venv/bin/python -m bench.finetune_check                                    # the recipe's share: ~35 min on 2 idle cores
    .venv/bin/python -m bench.finetune_check --replays 0.5,0.7,0.9              # choose among three: ~1 h 45 min one after another
    .venv/bin/python -m bench.finetune_check --steps 100 --refit-steps 100 --train 60 --test 60   # a quick look

The rule (``choose``): the share whose validation harmonic mean of the two (the new kind's
success, the synthetic success) is highest; ties go to the larger share (more kept). Each
stage is skipped when its output exists, so an interrupted check goes on where it stopped
(the fine-tune resumes from its checkpoints). Everything goes under ``--runs``
(runs/finetune: the copy and the start's scores once, each share under ``replay-<share>/``);
the table is printed and written to ``--runs``/table.md and table.json.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

from core.metrics import harmonic_mean

from model.finetune import RECIPE
from model.train import read_record

from .common import cpu_model

PY = sys.executable


def _run(args: list[str], log: Path) -> None:  # appends the command's output to ``log``
    print(f"$ {' '.join(args)}  (log: {log})", flush=True)
    with open(log, "a") as f:
        subprocess.run(args, stdout=f, stderr=subprocess.STDOUT, check=True)


def _sets(keys: list[str]) -> list[str]:
    return [a for kv in keys for a in ("--set", kv)]


def _at_3_steps(path: Path) -> dict[str, float]:
    """Each split's one-draw success at 3 consistency steps, and the H of the two synthetic ones."""
    rows = json.loads(path.read_text())["rows"]
    out = {r["split"]: r["success"] for r in rows if r["sampler"] == "consistency" and r["steps"] == 3}
    if "test_seen" in out:
        out["H"] = harmonic_mean(out["test_seen"], out["test_unseen"])
    return out


def scores(weights: Path, data: list[str], out: Path) -> dict[str, float]:
    """The new kind's test success (its folder's test split) and the synthetic test splits', cached in ``out``."""
    for name, keys in (("kind", data), ("synthetic", ["data.source=synthetic"])):
        json_path = out / f"{name}.json"
        if not json_path.exists():
            out.mkdir(parents=True, exist_ok=True)
            _run([PY, "-m", "model.evaluate", "--checkpoint", str(weights), "--json", str(json_path), *_sets(keys)],
                 out / "evaluate.log")
    kind, synthetic = _at_3_steps(out / "kind.json"), _at_3_steps(out / "synthetic.json")
    return {"new kind": kind["test"], **synthetic}


def validation_scores(weights: Path, photos: Path, out: Path) -> dict[str, float]:
    """One draw (seed 0) at 3 steps on the new kind's validation scenes (the folder's ``val``
    list) and on the synthetic validation scenes ``model.train`` validates on (``val_samples``
    of ``val_seed``), and their harmonic mean ``H``; cached in ``out``/validation.json."""
    path = out / "validation.json"
    if not path.exists():
        from model.config import TrainConfig
        from model.data.folder import FolderDataset
        from model.data.synthetic import SyntheticDataset
        from model.pipeline import at_input_size
        from model.predict import Predictor
        from model.train import load_weights, validate

        print(f"validating {weights}", flush=True)
        model, time_points, _ = load_weights(weights)
        predictor, size, defaults = Predictor(model, None, time_points), model.cfg.input_size, TrainConfig()
        kind = [at_input_size(s, size) for s in FolderDataset(photos, "val", splits_dir=photos / "splits")]
        synthetic = list(SyntheticDataset("train", defaults.val_samples, seed=defaults.val_seed))
        got = {name: validate(predictor, samples, steps_list=(3,), seed=0)["val_success_3"]
               for name, samples in (("new kind", kind), ("synthetic", synthetic))}
        out.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(got | {"H": harmonic_mean(got["new kind"], got["synthetic"])}, indent=1))
    return json.loads(path.read_text())


def choose(validation: dict[float, dict[str, float]]) -> float:
    """The replay share to keep, by validation alone: the highest H of the new kind's and the
    synthetic success; a tie goes to the larger share."""
    return max(validation, key=lambda share: (round(validation[share]["H"], 6), share))


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--start", type=Path, default=Path("models/default/model.pt"))
    parser.add_argument("--kind", default="scissors")
    parser.add_argument("--train", type=int, default=300, help="training scenes of the new kind")
    parser.add_argument("--val", type=int, default=100, help="its validation scenes (the time points are tuned on them)")
    parser.add_argument("--test", type=int, default=300, help="its held-out test scenes")
    parser.add_argument("--replays", default=str(RECIPE["replay"]),
                        help=f"comma-separated replay shares to choose among on validation (the recipe's {RECIPE['replay']})")
    parser.add_argument("--steps", type=int, default=0, help="stage 1's steps (0: the recipe's)")
    parser.add_argument("--refit-steps", type=int, default=None, help="stage 2's steps (model.finetune's default)")
    parser.add_argument("--threads", type=int, default=0, help="torch threads a run (0: torch's default)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="a key of model.train over the recipe's (a variant: give it its own --runs)")
    parser.add_argument("--runs", type=Path, default=Path("runs/finetune"))
    args = parser.parse_args(argv)
    try:
        shares = sorted({float(r) for r in args.replays.split(",") if r.strip()})
    except ValueError:
        parser.error(f"--replays takes comma-separated shares such as 0.5,0.7,0.9, got {args.replays!r}")
    if not shares or not all(0 < r < 1 for r in shares):
        parser.error(f"--replays: each share must lie in (0, 1), got {args.replays!r}")
    runs = args.runs
    runs.mkdir(parents=True, exist_ok=True)
    photos = runs / args.kind
    if not (photos / "splits" / "test.txt").exists():
        if photos.exists():
            sys.exit(f"{photos} is a half-written copy: remove it and run again")
        _run([PY, "-m", "model.data.synthetic.copy", "--layout", "folder", "--out", str(photos), "--kinds", args.kind,
              "--train", str(args.train), "--val", str(args.val), "--test", str(args.test)], runs / "copy.log")
    data = ["data.source=folder", f"data.root={photos}", f"data.splits_dir={photos / 'splits'}", "data.val_split=val"]

    validation = {"start": validation_scores(args.start, photos, runs / "before")}
    for share in shares:  # every share trained and validated before any test score is read
        run = runs / f"replay-{share:g}"
        if not (run / "model.pt").exists():
            keys = (data + [f"run_dir={run}", f"threads={args.threads}", f"replay={share:g}"]
                    + ([f"max_steps={args.steps}"] if args.steps else []) + args.set)
            refit = ["--refit-steps", str(args.refit_steps)] if args.refit_steps is not None else []
            _run([PY, "-m", "model.finetune", "--start", str(args.start), *_sets(keys), *refit, "--resume"],
                 runs / f"replay-{share:g}.log")
        validation[share] = validation_scores(run / "model.pt", photos, run / "scores")
    chosen = choose({s: validation[s] for s in shares})
    print(f"chosen on validation: replay {chosen:g}", flush=True)

    table = {"before (the start)": scores(args.start, data, runs / "before") | {"steps": "—", "minutes": 0.0}}
    run = runs / f"replay-{chosen:g}"
    first = read_record(run / "stage1" / "model.pt")
    table[f"stage 1 alone, replay {chosen:g}"] = scores(run / "stage1" / "model.pt", data, run / "stage1" / "scores") | {
        "steps": str(first["steps"]), "minutes": first["train_minutes"]}
    for share in shares:
        run = runs / f"replay-{share:g}"
        first, record = read_record(run / "stage1" / "model.pt"), read_record(run / "model.pt")
        name = f"the recipe, replay {share:g}" + (" (chosen on validation)" if share == chosen else "")
        table[name] = scores(run / "model.pt", data, run / "scores") | {
            "steps": f"{first['steps']} + {record['refit']['steps']}",
            "minutes": first["train_minutes"] + record["refit"]["minutes"]}
    lines = [f"| replay | validation: {args.kind} ({args.val}) | validation: synthetic | validation H |",
             "| --- | --- | --- | --- |"]
    lines += [f"| {'the start' if s == 'start' else f'{s:g}'}{' (chosen)' if s == chosen else ''} | {v['new kind']:.3f} | "
              f"{v['synthetic']:.3f} | {v['H']:.3f} |" for s, v in validation.items()]
    lines += ["", f"| model | {args.kind} (test, {args.test}) | test_seen | test_unseen | H | steps | minutes |",
              "| --- | --- | --- | --- | --- | --- | --- |"]
    lines += [f"| {name} | {r['new kind']:.3f} | {r['test_seen']:.3f} | {r['test_unseen']:.3f} | {r['H']:.3f} | "
              f"{r['steps']} | {r['minutes']:.1f} |" for name, r in table.items()]
    lines.append(f"\n{cpu_model()}, {record['hardware']}; one draw (seed 0) at 3 consistency steps")
    (runs / "table.md").write_text("\n".join(lines) + "\n")
    (runs / "table.json").write_text(json.dumps({"validation": {str(k): v for k, v in validation.items()},
                                                 "chosen": chosen, "test": table}, indent=1))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
