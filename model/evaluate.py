"""Evaluate a trained LLGD model on its data source's test splits (the paper's protocol).

    python -m model.evaluate --checkpoint runs/default/model.pt --json eval.json \
        [--regression runs/regression/model.pt] [--samples 1000] [--full] \
        [--set data.source=grasp-anything++ --set data.root=IMAGES --set data.annotations_root=ANNOTATIONS]

The data is the checkpoint's own source (``train_config.data``) unless ``--set data.*``
names another (``model/data/sources.py``); its test splits are ``test_seen`` and
``test_unseen`` (synthetic, Grasp-Anything, Grasp-Anything++), or ``test`` (Cornell,
Jacquard, a folder), which reports success, not H. The synthetic splits are the fixed
ones of ``--samples`` scenes each (1000); a dataset's are read whole, unless ``--samples``.

Writes ``{"rows": [...], "by_part": [...], "by_kind": [...], "presence": [...], "summary": [...]}``:

- ``rows``: ``{"sampler", "steps", "split", "success", "n", "left_out", "latency_ms"}``:
  the consistency sampler at 1, 3, 10 steps and ``consistency-merged`` at 3 steps (the
  service's answer, the best-ranked grasp of ``core.merge.DEFAULT_HYPOTHESES`` draws merged;
  the other consistency rows score one draw); with ``--full`` also the teacher PF-ODE at
  10, 100, 1000 steps and ``consistency-swapped`` at 3 steps: each prompt replaced by one
  that names another object of the same scene, scored against the ORIGINAL target
  (samples without another object left out), so a model that ignores the prompt scores
  high there; the regression baseline when given. ``n`` samples were scored; ``left_out``
  counts those that were not, by reason (an absent target, a label file without its
  instruction, no other object to swap to);
- ``by_part`` / ``by_kind``: consistency at 3 steps by the part the prompt names
  (``whole`` for none; where the source names parts) and, on synthetic test_unseen, by
  what the sample holds out;
- ``presence``: accuracy (at probability 0.5) and AUROC of the absent-target decision,
  where the split has absent targets.

Success is Grasp-Anything's (``core.grasp.is_success``): top-1, IoU > 0.25 and angle
< 30 degrees against any ground-truth grasp, on samples whose target is present. The same
seed gives every sampler the same noise. ``latency_ms`` is the model's time per sample
at batch 1 in torch (text encoder, condition, sampler), the median over 20 samples.
"""

from __future__ import annotations

import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np

from core.grasp import is_success
from core.merge import DEFAULT_HYPOTHESES
from core.metrics import auroc, harmonic_mean, success_rate

from . import cli
from .config import TrainConfig, apply_overrides
from .data import sources
from .data.synthetic import SyntheticDataset
from .pipeline import at_input_size
from .predict import Predictor
from .train import load_weights, read_record

SPLITS = ("test_seen", "test_unseen")
SYNTHETIC_SAMPLES = 1000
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


def swapped_within(samples) -> tuple[list, list[str]]:
    """The same for a dataset: the prompt of another sample of the same image whose target
    is another object (by ``object_id`` where the source has one, else by prompt)."""
    def image_of(s) -> str:
        return str(s.meta.get("image_id", s.meta.get("key")))

    by_image: dict[str, list] = {}
    for s in samples:
        by_image.setdefault(image_of(s), []).append(s)
    kept, prompts = [], []
    for s in samples:
        target = s.meta.get("object_id", s.prompt)
        other = next((o for o in by_image[image_of(s)] if o.meta.get("object_id", o.prompt) != target), None)
        if other is not None:
            kept.append(s)
            prompts.append(other.prompt)
    return kept, prompts


def test_sets(data: sources.DataConfig, count: int | None, input_size: int, log=print) -> dict[str, tuple[list, dict, object]]:
    """{split: (samples, why samples were left out: count, the reader)} of the source's test
    splits. A dataset's samples are kept at the model's input size (success does not change)."""
    out = {}
    for split in sources.evaluation_splits(data):
        if data.source == sources.SYNTHETIC:
            reader = SyntheticDataset(split, count or SYNTHETIC_SAMPLES)
            log(f"{split}: rendering {len(reader)} samples")
            out[split] = (list(reader), {}, reader)
            continue
        reader = sources.open_split(data, split)
        n = min(len(reader), count) if count else len(reader)
        log(f"{split}: reading {n} of {len(reader)} samples")
        out[split] = ([at_input_size(reader[i], input_size) for i in range(n)], dict(reader.left_out), reader)
    return out


def evaluate(checkpoint: str, regression: str | None, count: int | None, seed: int, log=print,
             data: sources.DataConfig | None = None, full: bool = True) -> dict:
    model, time_points, record = load_weights(checkpoint)
    data = data or TrainConfig.from_dict(record["train_config"]).data
    predictor = Predictor(model, None, time_points)
    reg_predictor = None
    if regression:
        reg_model, _, _ = load_weights(regression)
        if reg_model.objective != "regression":
            raise ValueError(f"{regression} is not a regression-baseline model")
        reg_predictor = Predictor(reg_model)
    rows, by_part, by_kind, presence = [], [], [], []
    for split, (samples, left_out, reader) in test_sets(data, count, model.cfg.input_size, log).items():
        present = [s for s in samples if s.present]
        if not present:
            raise ValueError(f"{split} of {sources.describe(data)} holds no sample whose target is present")
        labels = np.array([s.present for s in samples])
        if not labels.all():
            left_out = left_out | {"target absent": int((~labels).sum())}
            y, prob = predictor.condition(samples)
            presence.append({"split": split, "accuracy": float(((prob >= 0.5) == labels).mean()),
                             "auroc": auroc(prob, labels), "n": len(samples)})
            cond = (y[labels], prob[labels])
        else:
            cond = predictor.condition(present)

        def row(sampler, steps, flags, lat, why=left_out):
            rows.append({"sampler": sampler, "steps": steps, "split": split, "success": success_rate(flags),
                         "n": len(flags), "left_out": why, "latency_ms": lat})
            log(f"  {sampler:20s} steps {str(steps):5s} success {rows[-1]['success']:.3f} of {len(flags)} ({lat:.1f} ms/sample)")

        for steps in CONSISTENCY_STEPS:
            flags = _successes(predictor, present, "consistency", steps, seed, cond)
            row("consistency", steps, flags, latency_ms(predictor, present, "consistency", steps))
            if steps == 3:
                if any(s.meta.get("part") for s in present):
                    for part in sorted({s.meta.get("part") or "whole" for s in present}):
                        pf = [f for f, s in zip(flags, present) if (s.meta.get("part") or "whole") == part]
                        by_part.append({"part": part, "split": split, "steps": 3, "success": success_rate(pf), "n": len(pf)})
                if any(s.meta.get("heldout") for s in present):
                    for kind in sorted({s.meta["heldout"] for s in present}):
                        kf = [f for f, s in zip(flags, present) if s.meta["heldout"] == kind]
                        by_kind.append({"kind": kind, "split": split, "steps": 3, "success": success_rate(kf), "n": len(kf)})
        preds = predictor.predict_merged(present, 3, seed, DEFAULT_HYPOTHESES, cond)
        row("consistency-merged", 3, [is_success(p, s.grasps) for p, s in zip(preds, present)],
            latency_ms(predictor, present, "consistency", 3, merged=True))
        if reg_predictor is not None:
            flags = _successes(reg_predictor, present, "regression", None, seed)
            row("regression", None, flags, latency_ms(reg_predictor, present, "regression", None))
        if not full:
            continue
        for steps in ODE_STEPS:
            flags = _successes(predictor, present, "ode", steps, seed, cond)
            row("ode", steps, flags, latency_ms(predictor, present, "ode", steps))
        kept, prompts = swapped(reader, present) if isinstance(reader, SyntheticDataset) else swapped_within(present)
        if kept:
            swap_cond = predictor.condition(kept, prompts)
            preds = predictor.predict(kept, "consistency", 3, seed, condition=swap_cond)
            flags = [is_success(p, s.grasps) for p, s in zip(preds, kept)]
        else:
            flags = []
        row("consistency-swapped", 3, flags, float("nan"), left_out | {"no other object in the image": len(present) - len(kept)})
    return {"checkpoint": str(checkpoint), "data": sources.describe(data), "seed": seed,
            "time_points": {str(k): v for k, v in time_points.items()},
            "rows": rows, "by_part": by_part, "by_kind": by_kind, "presence": presence, "summary": summary(rows)}


def summary(rows: list[dict]) -> list[dict]:
    """Per sampler and step count: H of the seen and unseen rows, or a one-split source's
    success."""
    out = []
    keys = sorted({(r["sampler"], r["steps"]) for r in rows}, key=str)
    for sampler, steps in keys:
        got = {r["split"]: r["success"] for r in rows if r["sampler"] == sampler and r["steps"] == steps}
        if set(got) == set(SPLITS):
            out.append({"sampler": sampler, "steps": steps, "seen": got["test_seen"], "unseen": got["test_unseen"],
                        "H": harmonic_mean(got["test_seen"], got["test_unseen"])})
        elif set(got) == {"test"}:
            out.append({"sampler": sampler, "steps": steps, "test": got["test"]})
    return out


def data_config(overrides: list[str]) -> sources.DataConfig | None:
    """The ``--set data.*`` overrides, or None (the checkpoint's own source)."""
    if not overrides:
        return None
    cfg = TrainConfig()
    for item in overrides:
        if not item.strip().startswith("data."):
            raise ValueError(f"--set: model.evaluate takes data.* keys only, got {item!r}")
    return apply_overrides(cfg, overrides).data.checked()


def main(argv: list[str] | None = None) -> None:
    parser = cli.Parser(description=__doc__.split("\n")[0])
    parser.add_argument("--checkpoint", required=True, help="a model.pt written by model.train")
    parser.add_argument("--regression", help="the regression baseline's model.pt")
    parser.add_argument("--json", required=True, type=Path, help="where to write the results")
    parser.add_argument("--samples", type=int, help=f"samples per split (synthetic: {SYNTHETIC_SAMPLES}; a dataset: all)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--full", action="store_true", help="also the PF-ODE rows and the prompt-swapped row (slow)")
    parser.add_argument("--set", action="append", default=[], metavar="data.KEY=VALUE",
                        help="the data to evaluate on (default: the checkpoint's own source)")
    args = parser.parse_args(argv)
    for flag, path in (("--checkpoint", args.checkpoint), ("--regression", args.regression)):
        if path is not None and not Path(path).is_file():
            raise cli.UserError(f"{flag} {path}: no such file; give a model.pt written by model.train")
    try:
        data = data_config(args.set)
    except ValueError as exc:  # data_config reads the --set keys alone: a key or value the user gave
        raise cli.ConfigError(str(exc)) from None
    # the dataset (--set data.*, else the checkpoint's own), its folders refused in one line
    # before the model is loaded and anything is read
    sources.located(data or TrainConfig.from_dict(read_record(args.checkpoint)["train_config"]).data)
    result = evaluate(args.checkpoint, args.regression, args.samples, args.seed,
                      log=lambda m: print(m, file=sys.stderr, flush=True), data=data, full=args.full)
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(result, indent=2, allow_nan=True))
    for r in result["summary"]:
        scores = f"seen {r['seen']:.3f} unseen {r['unseen']:.3f} H {r['H']:.3f}" if "H" in r else f"test {r['test']:.3f}"
        print(f"{r['sampler']:20s} steps {str(r['steps']):5s} {scores}")
    print(f"wrote {args.json}")


if __name__ == "__main__":
    cli.run(main)
