"""Write synthetic scenes in a real dataset's layout, so that the real data path can be
proved to learn: training through ``data.source=grasp-anything++`` (or ``folder``) on such
a copy must score like training on the same scenes through the synthetic source.

    python -m model.data.synthetic.copy --layout grasp-anything++ --out data/synthetic-ga --train 40000
    python -m model.train --set data.source=grasp-anything++ --set data.root=data/synthetic-ga/images \\
        --set data.annotations_root=data/synthetic-ga/annotations --set data.splits_dir=data/synthetic-ga/splits \\
        --set data.val_split=val ...

Scenes are rendered as the synthetic source renders them (224 px) and scaled to 416×416,
the released images' size, with their grasps.

- ``grasp-anything++``: as released, in two roots: ``images/image/<sha>.jpg`` (416×416
  JPEG) and ``annotations/`` with ``grasp_instructions/<sha>_<obj>_<part>.pkl`` (the
  prompt), ``grasp_label_positive/<sha>_<obj>_<part>.pt`` (rows ``[quality, x, y, w, h,
  θ°]``, θ clockwise on screen: the reader's conversion, inverted) and, with ``--masks``,
  ``part_mask/<sha>_<obj>_<part>.npy``. ``<sha>`` is the sha256 of the scene's id, the
  part ``whole`` where the prompt names none. Absent targets are left out: the layout has none.
- ``folder``: ``labels.jsonl`` and ``images/`` (``model/data/folder.py``), absent targets
  kept (``"grasps": []``).

Both write ``splits/`` for ``data.splits_dir``: ``train.txt`` (the first ``--train``
scenes of the synthetic train split, seed ``--train-seed``), ``val.txt`` (``--val`` scenes
of ``--val-seed``: the synthetic source's validation set) and ``test_seen.txt`` /
``test_unseen.txt`` (Grasp-Anything++) or ``test.txt`` (folder: the test_unseen scenes),
each in the synthetic index order, which the readers and the packer keep.

``--kinds scissors`` draws every target from those kinds (``objects.NOVEL_CATEGORIES``:
kinds the default model never saw; distractors are of every kind), the test scenes then
from the test_seen seed: a set to fine-tune on (docs/real-data.md, "Fine-tuning").

    python -m model.data.synthetic.copy --layout folder --out data/scissors --kinds scissors --train 300 --val 100 --test 300
"""

from __future__ import annotations

import hashlib
import pickle
import sys
import time
from dataclasses import replace
from multiprocessing import get_context
from pathlib import Path

import cv2
import numpy as np

from ..sample import Sample
from .dataset import SyntheticDataset
from .objects import CATALOGUE

IMAGE_SIZE = 416  # Grasp-Anything's images
LAYOUTS = ("grasp-anything++", "folder")


def _sets(args) -> list[tuple[str, str, int, int]]:
    """(list name, synthetic split, seed, count) of each split list."""
    out = [("train", "train", args.train_seed, args.train), ("val", "train", args.val_seed, args.val)]
    if args.layout == "folder":
        out += [("test", "test_seen" if args.kinds else "test_unseen", None, args.test)]
    else:
        out += [("test_seen", "test_seen", None, args.test), ("test_unseen", "test_unseen", None, args.test)]
    return [s for s in out if s[3] > 0]  # --val 0: no list of validation keys


def scene_sha(sample) -> str:
    return hashlib.sha256(sample.meta["scene_id"].encode()).hexdigest()


def at_release_size(sample) -> Sample:
    """The sample scaled to IMAGE_SIZE (bilinear), its grasps and mask with it."""
    k = IMAGE_SIZE / sample.image.shape[1]
    size = (IMAGE_SIZE, IMAGE_SIZE)
    mask = cv2.resize(sample.mask.astype(np.uint8), size, interpolation=cv2.INTER_NEAREST) > 0 if sample.mask is not None else None
    return replace(sample, image=cv2.resize(sample.image, size, interpolation=cv2.INTER_LINEAR),
                   grasps=[g.transformed(np.diag([k, k])) for g in sample.grasps], mask=mask)


def _scene(index: int) -> Sample:
    return at_release_size(_JOB["dataset"][index])


_JOB: dict = {}  # set before the pool forks


def _write_ga(index: int) -> str | None:
    """One sample in the Grasp-Anything++ layout; its key, or None for an absent target."""
    import torch

    s = _scene(index)
    if not s.present:
        return None
    images, ann = _JOB["images"], _JOB["annotations"]
    sha, part = scene_sha(s), s.meta["part"] or "whole"
    stem = f"{sha}_{s.meta['object_id']}_{part}"
    cv2.imwrite(str(images / "image" / f"{sha}.jpg"), cv2.cvtColor(s.image, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 95])
    rows = [[1.0, g.x, g.y, g.width, g.height, -g.angle] for g in s.grasps]  # θ clockwise, as released
    torch.save(torch.tensor(rows, dtype=torch.float32), ann / "grasp_label_positive" / f"{stem}.pt")
    (ann / "grasp_instructions" / f"{stem}.pkl").write_bytes(pickle.dumps(s.prompt))
    if _JOB["masks"]:
        np.save(ann / "part_mask" / f"{stem}.npy", s.mask.astype(np.uint8))
    return f"{sha}_{s.meta['object_id']}"


def write_grasp_anything(out: Path, sets, masks: bool, workers: int, log=print) -> dict[str, int]:
    images, ann = out / "images", out / "annotations"
    for folder in (images / "image", ann / "grasp_label_positive", ann / "grasp_instructions") + ((ann / "part_mask",) if masks else ()):
        folder.mkdir(parents=True, exist_ok=True)
    counts = {}
    for name, split, seed, count in sets:
        _JOB.update(dataset=SyntheticDataset(split, count, seed=seed), images=images,
                    annotations=ann, masks=masks)
        keys, start = [], time.perf_counter()
        with get_context("fork").Pool(workers) as pool:
            for n, key in enumerate(pool.imap(_write_ga, range(count), chunksize=64), 1):
                if key is not None:
                    keys.append(key)
                if n % 2000 == 0 or n == count:
                    rate = n / (time.perf_counter() - start)
                    log(f"{name}: {n}/{count} scenes ({rate:.0f}/s, {(count - n) / rate:.0f} s left)")
        (out / "splits" / f"{name}.txt").write_text("".join(k + "\n" for k in keys))
        counts[name] = len(keys)
    return counts


def _rendered(dataset: SyntheticDataset, workers: int, log, name: str):
    _JOB.update(dataset=dataset)
    start = time.perf_counter()
    with get_context("fork").Pool(workers) as pool:
        for n, s in enumerate(pool.imap(_scene, range(len(dataset)), chunksize=64), 1):
            if n % 2000 == 0 or n == len(dataset):
                rate = n / (time.perf_counter() - start)
                log(f"{name}: {n}/{len(dataset)} scenes ({rate:.0f}/s, {(len(dataset) - n) / rate:.0f} s left)")
            yield s


def write_folder_copy(out: Path, sets, workers: int, log=print, categories=None) -> dict[str, int]:
    import json

    from ..folder import LABELS_FILE, write_folder

    def samples():
        for name, split, seed, count in sets:
            role = "test" if name == "test" else "train"
            for s in _rendered(SyntheticDataset(split, count, seed=seed, categories=categories), workers, log, name):
                s.meta["list"], s.meta["role"] = name, role
                yield s

    names = []  # the split list of each line written, in order

    def noted():
        for s in samples():
            names.append(s.meta["list"])
            yield s

    write_folder(out, noted(), split_of=lambda s: s.meta["role"])
    lines = [json.loads(line) for line in (out / LABELS_FILE).read_text().splitlines()]
    counts = {}
    for name, *_ in sets:
        keys = [line["image"] for line, n in zip(lines, names) if n == name]
        (out / "splits" / f"{name}.txt").write_text("".join(k + "\n" for k in keys))
        counts[name] = len(keys)
    return counts


def main(argv: list[str] | None = None) -> None:
    from ...cli import Parser, UserError

    parser = Parser(description=__doc__.split("\n")[0])
    parser.add_argument("--layout", choices=LAYOUTS, required=True)
    parser.add_argument("--out", type=Path, required=True, help="the folder to write (must not exist)")
    parser.add_argument("--train", type=int, default=40_000, help="training scenes (default 40,000)")
    parser.add_argument("--train-seed", type=int, default=0, help="the synthetic source's train_seed (0)")
    parser.add_argument("--val", type=int, default=1000, help="validation scenes (the synthetic val_samples, 1000)")
    parser.add_argument("--val-seed", type=int, default=7_000_001, help="the synthetic source's val_seed")
    parser.add_argument("--test", type=int, default=1000, help="scenes of each test split (1000)")
    parser.add_argument("--masks", action="store_true", help="grasp-anything++: also write part_mask/ (416x416 uint8 each)")
    parser.add_argument("--kinds", nargs="+", choices=sorted(CATALOGUE), default=None,
                        help="draw every target from these kinds (e.g. scissors, which the default model never saw)")
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args(argv)
    if args.kinds and args.layout != "folder":
        raise UserError("--kinds writes the folder layout only (a fine-tuning set): add --layout folder")
    if args.out.exists():
        raise UserError(f"--out {args.out} exists: give a new folder")
    (args.out / "splits").mkdir(parents=True)
    log = lambda msg: print(msg, file=sys.stderr, flush=True)  # noqa: E731
    sets = _sets(args)
    if args.layout == "folder":
        counts = write_folder_copy(args.out, sets, args.workers, log, args.kinds)
    else:
        counts = write_grasp_anything(args.out, sets, args.masks, args.workers, log)
    print(f"wrote {args.layout} at {args.out}: " + ", ".join(f"{k} {v}" for k, v in counts.items()))


if __name__ == "__main__":
    from ...cli import run

    run(main)
