"""Does the real-data path learn like the synthetic one? The same synthetic scenes, trained
once through the synthetic source and once through a copy in a real layout, at one budget
and seed, then scored on the synthetic test splits over 4 noise seeds (``model.compare``).

What it cannot show:

- an angle-convention error: the copy (``model.data.synthetic.copy``) writes each grasp's
  angle negated, as θ clockwise, and the reader negates it back, so a wrong sign in that
  convention is undone by its own inverse here (tests/model/test_grasp_anything.py checks
  the convention against the reference loader's corners);
- a difference beyond training noise: the 95 % interval is a bootstrap over the test scenes
  of one training run per arm (one seed each), not over training runs;
- agreement in quality at a small budget: a run far from trained (H ≈ 0.06 at 150 steps)
  shows the path runs end to end, not that the two learn alike; the check is meant to be
  made where the synthetic run is past H 0.50 (the default budget).

    .venv/bin/python -m bench.learning_check                                # Grasp-Anything++, 40,000 scenes, 2,400 steps
    .venv/bin/python -m bench.learning_check --layout folder --scenes 10000 --steps 400   # the shorter folder check

Each stage is skipped when its output exists, so an interrupted check goes on where it
stopped (training resumes from its checkpoint). Everything goes under ``--runs``
(``runs/learning-check``): the copy, both runs, their logs and ``compare-*.txt``. A training
run of 2,400 steps took 46 and 49 minutes on 2 AVX2 cores (1.1–1.2 s a step alone); the
whole check, from nothing, about 2 hours (docs/real-data.md, "The learning check").
Run it on an otherwise idle machine.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

PY = sys.executable
VAL_SEED = 7_000_001  # TrainConfig.val_seed: the copy's val.txt holds the synthetic source's validation scenes


def _run(args: list[str], log: Path) -> None:  # appends the command's output to ``log``
    print(f"$ {' '.join(args)}  (log: {log})", flush=True)
    with open(log, "a") as f:
        subprocess.run(args, stdout=f, stderr=subprocess.STDOUT, check=True)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--layout", choices=("grasp-anything++", "folder"), default="grasp-anything++")
    parser.add_argument("--scenes", type=int, default=40_000, help="training scenes (the synthetic train_samples)")
    parser.add_argument("--steps", type=int, default=2400, help="training steps of each run")
    parser.add_argument("--seeds", type=int, default=4, help="noise seeds of model.compare")
    parser.add_argument("--runs", type=Path, default=Path("runs/learning-check"))
    parser.add_argument("--threads", type=int, default=0, help="torch threads a run (0: torch's default)")
    parser.add_argument("--log-every", type=int, default=50, help="steps between the logged losses compared below")
    args = parser.parse_args(argv)
    runs = args.runs
    runs.mkdir(parents=True, exist_ok=True)
    copy = runs / f"copy-{args.layout}-{args.scenes}"
    if not (copy / "splits" / "test_unseen.txt").exists() and not (copy / "splits" / "test.txt").exists():
        if copy.exists():
            sys.exit(f"{copy} is a half-written copy: remove it and run again")
        _run([PY, "-m", "model.data.synthetic.copy", "--layout", args.layout, "--out", str(copy),
              "--train", str(args.scenes), "--val-seed", str(VAL_SEED)], runs / "copy.log")
    budget = [f"train_samples={args.scenes}", f"max_steps={args.steps}", "max_minutes=100000",
              "eval_every_minutes=100000", f"threads={args.threads}", f"log_every={args.log_every}"]
    if args.layout == "folder":
        source = ["data.source=folder", f"data.root={copy}"]
    else:
        source = ["data.source=grasp-anything++", f"data.root={copy / 'images'}", f"data.annotations_root={copy / 'annotations'}"]
    source += [f"data.splits_dir={copy / 'splits'}", "data.val_split=val"]
    arms = {"synthetic": [], args.layout: source}
    weights = []
    for name, extra in arms.items():
        run = runs / f"{name}-{args.scenes}-{args.steps}"
        weights.append(str(run / "model.pt"))
        if (run / "model.pt").exists():
            continue
        sets = [a for kv in budget + extra + [f"run_dir={run}"] for a in ("--set", kv)]
        _run([PY, "-m", "model.train", *sets, "--resume"], runs / f"{run.name}.log")
    out = runs / f"compare-{args.layout}-{args.scenes}-{args.steps}.txt"
    out.write_text(loss_table(*(Path(w).parent / "log.jsonl" for w in weights)))
    _run([PY, "-m", "model.compare", *weights, "--seeds", str(args.seeds)], out)
    print(out.read_text())


def loss_table(reference: Path, other: Path) -> str:
    """The two runs' logged losses side by side (each the loss of that step's batch), and
    their mean relative difference. The folder copy keeps every synthetic
    sample in order, so both runs draw the same batches and differ only by the images'
    scaling and JPEG; a Grasp-Anything++ copy lacks the absent targets, so its draws differ."""
    import json

    def rows(path: Path) -> dict[int, dict]:
        return {r["step"]: r for r in map(json.loads, path.read_text().splitlines()) if r.get("kind") == "train"}

    a, b = rows(reference), rows(other)
    keys = ("score", "consistency", "detection", "grounding", "presence")
    lines = [f"step  " + "  ".join(f"{k:>23s}" for k in keys)]
    diffs = {k: [] for k in keys}
    for step in sorted(set(a) & set(b)):
        cells = []
        for k in keys:
            if k in a[step] and k in b[step]:
                cells.append(f"{a[step][k]:10.4f} / {b[step][k]:10.4f}")
                diffs[k].append(abs(b[step][k] - a[step][k]) / max(abs(a[step][k]), 1e-8))
        lines.append(f"{step:5d} " + "  ".join(f"{c:>23s}" for c in cells))
    lines.append("mean relative difference: " + ", ".join(f"{k} {sum(v) / len(v):.3f}" for k, v in diffs.items() if v))
    return f"losses, {reference.parent.name} / {other.parent.name}:\n" + "\n".join(lines) + "\n\n"


if __name__ == "__main__":
    main()
