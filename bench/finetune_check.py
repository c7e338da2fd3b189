"""Does fine-tuning teach the model a new kind, and does it keep the old ones? The default
model fine-tuned (``model.finetune``, its recipe) on 300 scenes of scissors, a kind it never
saw, in the folder format; the start, the fine-tune's stage 1 alone and the whole recipe
(stage 1, then the refit) each scored, one draw (seed 0) at 3 steps, on 300 held-out
scissors scenes and on the fixed synthetic test splits.

    .venv/bin/python -m bench.finetune_check                 # ~35 min on 2 idle cores
    .venv/bin/python -m bench.finetune_check --steps 100 --refit-steps 100 --train 60 --test 60   # a quick look
    .venv/bin/python -m bench.finetune_check --set replay=0.5 --runs runs/finetune-replay-0.5        # a variant

Each stage is skipped when its output exists, so an interrupted check goes on where it
stopped (the fine-tune resumes from its checkpoints). Everything goes under ``--runs``
(runs/finetune); the table is printed and written to ``--runs``/table.md.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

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
        out["H"] = 2 * out["test_seen"] * out["test_unseen"] / (out["test_seen"] + out["test_unseen"])
    return out


def scores(weights: Path, data: list[str], out: Path) -> dict[str, float]:
    """The new kind's success (its folder's test split) and the synthetic splits', cached in ``out``."""
    for name, keys in (("kind", data), ("synthetic", ["data.source=synthetic"])):
        json_path = out / f"{name}.json"
        if not json_path.exists():
            out.mkdir(parents=True, exist_ok=True)
            _run([PY, "-m", "model.evaluate", "--checkpoint", str(weights), "--json", str(json_path), *_sets(keys)],
                 out / "evaluate.log")
    kind, synthetic = _at_3_steps(out / "kind.json"), _at_3_steps(out / "synthetic.json")
    return {"new kind": kind["test"], **synthetic}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--start", type=Path, default=Path("models/default/model.pt"))
    parser.add_argument("--kind", default="scissors")
    parser.add_argument("--train", type=int, default=300, help="training scenes of the new kind")
    parser.add_argument("--val", type=int, default=100, help="its validation scenes (the time points are tuned on them)")
    parser.add_argument("--test", type=int, default=300, help="its held-out test scenes")
    parser.add_argument("--steps", type=int, default=0, help="stage 1's steps (0: the recipe's)")
    parser.add_argument("--refit-steps", type=int, default=None, help="stage 2's steps (model.finetune's default)")
    parser.add_argument("--threads", type=int, default=0, help="torch threads a run (0: torch's default)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="a key of model.train over the recipe's (a variant: give it its own --runs)")
    parser.add_argument("--runs", type=Path, default=Path("runs/finetune"))
    args = parser.parse_args(argv)
    runs = args.runs
    runs.mkdir(parents=True, exist_ok=True)
    photos = runs / args.kind
    if not (photos / "splits" / "test.txt").exists():
        if photos.exists():
            sys.exit(f"{photos} is a half-written copy: remove it and run again")
        _run([PY, "-m", "model.data.synthetic.copy", "--layout", "folder", "--out", str(photos), "--kinds", args.kind,
              "--train", str(args.train), "--val", str(args.val), "--test", str(args.test)], runs / "copy.log")
    data = ["data.source=folder", f"data.root={photos}", f"data.splits_dir={photos / 'splits'}", "data.val_split=val"]
    table = {"before (the start)": scores(args.start, data, runs / "before") | {"steps": "—", "minutes": 0.0}}
    run = runs / "recipe"
    if not (run / "model.pt").exists():
        keys = data + [f"run_dir={run}", f"threads={args.threads}"] + ([f"max_steps={args.steps}"] if args.steps else []) + args.set
        refit = ["--refit-steps", str(args.refit_steps)] if args.refit_steps is not None else []
        _run([PY, "-m", "model.finetune", "--start", str(args.start), *_sets(keys), *refit, "--resume"], runs / "recipe.log")
    first = read_record(run / "stage1" / "model.pt")
    table["stage 1 alone"] = scores(run / "stage1" / "model.pt", data, run / "stage1" / "scores") | {
        "steps": str(first["steps"]), "minutes": first["train_minutes"]}
    record = read_record(run / "model.pt")
    table["the recipe: stage 1, then the refit"] = scores(run / "model.pt", data, run / "scores") | {
        "steps": f"{first['steps']} + {record['refit']['steps']}", "minutes": first["train_minutes"] + record["refit"]["minutes"]}
    lines = [f"| model | {args.kind} (test, {args.test}) | test_seen | test_unseen | H | steps | minutes |",
             "| --- | --- | --- | --- | --- | --- | --- |"]
    lines += [f"| {name} | {r['new kind']:.3f} | {r['test_seen']:.3f} | {r['test_unseen']:.3f} | {r['H']:.3f} | "
              f"{r['steps']} | {r['minutes']:.1f} |" for name, r in table.items()]
    lines.append(f"\n{cpu_model()}, {record['hardware']}; one draw (seed 0) at 3 consistency steps")
    (runs / "table.md").write_text("\n".join(lines) + "\n")
    (runs / "table.json").write_text(json.dumps(table, indent=1))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
